"""``vimu``: the entry point and the subcommand table.

Only the subcommand that runs is imported (``vimu send ...`` loads vimu.tools.send and what it needs, ``vimu --help``
and ``vimu --version`` no subcommand): the others are listed by their help line from :data:`SUBCOMMANDS`.
"""
from __future__ import annotations

import argparse
import importlib
import sys
import traceback
from collections.abc import Collection, Sequence

from vimu.firmware_sim import __version__
from vimu.tools import argtypes
from vimu.tools.common import interruption, sigterm_interrupts

#: name -> (module, the help line ``vimu --help`` lists), in the order it lists them. The module's register()
#: adds the full parser; tests/test_cli_lazy.py checks that both give the same help line.
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "run": ("vimu.tools.run", "run the virtual IMU node"),
    "config": ("vimu.tools.config", "read and write the node's configuration on 0x0E5"),
    "simulate": ("vimu.tools.simulate", "run the firmware's sensor and filter code in virtual time (SIL)"),
    "pil": ("vimu.tools.pil", "processor in the loop: stream a source to the node, compare with the model"),
    "hil": ("vimu.tools.hil", "hardware in the loop: rig, GPS and IMU nodes on the bus, recorded and reported"),
    "rig": ("vimu.tools.rig", "the HIL stepper rig on the bus (RIG_State at 100 Hz, RIG_Command)"),
    "gps": ("vimu.tools.gps", "the HIL GPS node on the bus (GPS_Velocity at 10 Hz from the rig's motion)"),
    "calibrate": ("vimu.tools.calibrate", "fit the temperature compensation or the magnetometer offsets, and upload"),
    "observability": ("vimu.tools.observability", "observability of a sensor setup along a scenario"),
    "mcu": ("vimu.tools.mcu", "the emulated processors and their predicted cycle times"),
    "monitor": ("vimu.tools.monitor", "live receive list: one row per ID, cycle times, decoded signals, bus load"),
    "send": ("vimu.tools.send", "send a frame (cansend syntax) or a DBC message by name, once or cyclically"),
    "record": ("vimu.tools.record", "record the bus to a .trc/.asc/.blf/.log/.csv file (python-can writers)"),
    "replay": ("vimu.tools.replay", "replay a log file on the bus with its original timing"),
    "decode": ("vimu.tools.decode", "decode a log file through the DBC (text, or signals over time as CSV)"),
    "plot": ("vimu.tools.plot", "plot signals of a log file over time (matplotlib)"),
    "telemetry": ("vimu.tools.telemetry", "telemetry files: import any IMU log as vimu telemetry"),
}


def build_parser(load: Collection[str] | None = None, list_others: bool = True) -> argparse.ArgumentParser:
    """The ``vimu`` parser with the full parsers of the subcommands in ``load`` (every one when None); the
    others listed by name and help line, nothing of them imported, or left out without ``list_others`` (a
    command line that names its subcommand never shows the list)."""
    parser = argtypes.ArgumentParser(prog="vimu", description="Virtual IMU node and its CAN tools.")
    parser.add_argument("--version", action="version", version=f"vimu {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module, help_line) in SUBCOMMANDS.items():
        if load is None or name in load:
            importlib.import_module(module).register(sub)
        elif list_others:
            sub.add_parser(name, help=help_line)
    return parser


def command_in(argv: Sequence[str]) -> str | None:
    """The subcommand ``argv`` names: its first word that is no option (vimu's own options take no value);
    None before a ``--`` (argparse takes that for the subcommand: an error that lists them all)."""
    for word in argv:
        if word == "--":
            return None
        if not word.startswith("-"):
            return word
    return None


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    command = command_in(argv)
    known = command in SUBCOMMANDS
    # a known command: only its own parser (no list of the others); else argparse lists them all
    parser = build_parser([command] if known and command is not None else (), list_others=not known)
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # bad options (one line, 2), --help, --version: the code, also when called in-process
        return exc.code if isinstance(exc.code, int) else 2
    try:
        # SIGTERM (a service manager, `timeout`, `kill`) ends a tool as Ctrl-C does (vimu run stops on its own)
        with sigterm_interrupts():
            return int(args.func(args) or 0)
    except KeyboardInterrupt as exc:  # 128 + the signal, as a shell reports it
        return interruption(exc)[1]
    except BrokenPipeError:  # `vimu ... | head`: the reader left; no error message, no traceback
        import os

        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0
    except Exception as exc:  # noqa: BLE001 - the last resort: bad input the tools raise, or a bug: one line either
        # way, exit 2 (never a traceback unless --debug)
        if args.debug:
            traceback.print_exc()
        argtypes.print_error(f"vimu {args.command}", str(exc) or type(exc).__name__)
        return 2


if __name__ == "__main__":
    sys.exit(main())
