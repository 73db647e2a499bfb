"""``vimu``: the entry point and the subcommand table."""
from __future__ import annotations

import argparse
import sys
from typing import Sequence

from firmware_sim import __version__
from tools import calibrate, config, monitor, observability, run, simulate, send, record, replay, decode, plot

SUBCOMMANDS = (run, config, simulate, calibrate, observability, monitor, send, record, replay, decode, plot)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vimu", description="Virtual IMU node and its CAN tools.")
    parser.add_argument("--version", action="version", version=f"vimu {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in SUBCOMMANDS:
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # `vimu ... | head`: the reader left; no error message, no traceback
        import os

        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0
    except Exception as exc:
        if args.debug:
            raise
        print(f"vimu {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
