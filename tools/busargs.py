"""``-i/--interface``, ``-c/--channel``, ``-b/--bitrate``: the bus options of every vimu program, and the bus they
open (:mod:`vimu.firmware_sim.bus` chooses it: the flags, python-can's configuration, the embedded default)."""
from __future__ import annotations

import argparse
from typing import Any

import can

from vimu.firmware_sim.bus import BusChoice, choose, open_bus


def add_bus_arguments(parser: argparse.ArgumentParser, again: bool = False) -> None:
    """``-i/-c/-b``. ``again=True`` adds them to a sub-command's parser as well (``vimu config get rate -c X``):
    there they set nothing unless given, so that the parent's values stand."""
    g = parser.add_argument_group("bus (python-can)")
    kw: dict[str, Any] = {"default": argparse.SUPPRESS} if again else {}
    g.add_argument("-i", "--interface", help="python-can interface, e.g. socketcan, pcan, virtual, udp_multicast",
                   **kw)
    g.add_argument("-c", "--channel", help="channel, e.g. vcan0, PCAN_USBBUS1, 239.74.163.2", **kw)
    g.add_argument("-b", "--bitrate", type=bitrate, help="bit rate in bit/s, e.g. 500000", **kw)


def bitrate(text: str) -> int:
    """``-b``: a positive whole number of bit/s."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of bit/s, e.g. 500000") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"{text} is not a positive number of bit/s")
    return value


def choice_of(args: argparse.Namespace) -> BusChoice:
    """The bus ``args``'s ``-i/-c/-b`` select (BusSelectionError when none can be)."""
    return choose(args.interface, args.channel, args.bitrate)


def open_from_args(args: argparse.Namespace, **extra: Any) -> tuple[can.BusABC, BusChoice]:
    """The bus of ``args``, open, and its choice; ``extra`` goes to ``can.Bus`` (e.g. ``can_filters``)."""
    choice = choice_of(args)
    return open_bus(choice, **extra), choice
