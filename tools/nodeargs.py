"""The board's options on the command line: ``vimu run``'s parser, and the groups ``vimu simulate``, ``vimu pil``
and the pytest plugin share with it (the world, the configuration for the run, the processor). What they mean is
:mod:`vimu.firmware_sim.assembly`'s (:class:`~vimu.firmware_sim.assembly.NodeOptions`)."""
from __future__ import annotations

import argparse
from pathlib import Path

from vimu.firmware_sim import faults, filters, mcu, scenarios
from vimu.firmware_sim.store import default_path
from vimu.tools import argtypes
from vimu.tools.busargs import add_bus_arguments
from vimu.tools.status import STATUS_CHANGE_MIN_S, STATUS_EVERY_S


def add_config_arguments(p: argparse.ArgumentParser) -> None:
    """--config FILE.toml and --set NAME=VALUE: the board's configuration for this run (``vimu run``: in RAM over
    the stored one, not saved; ``vimu simulate``: over the defaults); the file first, then the settings."""
    p.add_argument("--config", type=Path, metavar="FILE.toml", dest="config_file",
                   help="a configuration file as `vimu config export` writes it (parameters, zero offsets, "
                        "temperature coefficients), checked as `vimu config import` checks it")
    p.add_argument("--set", dest="settings", action="append", type=argtypes.setting, default=[],
                   metavar="NAME=VALUE", help="a configuration parameter for this run, as vimu config set takes it "
                   "(repeatable), e.g. --set gyro-range=2000 --set accel-range=16g")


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


def add_mcu_arguments(p: argparse.ArgumentParser) -> None:
    """--mcu and --precision: the processor whose execution time the tasks take, and the filters' arithmetic."""
    p.add_argument("--mcu", choices=mcu.NAMES, default="host",
                   help="the processor whose execution time the tasks take: host (default, the host's own), "
                        "dspic33ep (the thesis' board as first built), dspic33ep-opt (after its optimisation), "
                        "stm32g4 (the STM32G491RE of the two-board setup); see `vimu mcu`")
    p.add_argument("--precision", choices=("float32", "float64"), default=None,
                   help="the filters' arithmetic (default: float64 on the host, float32 on an MCU)")


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """Every option of ``vimu run``: the bus, the world, the configuration, then the node's own."""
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
    _add_mode_arguments(parser)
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


def _add_mode_arguments(parser: argparse.ArgumentParser) -> None:
    """--pil, --hil, --role and --sensor-base-id: where the readings come from and what the node sends."""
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
