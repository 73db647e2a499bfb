"""What the subcommands share: opening the bus the python-can way, with the one-line error and the bus line."""
from __future__ import annotations

import argparse
import sys
from typing import Any

import can

from firmware_sim.bus import BusChoice, open_from_args
from firmware_sim.errors import VimuError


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
