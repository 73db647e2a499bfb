"""``vimu decode``: decode every frame of a log file through dbc/vimu.dbc.

One line per frame: the time in seconds since the first frame of the file, the ID, the message name and its
signals with units (choice names where the DBC has a value table). Frames the DBC does not know are printed
raw (candump-like). ``--base-id`` is the node's output base ID when it was moved (parameter can-id).

``--csv OUT`` writes the signals over time instead: columns ``t`` (seconds since the first frame), then
``Message.Signal`` for every signal seen in the file (in DBC order); one row per decoded frame with the values
of that frame's signals (physical values, numbers: choices are not replaced by names), the other cells empty.
An incomplete file (a ``.blf`` shorter than its header says or whose header was never finalised, as after a
killed recorder; a text log cut in the middle of a line, whose cut line is left out; an ASC file without its
``End TriggerBlock``; a ``.gz`` whose stream ends early) is decoded as far as it goes, with a one-line warning on
stderr naming the file and the number of frames read, and exit 1.
Exit codes: 0 done; 1 the file is incomplete (what could be read was printed or written); 2 bad input
(missing/corrupt/empty file).
"""
from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path
from typing import Any
from collections.abc import Iterator

import can

from vimu.tools import argtypes
from vimu.firmware_sim.frames import DBC_BASE_ID, Frames
from vimu.tools.canutils import BadInput, format_frame, load_log
from vimu.tools.common import add_out_argument


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("decode", help="decode a log file through the DBC (text, or signals over time as CSV)",
                       description=__doc__, formatter_class=argtypes.RawDescriptionHelpFormatter)
    p.add_argument("file", metavar="FILE", help="a log file python-can reads: .trc .asc .blf .log .csv ...")
    add_out_argument(p, "OUT.csv", "write the signals over time to OUT.csv (default: the frames decoded, as text on "
                                   "stdout)", aliases=["--csv"])
    p.add_argument("--base-id", type=argtypes.base_id, default=DBC_BASE_ID, metavar="ID",
                   help="base ID of the output messages in the file (default 0x100)")
    p.set_defaults(func=main)


def decoded_frames(messages: list[can.Message], frames: Frames, decode_choices: bool = True
                   ) -> Iterator[tuple[float, can.Message, str | None, dict[str, Any] | None, str | None]]:
    """(t since the first frame, message, name or None, signals or None, decode error or None) per frame."""
    from cantools.database.errors import DecodeError  # loaded with the frames' DBC already

    t0 = messages[0].timestamp
    for m in messages:
        t = m.timestamp - t0
        try:
            d = frames.decode(m, decode_choices=decode_choices)
        except DecodeError as exc:  # a known ID with a wrong length or a bad mux value
            msg = frames.lookup(m.arbitration_id, m.is_extended_id)
            yield t, m, msg.name if msg else None, None, str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            continue
        if d is None:
            yield t, m, None, None, None
        else:
            yield t, m, d.name, d.signals, None


def _fmt_value(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def format_line(t: float, m: can.Message, name: str | None, signals: dict[str, Any] | None,
                error: str | None, frames: Frames) -> str:
    head = f"{t:12.6f} {format_frame(m)}" if signals is None else f"{t:12.6f} {m.arbitration_id:>8X}  {name}"
    if error is not None:
        return f"{head}  ({name}: cannot decode: {error})"
    if signals is None:
        return head
    msg = frames.message(name)  # type: ignore[arg-type]
    parts = []
    for key, value in signals.items():
        unit = msg.get_signal_by_name(key).unit
        parts.append(f"{key}={_fmt_value(value)}" + (f" {unit}" if unit and not isinstance(value, str)
                                                        and not hasattr(value, "name") else ""))
    return f"{head}  " + ", ".join(parts)


def write_csv(out: Path, messages: list[can.Message], frames: Frames) -> tuple[int, list[str]]:
    rows: list[dict[str, Any]] = []
    seen: set[str] = set()
    for t, _m, name, signals, _err in decoded_frames(messages, frames, decode_choices=False):
        if signals is None:
            continue
        row: dict[str, Any] = {"t": f"{t:.6f}"}
        for key, value in signals.items():
            col = f"{name}.{key}"
            seen.add(col)
            row[col] = value
        rows.append(row)
    order = [f"{m.name}.{s.name}" for m in frames.db.messages for s in m.signals]
    columns = ["t"] + [c for c in order if c in seen]
    with open(out, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=columns, restval="")
        w.writeheader()
        w.writerows(rows)
    return len(rows), columns


def main(args: argparse.Namespace) -> int:
    # bad input raises BadInput: vimu.tools.cli prints it in one line and exits 2 (--debug: the traceback)
    log = load_log(args.file)
    messages = log.messages
    if args.out and not Path(args.out).resolve().parent.is_dir():
        raise BadInput(f"cannot write {args.out!r}: no such directory")
    frames = Frames(args.base_id)
    if log.problem is not None:  # first: `vimu decode x.blf | head` shows it too
        print(f"vimu decode: warning: {log.warning()}", file=sys.stderr, flush=True)
    rc = 0 if log.problem is None else 1
    if args.out:
        n, columns = write_csv(Path(args.out), messages, frames)
        print(f"vimu decode: {n} decoded frames of {len(messages)}, {len(columns) - 1} signals -> {args.out}",
              file=sys.stderr)
        return rc
    for t, m, name, signals, error in decoded_frames(messages, frames):
        print(format_line(t, m, name, signals, error, frames))
    return rc
