"""``vimu``: the entry point and the subcommand table."""
from __future__ import annotations

import argparse
import signal
import sys
import traceback
from typing import Any, Sequence

from firmware_sim import __version__, argtypes
from tools import (calibrate, config, decode, gps, hil, mcu, monitor, observability, pil, plot, record, replay, rig, run,
                   send, simulate, telemetry)

SUBCOMMANDS = (run, config, simulate, pil, hil, rig, gps, calibrate, observability, mcu, monitor, send, record, replay,
               decode, plot, telemetry)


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
    old_term = _terminate_like_ctrl_c()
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
    finally:
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)


def _on_term(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def _terminate_like_ctrl_c() -> Any:
    """SIGTERM (a service manager, `timeout`, `kill`) ends a tool as Ctrl-C does: a recording is flushed and
    closed, a replay says how many frames it sent. ``vimu run`` installs its own handlers. Returns the handler
    that was there (None when not in the main thread: no signals there)."""
    try:
        return signal.signal(signal.SIGTERM, _on_term)
    except ValueError:
        return None


if __name__ == "__main__":
    sys.exit(main())
