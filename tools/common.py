"""What the subcommands share: opening the bus the python-can way, with the one-line error and the bus line; the
``-o/--out`` option; the exit codes of no node and of an interruption."""
from __future__ import annotations

import argparse
import signal
import sys
from contextlib import contextmanager
from typing import Any, Iterator, Sequence

import can

from vimu.firmware_sim.bus import BusChoice, open_from_args
from vimu.firmware_sim.errors import VimuError


#: the exit code of every tool when no node answers on 0x0E5 (1 is the tool's own failure: a NACK, a deviation
#: beyond the tolerance; 2 bad input or no bus)
NO_NODE = 3


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where Ctrl-C raises KeyboardInterrupt (:func:`sigterm_interrupts`)."""


@contextmanager
def sigterm_interrupts() -> Iterator[None]:
    """Within: SIGTERM raises :class:`Terminated` (a KeyboardInterrupt), so that the tool stops as on Ctrl-C and can
    tell which one it was (:func:`interruption`). Nothing changes outside the main thread (no signals there)."""

    def on_term(signum: int, frame: object) -> None:
        raise Terminated

    try:
        old = signal.signal(signal.SIGTERM, on_term)
    except ValueError:
        old = None
    try:
        yield
    finally:
        if old is not None:
            signal.signal(signal.SIGTERM, old)


def interruption(exc: KeyboardInterrupt) -> tuple[str, int]:
    """What interrupted the tool and its exit code, 128 + the signal as a shell reports it: (Ctrl-C, 130) or
    (SIGTERM, 143)."""
    return ("SIGTERM", 128 + signal.SIGTERM) if isinstance(exc, Terminated) else ("Ctrl-C", 128 + signal.SIGINT)


def open_bus_or_report(args: argparse.Namespace, prog: str, **extra: Any) -> tuple[can.BusABC, BusChoice] | None:
    """The bus of ``args`` (flags, python-can's configuration, the embedded default), announced on stderr as
    ``vimu PROG: bus ...``; None after a one-line error on stderr (the caller exits 2). ``extra`` goes to
    ``can.Bus`` (e.g. ``can_filters``)."""
    try:
        bus, choice = open_from_args(args, **extra)
    except VimuError as exc:
        print(f"vimu {prog}: error: {exc}", file=sys.stderr)
        return None
    print(f"vimu {prog}: bus {choice.describe()}", file=sys.stderr, flush=True)
    return bus, choice


def int_auto(text: str) -> int:
    """An integer in any base Python reads: 0x200, 512, 0o1000."""
    return int(text, 0)


def add_out_argument(p: argparse.ArgumentParser, metavar: str, help: str, required: bool = False,
                     aliases: Sequence[str] = (), **kwargs: Any) -> None:
    """``-o/--out``: the output file or folder, the same flag in every vimu program (``args.out``). ``aliases``:
    the spellings a program had before (``--output``), still taken but not shown in ``--help``."""
    target: Any = p.add_mutually_exclusive_group(required=True) if required else p
    target.add_argument("-o", "--out", dest="out", metavar=metavar, help=help, **kwargs)
    kwargs.pop("default", None)
    for alias in aliases:
        target.add_argument(alias, dest="out", metavar=metavar, help=argparse.SUPPRESS, default=argparse.SUPPRESS,
                            **kwargs)
