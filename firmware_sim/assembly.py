"""The board put together from its options: the motion source, the sensor board, the fault plan, the
configuration for the run and the node itself, as ``vimu run``, ``vimu simulate``, ``vimu pil`` and the pytest
plugin start it. The options are plain data (:class:`WorldOptions`, :class:`NodeOptions`); how a command line
spells them is :mod:`vimu.tools.nodeargs`' business, not the board's."""
from __future__ import annotations

import os
import sys
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, TypeVar
from collections.abc import Sequence

import can
import numpy as np

from vimu.firmware_sim import faults, filters, params, scenarios
from vimu.firmware_sim.bus import BusChoice
from vimu.firmware_sim.clock import Clock
from vimu.firmware_sim.config import Config
from vimu.firmware_sim.errors import ConfigError
from vimu.firmware_sim.frames import OUTPUT_NAMES
from vimu.firmware_sim.node import Node
from vimu.firmware_sim.sensors.bmi160 import Bmi160Noise
from vimu.firmware_sim.sensors.board import SensorBoard
from vimu.firmware_sim.sensors.pil import MODES
from vimu.firmware_sim.store import NvStore, default_path

#: who speaks in the start lines (the node runs as ``vimu run``, also under the pytest plugin)
PROG = "vimu run"
_O = TypeVar("_O", bound="WorldOptions")


@dataclass
class WorldOptions:
    """The modelled world of a run: its motion source (``scenario`` or a ``telemetry`` file, with ``loop``,
    ``profile``, ``no_gps``), the board's sensors (field, irons, noise, GPS), its faults and the ``seed`` of it
    all. ``hil``: the motion and the GPS fixes come from the rig's and the GPS node's frames."""
    scenario: str | None = None
    telemetry: str | os.PathLike[str] | None = None
    loop: bool = False
    profile: str | os.PathLike[str] | None = None
    seed: int = 0
    no_gps: bool = False
    gps_degraded: bool = False
    mag_field: Sequence[float] | None = None
    hard_iron: Sequence[float] | None = None
    soft_iron: Sequence[float] | None = None
    no_noise: bool = False
    #: one group of faults per ``--fault`` (a spec is one fault, a file several)
    faults: list[list[faults.Fault]] = field(default_factory=list)
    hil: bool = False

    @classmethod
    def of(cls: type[_O], given: Any) -> _O:
        """The options ``given`` holds as attributes of these names (a parsed command line); the others keep
        their defaults."""
        return cls(**{f.name: getattr(given, f.name) for f in fields(cls) if hasattr(given, f.name)})


@dataclass
class NodeOptions(WorldOptions):
    """A node's options over its world's: its ``role`` (board, sensor, estimator; ``sensor_base_id`` the sensor
    board's for an estimator), the processor (``mcu``, ``precision``), the configuration for this run
    (``config_file``, then ``settings`` and ``filter``, in RAM) and a ``pil`` mode to start in."""
    role: str = "board"
    sensor_base_id: int = 0x100
    mcu: str = "host"
    precision: str | None = None
    config_file: Path | None = None
    settings: list[tuple[str, int]] = field(default_factory=list)
    filter: str | None = None
    pil: str | None = None


def fault_plan(opts: WorldOptions) -> faults.FaultPlan:
    """The faults of ``--fault`` (specs and files, in order) for the run's seed."""
    return faults.FaultPlan([f for group in opts.faults for f in group], seed=opts.seed)


def apply_settings(config: Config, settings: list[tuple[str, int]], config_file: Path | None = None) -> None:
    """``--config`` then ``--set`` into ``config`` (all or nothing; a ConfigError names what is wrong)."""
    if config_file is not None:
        from vimu.firmware_sim.configfile import apply_export

        apply_export(config, config_file)
    if settings:
        config.update_raw(dict(settings))


def make_source(opts: WorldOptions) -> scenarios.Scenario:
    """The run's motion source: the rig's frames for ``hil`` (no scenario of its own), else :func:`source_of`."""
    if opts.hil and opts.telemetry is None and not opts.loop:
        if opts.scenario is not None or opts.profile is not None:
            raise ConfigError("--hil takes the motion from the rig's frames: no --scenario or --profile")
        from vimu.firmware_sim.scenarios.rig import RigMotion

        return RigMotion(seed=opts.seed)
    return source_of(opts.scenario, opts.telemetry, seed=opts.seed, loop=opts.loop, profile=opts.profile,
                     no_gps=opts.no_gps)


def source_of(scenario: str | None = None, telemetry: str | os.PathLike[str] | None = None, seed: int = 0,
              loop: bool = False, profile: str | os.PathLike[str] | None = None,
              no_gps: bool = False) -> scenarios.Scenario:
    """The motion source of ``--scenario NAME`` (default static) or ``--telemetry FILE`` (with ``--loop``,
    ``--profile``, ``--no-gps``): what ``vimu run``, ``vimu pil`` and the pytest plugin's sessions replay. A
    ConfigError or TelemetryError says in one line what is wrong."""
    if telemetry is not None:
        if scenario is not None:
            raise ConfigError(f"a scenario ({scenario}) or a telemetry file ({telemetry}), not both")
        from vimu.firmware_sim.scenarios.telemetry import Telemetry

        recording = Telemetry(telemetry, loop=loop)
        if no_gps:
            recording.drop_gps()
        return recording
    if loop:
        raise ConfigError("--loop replays a --telemetry file; a generated scenario goes on by itself")
    if profile is not None:
        return _stepper(scenario, profile, seed)
    if scenario is not None and scenario not in scenarios.NAMES and scenario.endswith((".csv", ".csv.gz")):
        raise ConfigError(f"unknown scenario {scenario!r}: a recording is a telemetry file (--telemetry, "
                          f"telemetry=); scenarios: {', '.join(scenarios.NAMES)}")
    try:
        return scenarios.make(scenario or "static", seed=seed)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def _stepper(scenario: str | None, profile: str | os.PathLike[str], seed: int) -> scenarios.Scenario:
    if scenario != "stepper":
        raise ConfigError("--profile is a step list for --scenario stepper")
    from vimu.firmware_sim.scenarios.stepper import Stepper

    try:
        return Stepper.from_file(profile, seed=seed)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def make_board(opts: WorldOptions) -> SensorBoard:
    """The board of the world options (the same random stream for the same ``seed``)."""
    if opts.mag_field is not None and not 1.0 <= float(np.linalg.norm(opts.mag_field)) <= 200.0:
        raise ConfigError(f"--mag-field {','.join(f'{v:g}' for v in opts.mag_field)}: an Earth field is 25-65 uT "
                          f"strong (1..200 uT accepted)")
    soft = None
    if opts.soft_iron is not None:
        soft = np.array(opts.soft_iron, dtype=float).reshape(3, 3)
        if not np.linalg.det(soft) > 0:
            raise ConfigError("--soft-iron: the matrix must have a positive determinant (a real magnetometer's)")
    board = SensorBoard.default(np.random.default_rng(opts.seed), Bmi160Noise.none() if opts.no_noise else None,
                                field_ned=None if opts.mag_field is None else np.array(opts.mag_field),
                                hard_iron=None if opts.hard_iron is None else np.array(opts.hard_iron),
                                soft_iron=soft, gps_lean_degraded=opts.gps_degraded,
                                gps_sigma=0.0 if opts.no_noise else 0.1, mag_sigma=0.0 if opts.no_noise else 0.3)
    if opts.no_gps:
        board.gps = None
    elif opts.hil:  # the GPS node's fixes from the bus (vimu gps), not the board's own model
        from vimu.firmware_sim.sensors.gps import BusGps

        board.gps = BusGps()
    return board


def store_of(path: str | os.PathLike[str] | None, choice: BusChoice, node_id: str | None, build: str) -> NvStore:
    """The node's non-volatile store: ``path`` (a file in a directory that exists), else the default one named
    after the bus, the node's name and its build."""
    if path is not None:
        explicit = Path(path)
        if explicit.is_dir() or not explicit.resolve().parent.is_dir():
            raise ConfigError(f"--config-store {explicit}: " + ("a directory, not a file" if explicit.is_dir()
                                                               else f"no directory {explicit.parent}"))
        return NvStore(path)
    return NvStore(default_path(choice.interface, choice.channel, node_id, build=build))


def build_node(opts: NodeOptions, clock: Clock, bus: can.BusABC | None, store: NvStore | None,
               source: scenarios.Scenario, board: SensorBoard) -> Node:
    """The node of ``opts`` (role, configuration file, settings, PIL mode) on ``bus``: what ``vimu run`` runs,
    and what the pytest plugin runs in its own process on a virtual bus. Says on stderr what it applied; raises
    ConfigError on a bad setting or an estimator on its sensor board's IDs."""
    plan = fault_plan(opts)
    node = Node(clock, port=bus, store=store, scenario=source, seed=opts.seed, board=board, role=opts.role,
                sensor_base_id=opts.sensor_base_id, mcu=opts.mcu, precision=opts.precision, faults=plan)
    for f in plan.faults:
        _say(f"fault {f.describe()}")
    _announce(node, opts, store)
    settings = list(opts.settings)
    if opts.filter is not None:
        settings.append(("filter", filters.CODES[opts.filter]))
    if settings or opts.config_file is not None:
        apply_settings(node.config, settings, opts.config_file)
        node.apply_config()
        given = ([str(opts.config_file)] if opts.config_file is not None else []) + \
            [f"{name}={params.get(name).format_raw(raw).replace(' ', '')}" for name, raw in settings]
        _say(f"configuration in RAM over the stored one (not saved): {', '.join(given)}")
    if opts.pil is not None:
        node.config.set_raw("mode", MODES[f"pil-{opts.pil}"])
        node.apply_config()
    if opts.role == "estimator" and abs(node.frames.base_id - opts.sensor_base_id) < len(OUTPUT_NAMES):
        raise ConfigError(f"the estimator's base ID 0x{node.frames.base_id:03X} overlaps the sensor board's "
                          f"0x{opts.sensor_base_id:03X}: give it its own (--set can-id=0x"
                          f"{opts.sensor_base_id + 0x100:03X})")
    return node


def _announce(node: Node, opts: NodeOptions, store: NvStore | None) -> None:
    """The start lines of what the node is: its processor, its store, HIL's inputs, its role."""
    if node.mcu.emulated:
        built = ", ".join(f"{k}={v}" for k, v in node.mcu.defaults.items())
        _say(f"mcu {node.mcu.describe()}: the tasks take its execution time, the filters compute in "
             f"{node.precision}" + (f"; its firmware's defaults {built}" if built else ""))
    elif node.precision != "float64":
        _say(f"the filters compute in {node.precision}")
    if store is not None:
        _say(store_line(node, store))
    if node.hil:
        _say(f"hardware in the loop: the motion from the rig's RIG_State frames (0x"
             f"{node.frames.frame_id('RIG_State'):03X}), " + ("no GPS" if node.board.gps is None else
                                                            f"the GPS fixes from GPS_Velocity (0x"
                                                            f"{node.frames.frame_id('GPS_Velocity'):03X})"))
    if opts.role != "board":
        _say(f"role {opts.role}" + (f", the sensor board at base 0x{opts.sensor_base_id:03X}"
                                    if opts.role == "estimator" else ""))


def _say(line: str) -> None:
    print(f"{PROG}: {line}", file=sys.stderr, flush=True)


def store_line(node: Node, store: NvStore) -> str:
    """What the node booted on, for the start line: the store, the node's build, and whose configuration runs."""
    build = node.mcu.name
    head = f"configuration store {store.path} ({build} build): "
    if node.store_status == "ok":
        return head + f"the saved configuration of the {build} build loaded"
    defaults = f"the {build} build's defaults"
    if node.store_status == "other-build":
        return head + (f"it holds the {node.store_build} build's configuration, not this build's: {defaults} (the "
                       f"file stays as it is; a Save keeps the {node.store_build} build's image beside it first)")
    if node.store_status == "corrupt":
        return head + f"corrupt: {defaults} (see the log line above)"
    return head + f"nothing saved yet: {defaults}"
