"""What the subcommands share: opening the bus the python-can way, with the bus line; the ``-o/--out`` option; the
exit codes of no node and of an interruption; the signals (SIGTERM as Ctrl-C, or a loop that runs until one)."""
from __future__ import annotations

import argparse
import signal
import sys
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any
from collections.abc import Callable, Iterator, Sequence

if TYPE_CHECKING:  # python-can only for a tool that opens a bus (`vimu --help` loads none of it)
    import can

    from vimu.firmware_sim.bus import BusChoice


#: the exit code of every tool when no node answers on 0x0E5 (1 is the tool's own failure: a NACK, a deviation
#: beyond the tolerance; 2 bad input or no bus)
NO_NODE = 3


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where Ctrl-C raises KeyboardInterrupt (:func:`sigterm_interrupts`)."""


@contextmanager
def on_signals(handler: Callable[[int, Any], None], signums: Sequence[int]) -> Iterator[None]:
    """Within: ``handler`` handles the signals ``signums``; the handlers that were there come back after. Nothing
    changes outside the main thread (no signals there). What every "until a signal" of the tools is made of."""
    old: dict[int, Any] = {}
    try:
        for s in signums:
            old[s] = signal.signal(s, handler)
    except ValueError:  # not the main thread
        pass
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


@contextmanager
def sigterm_interrupts() -> Iterator[None]:
    """Within: SIGTERM raises :class:`Terminated` (a KeyboardInterrupt), so that the tool stops as on Ctrl-C and can
    tell which one it was (:func:`interruption`): a recording is flushed and closed, a replay says how many frames
    it sent. ``vimu`` runs every tool so (:func:`vimu.tools.cli.main`)."""

    def on_term(signum: int, frame: object) -> None:
        raise Terminated

    with on_signals(on_term, (signal.SIGTERM,)):
        yield


@contextmanager
def until_signal() -> Iterator[Callable[[], bool]]:
    """Within: Ctrl-C and SIGTERM interrupt nothing, they ask a loop to stop: yields ``stopped()``, true once one
    came, for a scheduler's ``should_stop`` (``vimu run``, ``vimu rig``, ``vimu gps`` end their cycle first)."""
    came: list[int] = []

    def on_signal(signum: int, frame: object) -> None:
        came.append(signum)

    with on_signals(on_signal, (signal.SIGINT, signal.SIGTERM)):
        yield lambda: bool(came)


def interruption(exc: KeyboardInterrupt) -> tuple[str, int]:
    """What interrupted the tool and its exit code, 128 + the signal as a shell reports it: (Ctrl-C, 130) or
    (SIGTERM, 143)."""
    return ("SIGTERM", 128 + signal.SIGTERM) if isinstance(exc, Terminated) else ("Ctrl-C", 128 + signal.SIGINT)


def open_bus_of(args: argparse.Namespace, prog: str, **extra: Any) -> tuple[can.BusABC, BusChoice]:
    """The bus of ``args`` (flags, python-can's configuration, the embedded default), open and announced on stderr
    as ``vimu PROG: bus ...``. ``extra`` goes to ``can.Bus`` (e.g. ``can_filters``). No bus: BusSelectionError,
    which :func:`vimu.tools.cli.main` prints as one line, exit 2."""
    from vimu.tools.busargs import open_from_args

    bus, choice = open_from_args(args, **extra)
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
