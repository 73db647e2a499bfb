"""``vimu``: the entry point and the subcommand table."""
from __future__ import annotations

import argparse
import sys
import traceback
from typing import Sequence

from firmware_sim import __version__, argtypes
from tools import calibrate, config, monitor, observability, run, simulate, send, record, replay, decode, plot

SUBCOMMANDS = (run, config, simulate, calibrate, observability, monitor, send, record, replay, decode, plot)


def build_parser() -> argparse.ArgumentParser:
    parser = argtypes.ArgumentParser(prog="vimu", description="Virtual IMU node and its CAN tools.")
    parser.add_argument("--version", action="version", version=f"vimu {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in SUBCOMMANDS:
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # bad options (one line, 2), --help, --version: the code, also when called in-process
        return exc.code if isinstance(exc.code, int) else 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # `vimu ... | head`: the reader left; no error message, no traceback
        import os

        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0
    except Exception as exc:  # bad input (the tools raise it) or a bug: one line, exit 2; --debug adds the traceback
        if args.debug:
            traceback.print_exc()
        argtypes.print_error(f"vimu {args.command}", str(exc) or type(exc).__name__)
        return 2


if __name__ == "__main__":
    sys.exit(main())
