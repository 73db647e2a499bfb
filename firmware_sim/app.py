"""Start the node: ``vimu run`` and ``python -m vimu.firmware_sim`` (same options)."""
from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import time
from pathlib import Path
from collections.abc import Callable, Sequence

import can
import numpy as np

from vimu.firmware_sim import argtypes, faults, filters, kernels, mcu, params, presence, scenarios
from vimu.firmware_sim.bus import BusChoice, add_bus_arguments, choose
from vimu.firmware_sim.clock import Clock, RealClock, VirtualClock, freeze_heap
from vimu.firmware_sim.config import Config
from vimu.firmware_sim.errors import ConfigError, VimuError
from vimu.firmware_sim.frames import OUTPUT_NAMES
from vimu.firmware_sim.link import Link
from vimu.firmware_sim.node import Node
from vimu.firmware_sim.sensors.bmi160 import Bmi160Noise
from vimu.firmware_sim.sensors.board import SensorBoard
from vimu.firmware_sim.sensors.pil import MODES
from vimu.firmware_sim.store import NvStore, default_path

#: on a terminal the status line is rewritten in place this often
STATUS_EVERY_S = 0.5
#: off a terminal (a log file, a pipe) a status line this often ...
STATUS_OFF_TTY_S = 60.0
#: ... and one when something a user watches changed (overruns, host stalls, send errors, a fallback, ...), at most
#: this often
STATUS_CHANGE_MIN_S = 5.0
#: interfaces where python-can sets no bit rate (virtual buses; SocketCAN's is set with `ip link`)
NO_BITRATE_INTERFACES = ("virtual", "udp_multicast", "socketcan")
PROG = "vimu run"


def add_config_arguments(p: argparse.ArgumentParser) -> None:
    """--config FILE.toml and --set NAME=VALUE: the board's configuration for this run (``vimu run``: in RAM over
    the stored one, not saved; ``vimu simulate``: over the defaults); the file first, then the settings."""
    p.add_argument("--config", type=Path, metavar="FILE.toml", dest="config_file",
                   help="a configuration file as `vimu config export` writes it (parameters, zero offsets, "
                        "temperature coefficients), checked as `vimu config import` checks it")
    p.add_argument("--set", dest="settings", action="append", type=argtypes.setting, default=[],
                   metavar="NAME=VALUE", help="a configuration parameter for this run, as vimu config set takes it "
                   "(repeatable), e.g. --set gyro-range=2000 --set accel-range=16g")


def apply_settings(config: Config, settings: list[tuple[str, int]], config_file: Path | None = None) -> None:
    """``--config`` then ``--set`` into ``config`` (all or nothing; a ConfigError names what is wrong)."""
    if config_file is not None:
        from vimu.firmware_sim.configfile import apply_export

        apply_export(config, config_file)
    if settings:
        config.update_raw(dict(settings))


def add_source_arguments(p: argparse.ArgumentParser, required: bool = False) -> None:
    """--scenario / --telemetry and the options of the modelled world (shared by ``run`` and ``simulate``)."""
    src = p.add_mutually_exclusive_group(required=required)
    src.add_argument("--scenario", choices=scenarios.NAMES, help="motion source" + ("" if required else
                                                                                     " (default static)"))
    src.add_argument("--telemetry", type=Path, metavar="FILE.csv", help="replay logged sensor readings")
    p.add_argument("--loop", action="store_true",
                   help="with --telemetry: start the file again after its last row (default: stop at its end)")
    p.add_argument("--profile", metavar="FILE",
                   help="with --scenario stepper: a step list (rows of angle_deg rate_dps dwell_s) instead of the "
                        "seeded sweeps, as `vimu rig --profile` runs it")
    p.add_argument("--seed", type=argtypes.seed, default=0, help="seed of the scenario and the sensor noise, >= 0")
    p.add_argument("--no-gps", action="store_true",
                   help="a board without its GPS (and a recording's fixes left out): what the filters do without a "
                        "fix; the ride still has the ECU's wheel speed (--set wheel-source=off for none)")
    p.add_argument("--gps-degraded", action="store_true",
                   help="GPS noise x10 and dropouts above 40 deg of lean (the thesis' finding)")
    p.add_argument("--mag-field", type=argtypes.vector(3, "numbers N,E,D"), metavar="N,E,D",
                   help="Earth field in uT, NED (the world's and the filter's; default Bologna 23.8,1.5,40.5)")
    p.add_argument("--hard-iron", type=argtypes.vector(3, "numbers X,Y,Z"), metavar="X,Y,Z",
                   help="hard iron of the board's magnetometer, uT, body axes (default 0,0,0; the thesis measured "
                        "about -60,-40,-60): what `vimu calibrate mag` finds")
    p.add_argument("--soft-iron", type=argtypes.vector(9, "numbers, the matrix row by row"), metavar="M11,...,M33",
                   help="soft-iron matrix of the board's magnetometer, 9 numbers row by row (default identity)")
    p.add_argument("--no-noise", action="store_true", help="ideal sensors: no noise, no offsets")
    p.add_argument("--fault", dest="faults", action="append", type=argtypes.fault, default=[],
                   metavar="SPEC|FILE.toml",
                   help=f"inject a fault (repeatable): {faults.SPEC_HELP}; or a TOML file of [[fault]] tables (kind, "
                        f"start, duration, target, value). The README's fault table says what each does")


def fault_plan(args: argparse.Namespace) -> faults.FaultPlan:
    """The faults of ``--fault`` (specs and files, in order) for the run's seed."""
    return faults.FaultPlan([f for group in getattr(args, "faults", []) for f in group], seed=args.seed)


def make_source(args: argparse.Namespace) -> scenarios.Scenario:
    if getattr(args, "hil", False) and args.telemetry is None and not args.loop:
        if args.scenario is not None or getattr(args, "profile", None) is not None:
            raise ConfigError("--hil takes the motion from the rig's frames: no --scenario or --profile")
        from vimu.firmware_sim.scenarios.rig import RigMotion

        return RigMotion(seed=args.seed)
    return source_of(args.scenario, args.telemetry, seed=args.seed, loop=args.loop,
                     profile=getattr(args, "profile", None), no_gps=args.no_gps)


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
        if scenario != "stepper":
            raise ConfigError("--profile is a step list for --scenario stepper")
        from vimu.firmware_sim.scenarios.stepper import Stepper

        try:
            return Stepper.from_file(profile, seed=seed)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
    if scenario is not None and scenario not in scenarios.NAMES and scenario.endswith((".csv", ".csv.gz")):
        raise ConfigError(f"unknown scenario {scenario!r}: a recording is a telemetry file (--telemetry, "
                          f"telemetry=); scenarios: {', '.join(scenarios.NAMES)}")
    try:
        return scenarios.make(scenario or "static", seed=seed)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def make_board(args: argparse.Namespace) -> SensorBoard:
    """The board of the world options (the same random stream for the same ``--seed``)."""
    if args.mag_field is not None and not 1.0 <= float(np.linalg.norm(args.mag_field)) <= 200.0:
        raise ConfigError(f"--mag-field {','.join(f'{v:g}' for v in args.mag_field)}: an Earth field is 25-65 uT "
                          f"strong (1..200 uT accepted)")
    soft = None
    if args.soft_iron is not None:
        soft = np.array(args.soft_iron, dtype=float).reshape(3, 3)
        if not np.linalg.det(soft) > 0:
            raise ConfigError("--soft-iron: the matrix must have a positive determinant (a real magnetometer's)")
    board = SensorBoard.default(np.random.default_rng(args.seed), Bmi160Noise.none() if args.no_noise else None,
                                field_ned=None if args.mag_field is None else np.array(args.mag_field),
                                hard_iron=None if args.hard_iron is None else np.array(args.hard_iron),
                                soft_iron=soft, gps_lean_degraded=args.gps_degraded,
                                gps_sigma=0.0 if args.no_noise else 0.1, mag_sigma=0.0 if args.no_noise else 0.3)
    if args.no_gps:
        board.gps = None
    elif getattr(args, "hil", False):  # the GPS node's fixes from the bus (vimu gps), not the board's own model
        from vimu.firmware_sim.sensors.gps import BusGps

        board.gps = BusGps()
    return board


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_bus_arguments(parser)
    add_source_arguments(parser)
    add_config_arguments(parser)
    parser.add_argument("--duration", type=argtypes.positive_seconds, metavar="S",
                        help="stop after S seconds (default: until Ctrl-C, or the end of a --telemetry file)")
    parser.add_argument("--virtual-time", action="store_true",
                        help="run on the virtual clock: deterministic, as fast as the host allows")
    parser.add_argument("--node-id", type=argtypes.node_id, metavar="NAME",
                        help="this node's name, for its own non-volatile store beside other nodes' on one bus")
    parser.add_argument("--config-store", metavar="PATH",
                        help=f"non-volatile memory file (default {default_path('IF', 'CH', None)} named after the "
                             f"bus, --node-id and an MCU build (eeprom-IF-CH[-NAME][@MCU].json), in that directory)")
    parser.add_argument("--spin-us", type=argtypes.spin_us, default=None, metavar="auto|US",
                        help="real time: sleep until this many microseconds before each tick, then spin; 0: sleep "
                             "only; auto (default): the median of the host's sleep overshoot, at most 50 us")
    parser.add_argument("--pil", choices=("lockstep", "realtime"),
                        help="start in a processor-in-the-loop mode: the readings come from the PIL frames (`vimu pil` "
                             "sends them); 0x0E5 parameter mode switches too, a Reset returns to normal")
    parser.add_argument("--hil", action="store_true",
                        help="hardware in the loop (thesis 4.2.4): the sensors feel the motion the rig's RIG_State "
                             "frames report (`vimu rig`), and the GPS fixes come from GPS_Velocity frames (`vimu "
                             "gps`) instead of the board's GPS model")
    parser.add_argument("--role", choices=("board", "sensor", "estimator"), default="board",
                        help="board (default): sensors and filter on one board; sensor: the IMU board of the "
                             "thesis' two-board setup (3.6), sending its readings, no filter; estimator: the STM32G4 "
                             "board, the filter on the sensor board's frames, its angles on its own base ID")
    parser.add_argument("--sensor-base-id", type=argtypes.base_id, default=0x100, metavar="ID",
                        help="with --role estimator: the sensor board's base ID (default 0x100)")
    add_mcu_arguments(parser)
    parser.add_argument("--filter", choices=list(filters.CODES),
                        help="the filter to run (in RAM, over the stored one: as --set filter=NAME)")
    parser.add_argument("--quiet", action="store_true",
                        help="no status line (the start lines, errors and the final line stay); without it the line "
                             f"is rewritten every {STATUS_EVERY_S:g} s on a terminal, and off a terminal printed once "
                             f"a minute and when a counter it shows changes (at most every {STATUS_CHANGE_MIN_S:g} s)")
    parser.add_argument("--allow-duplicate", action="store_true",
                        help="start even when another node is on the bus at this base ID or answers 0x0E5 (the "
                             "check before the start listens 0.4 s; without this option: an error, exit 2)")


def add_mcu_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--mcu", choices=mcu.NAMES, default="host",
                   help="the processor whose execution time the tasks take: host (default, the host's own), "
                        "dspic33ep (the thesis' board as first built), dspic33ep-opt (after its optimisation), "
                        "stm32g4 (the STM32G491RE of the two-board setup); see `vimu mcu`")
    p.add_argument("--precision", choices=("float32", "float64"), default=None,
                   help="the filters' arithmetic (default: float64 on the host, float32 on an MCU)")


def status_line(node: Node) -> str:
    st = node.scheduler.stats
    p50 = float(np.median(st.periods_ns)) * 1e-6 if st.periods_ns else 0.0
    line = (f"cycle p50 {p50:.3f} ms max {st.max_period_ns * 1e-6:.3f} ms | overruns {st.overruns} | host stalls "
            f"{st.host_stalls} (max {st.max_host_stall_ns * 1e-6:.1f} ms) | frames {node.frames_sent} | send errors "
            f"{node.send_errors} | base 0x{node.frames.base_id:03X}")
    if node.mcu.emulated:
        line += f" | mcu {node.mcu.name}"
    if node.hil:
        rig = node.scenario
        line += f" | rig frames {rig.frames} (lost {rig.lost})"  # type: ignore[attr-defined]
        gps = node.board.gps
        if gps is not None and hasattr(gps, "no_fix"):
            line += f", GPS fixes {gps.fixes} (no fix {gps.no_fix}, lost {gps.lost})"
    if node.remote is not None:
        r = node.remote.counters
        line += f" | from the sensor board: frames {r.frames}, missing cycles {r.missing}, rejected {r.rejected}"
    c = node.pil.counters
    if node.mode:
        mode = {v: k for k, v in MODES.items()}[node.mode]
        line += (f" | {mode}: steps {c.steps}, lost {c.lost}, repeated {c.repeated}, late {c.late}, rejected "
                 f"{c.total_rejected()}")
    if node.attitude.fallback:
        line += " | fallback: the backup filter's angles"
    return line


def status_events(node: Node) -> tuple[object, ...]:
    """What of the status line a user watches for changes (its counters of trouble, the base, the mode, a
    fallback); the cycle times and the frame count change all the time and are left out."""
    st = node.scheduler.stats
    key: tuple[object, ...] = (st.overruns, st.host_stalls, node.send_errors, node.frames.base_id, node.mode,
                               node.attitude.fallback)
    if node.hil:
        rig, gps = node.scenario, node.board.gps
        key += (rig.lost, getattr(gps, "no_fix", None), getattr(gps, "lost", None))  # type: ignore[attr-defined]
    if node.remote is not None:
        r = node.remote.counters
        key += (r.missing, r.rejected)
    if node.mode:
        c = node.pil.counters
        key += (c.lost, c.repeated, c.late, c.total_rejected())
    return key


class StatusLine:
    """When ``vimu run`` shows its status line (``write`` gets the text). On a terminal every
    :data:`STATUS_EVERY_S`, rewritten in place; off a terminal one line at the first check, then one a minute
    (:data:`STATUS_OFF_TTY_S`) and one when :func:`status_events` changed, at most every :data:`STATUS_CHANGE_MIN_S`
    (a change within that is shown when it has passed)."""

    def __init__(self, tty: bool, write: Callable[[str], None], now: float) -> None:
        self.tty = tty
        self.write = write
        self._next_check = now + STATUS_EVERY_S
        self._printed_at: float | None = None
        self._printed: tuple[object, ...] | None = None
        self.lines = 0

    def on_cycle(self, node: Node, now: float) -> None:
        if now < self._next_check:
            return
        self._next_check = max(self._next_check + STATUS_EVERY_S, now + STATUS_EVERY_S / 2)  # a grid, no drift
        if self.tty:
            self._show(status_line(node), now)
            return
        events = status_events(node)
        # half a check of slack: the checks come on a 0.5 s grid of cycles that may end a little early
        since = None if self._printed_at is None else now - self._printed_at + STATUS_EVERY_S / 2
        if since is None or since >= STATUS_OFF_TTY_S or (events != self._printed and since >= STATUS_CHANGE_MIN_S):
            self._printed = events
            self._show(status_line(node), now)

    def _show(self, line: str, now: float) -> None:
        self._printed_at = now
        self.lines += 1
        self.write(("\r" + line + "\x1b[K") if self.tty else line + "\n")


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="vimu: %(message)s", stream=sys.stderr)
    try:
        source = make_source(args)
        # before the board and the filters are built: with the kernels' cache empty they start on their numpy code
        # and switch when the compile in the background is done (virtual time waits for it: a deterministic run)
        compiling = None if args.virtual_time else kernels.background()
        board = make_board(args)
        if args.config_file is not None:  # the file on its own, before the bus (its values are applied below)
            from vimu.firmware_sim.configfile import read_export

            read_export(args.config_file)
        choice = choose(args.interface, args.channel, args.bitrate)
        if args.config_store is not None:
            explicit = Path(args.config_store)
            if explicit.is_dir() or not explicit.resolve().parent.is_dir():
                raise ConfigError(f"--config-store {explicit}: " + ("a directory, not a file" if explicit.is_dir()
                                                                   else f"no directory {explicit.parent}"))
        store = NvStore(args.config_store if args.config_store is not None
                        else default_path(choice.interface, choice.channel, args.node_id, build=args.mcu))
        # before the store is taken: a bus that cannot be opened leaves nothing behind. Once open, the link
        # reopens it when it goes away (an interface down or deleted) and the node goes on meanwhile
        bus = Link(choice)
    except (VimuError, OSError) as exc:
        argtypes.print_error(PROG, str(exc))
        return 2
    try:
        store.acquire()
    except VimuError as exc:  # another node holds this store: nothing was sent yet
        bus.shutdown()
        argtypes.print_error(PROG, str(exc))
        return 2
    try:
        return _run(args, source, board, choice, store, bus, compiling)
    finally:
        store.release()


def build_node(args: argparse.Namespace, clock: Clock, bus: can.BusABC | None, store: NvStore | None,
               source: scenarios.Scenario, board: SensorBoard) -> Node:
    """The node of ``vimu run``'s options (role, --config, --set, --pil) on ``bus``: what the command runs, and
    what the pytest plugin runs in its own process on a virtual bus. Says on stderr what it applied; raises
    ConfigError on a bad setting or an estimator on its sensor board's IDs."""
    plan = fault_plan(args)
    node = Node(clock, port=bus, store=store, scenario=source, seed=args.seed, board=board, role=args.role,
                sensor_base_id=args.sensor_base_id, mcu=args.mcu, precision=args.precision, faults=plan)
    for f in plan.faults:
        print(f"{PROG}: fault {f.describe()}", file=sys.stderr, flush=True)
    if node.mcu.emulated:
        built = ", ".join(f"{k}={v}" for k, v in node.mcu.defaults.items())
        print(f"{PROG}: mcu {node.mcu.describe()}: the tasks take its execution time, the filters compute in "
              f"{node.precision}" + (f"; its firmware's defaults {built}" if built else ""), file=sys.stderr,
              flush=True)
    elif node.precision != "float64":
        print(f"{PROG}: the filters compute in {node.precision}", file=sys.stderr, flush=True)
    if store is not None:
        print(f"{PROG}: {store_line(node, store)}", file=sys.stderr, flush=True)
    settings = list(args.settings)
    if args.filter is not None:
        settings.append(("filter", filters.CODES[args.filter]))
    if node.hil:
        print(f"{PROG}: hardware in the loop: the motion from the rig's RIG_State frames (0x"
              f"{node.frames.frame_id('RIG_State'):03X}), " + ("no GPS" if node.board.gps is None else
                                                             f"the GPS fixes from GPS_Velocity (0x"
                                                             f"{node.frames.frame_id('GPS_Velocity'):03X})"),
              file=sys.stderr, flush=True)
    if args.role != "board":
        print(f"{PROG}: role {args.role}" + (f", the sensor board at base 0x{args.sensor_base_id:03X}"
                                             if args.role == "estimator" else ""), file=sys.stderr, flush=True)
    if settings or args.config_file is not None:
        apply_settings(node.config, settings, args.config_file)
        node.apply_config()
        given = ([str(args.config_file)] if args.config_file is not None else []) + \
            [f"{name}={params.get(name).format_raw(raw).replace(' ', '')}" for name, raw in settings]
        print(f"{PROG}: configuration in RAM over the stored one (not saved): {', '.join(given)}",
              file=sys.stderr, flush=True)
    if args.pil is not None:
        node.config.set_raw("mode", MODES[f"pil-{args.pil}"])
        node.apply_config()
    if args.role == "estimator" and abs(node.frames.base_id - args.sensor_base_id) < len(OUTPUT_NAMES):
        raise ConfigError(f"the estimator's base ID 0x{node.frames.base_id:03X} overlaps the sensor board's "
                          f"0x{args.sensor_base_id:03X}: give it its own (--set can-id=0x"
                          f"{args.sensor_base_id + 0x100:03X})")
    return node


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


def _run(args: argparse.Namespace, source: scenarios.Scenario, board: SensorBoard, choice: BusChoice,
         store: NvStore, bus: Link, compiling: str | None = None) -> int:
    print(f"{PROG}: bus {choice.describe()}", file=sys.stderr, flush=True)
    if compiling is not None:
        print(f"{PROG}: {compiling}", file=sys.stderr, flush=True)
    stop = {"flag": False}

    def _on_signal(signum: int, frame: object) -> None:
        stop["flag"] = True

    old = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        spin = None if args.spin_us is None else args.spin_us * 1000
        clock = VirtualClock() if args.virtual_time else RealClock(spin_ns=spin)
        node = build_node(args, clock, bus, store, source, board)
        # before the node sends anything: is another node on its IDs?
        if not presence.at_start(PROG, bus, node, choice.interface, args.allow_duplicate):
            return 2
        tty = sys.stderr.isatty()

        def _write(text: str) -> None:
            sys.stderr.write(text)
            sys.stderr.flush()

        status = StatusLine(tty, _write, time.monotonic())
        if not args.quiet:
            node.scheduler.on_cycle = lambda _: status.on_cycle(node, time.monotonic())

        def _on_bitrate(bitrate: int) -> None:
            if choice.interface in NO_BITRATE_INTERFACES:
                logging.getLogger("vimu.node").info(
                    "the %s interface has no bit rate of its own: the bus stays as it is", choice.interface)
                return
            try:
                bus.reopen(bitrate=bitrate)
            except VimuError as exc:  # the link retries with its back-off
                logging.getLogger("vimu.node").error("%s", exc)

        node.on_bitrate_change = _on_bitrate
        if not args.virtual_time:
            freeze_heap()  # no full garbage collection of the start-up's objects inside a cycle
        duration = args.duration
        end = source.end
        if end is not None and (duration is None or duration > end):
            duration = end
        node.run(duration_s=duration, should_stop=lambda: stop["flag"])
        if tty and not args.quiet:
            sys.stderr.write("\n")
        elapsed = (node.clock.now_ns() - node.t0_ns) * 1e-9
        if end is not None and duration == end and not stop["flag"]:
            print(f"{PROG}: end of the telemetry file {args.telemetry} ({end:g} s of readings); --loop replays it "
                  f"again", file=sys.stderr, flush=True)
        print(f"{PROG}: stopped after {node.scheduler.stats.cycles} cycles ({elapsed:.2f} s); {status_line(node)}",
              file=sys.stderr, flush=True)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        bus.shutdown()
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argtypes.ArgumentParser(prog="python -m vimu.firmware_sim", description="Run the virtual IMU node.")
    add_arguments(parser)
    return run(parser.parse_args(argv))
