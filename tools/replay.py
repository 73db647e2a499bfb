"""``vimu replay``: send the frames of a log file again, with their original timing.

The file is read with python-can's ``can.LogReader`` (``.trc .asc .blf .log .csv``, ...) and paced with
``can.MessageSync`` (the recorded timestamps; gaps longer than 60 s of replay time are shortened to 60 s, as
python-can does). ``--speed X`` plays X times faster (0.5: half speed). ``--loop`` starts again after the last
frame until Ctrl-C. ``--id-filter`` keeps only the given IDs, in hex as candump prints them: ``100,102-104``.
Error frames in the log are not sent. The whole file is read before anything is sent: a missing, corrupt or
empty file is a one-line error and exit 2, with nothing sent.
Exit codes: 0 replayed; 1 the bus refused a frame; 2 bad input or no bus.
"""
from __future__ import annotations

import argparse
import sys
from typing import Sequence

import can

from firmware_sim.bus import add_bus_arguments
from tools.canutils import BadInput, format_frame, id_matches, parse_id_filter, read_log
from tools.common import open_bus_or_report


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", help="replay a log file on the bus with its original timing",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_bus_arguments(p)
    p.add_argument("file", metavar="FILE", help="a log file python-can reads: .trc .asc .blf .log .csv ...")
    p.add_argument("--speed", type=float, default=1.0, metavar="X", help="replay X times as fast (default 1)")
    p.add_argument("--loop", action="store_true", help="start again after the last frame, until Ctrl-C")
    p.add_argument("--id-filter", metavar="IDS", help="only these IDs (hex), ranges allowed: 100,102-104")
    p.add_argument("-v", "--verbose", action="store_true", help="print every frame sent")
    p.set_defaults(func=main)


def prepare(messages: Sequence[can.Message], speed: float = 1.0,
            ranges: Sequence[tuple[int, int]] | None = None) -> list[can.Message]:
    """The frames to send: filtered, error frames left out, timestamps scaled by 1/speed (fresh messages)."""
    kept = [m for m in messages if not m.is_error_frame and id_matches(ranges, m.arbitration_id)]
    if not kept:
        return []
    t0 = kept[0].timestamp
    out = []
    for m in kept:
        out.append(can.Message(
            timestamp=t0 + (m.timestamp - t0) / speed,
            arbitration_id=m.arbitration_id, is_extended_id=m.is_extended_id, is_remote_frame=m.is_remote_frame,
            dlc=m.dlc, data=None if m.is_remote_frame else bytes(m.data), is_fd=m.is_fd,
            bitrate_switch=m.bitrate_switch, error_state_indicator=m.error_state_indicator))
    return out


def replay(bus: can.BusABC, frames: Sequence[can.Message], loop: bool = False, verbose: bool = False) -> int:
    sent = 0
    while True:
        for msg in can.MessageSync(frames, timestamps=True):
            bus.send(msg)
            sent += 1
            if verbose:
                print(format_frame(msg), flush=True)
        if not loop:
            return sent


def main(args: argparse.Namespace) -> int:
    # bad input raises BadInput: tools.cli prints it in one line and exits 2 (--debug: the traceback)
    if not args.speed > 0:
        raise BadInput(f"--speed {args.speed:g}: must be > 0")
    ranges = parse_id_filter(args.id_filter) if args.id_filter else None
    frames = prepare(read_log(args.file), args.speed, ranges)
    if not frames:
        raise BadInput(f"no frames in {args.file!r} pass the ID filter {args.id_filter}")
    opened = open_bus_or_report(args, "replay")
    if opened is None:
        return 2
    bus, choice = opened
    span = frames[-1].timestamp - frames[0].timestamp
    print(f"vimu replay: {len(frames)} frames, {span:.3f} s at speed {args.speed:g}"
          f"{', looping until Ctrl-C' if args.loop else ''}", file=sys.stderr, flush=True)
    sent = 0
    try:
        sent = replay(bus, frames, args.loop, args.verbose)
    except KeyboardInterrupt:
        pass
    except can.CanError as exc:
        if getattr(args, "debug", False):
            raise
        print(f"vimu replay: error: the bus refused a frame: {exc}", file=sys.stderr)
        return 1
    finally:
        bus.shutdown()
    print(f"vimu replay: {sent} frames sent", file=sys.stderr)
    return 0
