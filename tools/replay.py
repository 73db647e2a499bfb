"""``vimu replay``: send the frames of a log file again, with their original timing.

The file is read with python-can's ``can.LogReader`` (``.trc .asc .blf .log .csv``, ...) and paced with
``can.MessageSync`` (the recorded timestamps; gaps longer than 60 s of replay time are shortened to 60 s, as
python-can does). ``--speed X`` plays X times faster (0.5: half speed). ``--loop`` starts again after the last
frame until Ctrl-C. ``--id-filter`` keeps only the given IDs, in hex as candump prints them: ``100,102-104``, or
candump's ``can_id:mask`` and ``can_id~mask`` (``200:7F0``), the syntax of ``vimu record`` and ``vimu monitor``.
Error frames in the log are not sent.

Configuration frames (standard ID 0x0E5: Unlock, parameter writes, Save, Reset, ...) are not sent unless
``--include-config`` is given: a node on the bus would apply a recording's configuration writes. How many were
left out is said on stderr at start. Before sending, the bus is listened to for ``--listen`` seconds (default
0.4; the node's cyclic frames come every 10 ms): IDs of the file that another node sends live are named in a
warning on stderr (the receivers will see both); the replay goes on.

The whole file is read before anything is sent: a missing, corrupt or empty file is a one-line error and exit 2,
with nothing sent; so is an incomplete one (a ``.blf`` shorter than its header says or never finalised, a text
log cut in the middle of a line, an ASC file without its ``End TriggerBlock``: see ``vimu decode``, which reads
what it can of such a file).
Exit codes: 0 replayed; 1 the bus refused a frame; 2 bad input (also an incomplete file) or no bus.
"""
from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Iterable, Sequence

import can

from vimu.tools import argtypes
from vimu.tools.busargs import add_bus_arguments
from vimu.firmware_sim.frames import CONFIG_ID
from vimu.tools.canutils import (ID_FILTER_SYNTAX, BadInput, IdFilter, format_frame, id_matches, load_log,
                                 parse_id_filter)
from vimu.tools.common import open_bus_of

DEFAULT_LISTEN_S = 0.4
MAX_LISTEN_S = 10.0
MAX_LISTEN_FRAMES = 100_000  # bounds the listening loop on a flooded bus as well


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", help="replay a log file on the bus with its original timing",
                       description=__doc__, formatter_class=argtypes.RawDescriptionHelpFormatter)
    add_bus_arguments(p)
    p.add_argument("file", metavar="FILE", help="a log file python-can reads: .trc .asc .blf .log .csv ...")
    p.add_argument("--speed", type=argtypes.positive_number, default=1.0, metavar="X",
                   help="replay X times as fast (default 1)")
    p.add_argument("--loop", action="store_true", help="start again after the last frame, until Ctrl-C")
    p.add_argument("--id-filter", metavar="IDS", help=f"only these IDs, {ID_FILTER_SYNTAX}")
    p.add_argument("--include-config", action="store_true",
                   help="send the frames on the configuration ID 0x0E5 too (left out by default)")
    p.add_argument("--listen", type=float, default=DEFAULT_LISTEN_S, metavar="S",
                   help=f"listen S seconds before sending, to warn about IDs sent live (default {DEFAULT_LISTEN_S:g};"
                        f" 0: do not listen)")
    p.add_argument("-v", "--verbose", action="store_true", help="print every frame sent")
    p.set_defaults(func=main)


def is_config(msg: can.Message) -> bool:
    """A frame of the configuration protocol: standard ID 0x0E5 (the node ignores an extended 0x000000E5)."""
    return msg.arbitration_id == CONFIG_ID and not msg.is_extended_id


def prepare(messages: Sequence[can.Message], speed: float = 1.0,
            id_filter: IdFilter | None = None) -> list[can.Message]:
    """The frames to send: filtered, error frames left out, timestamps scaled by 1/speed (fresh messages).
    Configuration frames are kept: :func:`split_config` leaves them out."""
    kept = [m for m in messages if not m.is_error_frame and id_matches(id_filter, m.arbitration_id)]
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


def split_config(frames: Sequence[can.Message]) -> tuple[list[can.Message], int]:
    """(the frames without the configuration frames, how many were left out)."""
    kept = [m for m in frames if not is_config(m)]
    return kept, len(frames) - len(kept)


def _key(msg: can.Message) -> tuple[int, bool]:
    return msg.arbitration_id, bool(msg.is_extended_id)


def format_ids(keys: Iterable[tuple[int, bool]]) -> str:
    """``0x100, 0x102, 0x01ABCDE0``: standard IDs with 3 hex digits, extended ones with 8."""
    return ", ".join(f"0x{i:08X}" if ext else f"0x{i:03X}" for i, ext in sorted(keys, key=lambda k: (k[1], k[0])))


def live_ids(bus: can.BusABC, seconds: float, max_frames: int = MAX_LISTEN_FRAMES) -> set[tuple[int, bool]]:
    """The (ID, extended) keys of the data frames heard on ``bus`` within ``seconds`` (at most ``max_frames``)."""
    heard: set[tuple[int, bool]] = set()
    end = time.monotonic() + seconds
    for _ in range(max_frames):
        left = end - time.monotonic()
        if left <= 0:
            break
        msg = bus.recv(timeout=left)
        if msg is None:
            break
        if not msg.is_error_frame:
            heard.add(_key(msg))
    return heard


def replay(bus: can.BusABC, frames: Sequence[can.Message], loop: bool = False, verbose: bool = False,
           counter: list[int] | None = None) -> int:
    """Send ``frames`` with their timing (once, or ``loop`` for ever); the number sent. ``counter[0]`` counts them
    as they go, so that an interrupted replay still knows how many left."""
    count = counter if counter is not None else [0]
    while True:
        for msg in can.MessageSync(frames, timestamps=True):
            bus.send(msg)
            count[0] += 1
            if verbose:
                print(format_frame(msg), flush=True)
        if not loop:
            return count[0]


def main(args: argparse.Namespace) -> int:
    # bad input raises BadInput: vimu.tools.cli prints it in one line and exits 2 (--debug: the traceback)
    if not 0 <= args.listen <= MAX_LISTEN_S:
        raise BadInput(f"--listen {args.listen:g}: must be 0 to {MAX_LISTEN_S:g} s")
    id_filter = parse_id_filter(args.id_filter) if args.id_filter else None
    log = load_log(args.file)
    if log.problem is not None:
        raise BadInput(f"cannot replay {args.file!r}: {log.problem}; {len(log.messages)} frames read, nothing sent")
    frames = prepare(log.messages, args.speed, id_filter)
    if not frames:
        raise BadInput(f"no frames in {args.file!r} pass the ID filter {args.id_filter}")
    left_out = 0
    if not args.include_config:
        frames, left_out = split_config(frames)
        if not frames:
            raise BadInput(f"nothing to send from {args.file!r}: its {left_out} frames are all on the configuration "
                           f"ID 0x{CONFIG_ID:03X} (--include-config sends them)")
    bus, choice = open_bus_of(args, "replay")
    sent = [0]
    try:
        if left_out:
            print(f"vimu replay: {left_out} frames on the configuration ID 0x{CONFIG_ID:03X} left out "
                  f"(--include-config sends them)", file=sys.stderr, flush=True)
        if args.listen > 0:
            both = live_ids(bus, args.listen) & {_key(m) for m in frames}
            if both:
                print(f"vimu replay: warning: {'IDs' if len(both) > 1 else 'ID'} {format_ids(both)} of the file "
                      f"{'are' if len(both) > 1 else 'is'} also sent live by another node on the bus (heard within "
                      f"{args.listen:g} s): receivers will see both", file=sys.stderr, flush=True)
        span = frames[-1].timestamp - frames[0].timestamp
        print(f"vimu replay: {len(frames)} frames, {span:.3f} s at speed {args.speed:g}"
              f"{', looping until Ctrl-C' if args.loop else ''}", file=sys.stderr, flush=True)
        replay(bus, frames, args.loop, args.verbose, sent)
    except KeyboardInterrupt:
        pass
    except can.CanError as exc:
        if getattr(args, "debug", False):
            raise
        print(f"vimu replay: error: the bus refused a frame: {exc}", file=sys.stderr)
        return 1
    finally:
        bus.shutdown()
    print(f"vimu replay: {sent[0]} frames sent", file=sys.stderr)
    return 0
