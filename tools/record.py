"""``vimu record``: record the bus to a log file through python-can's writers.

The format follows the file's extension (python-can's ``can.Logger``): ``.trc`` PEAK trace version 2.1, ``.asc``
Vector ASCII, ``.blf`` Vector binary, ``.log`` candump log, ``.csv``; also ``.txt`` (python-can's printer) and the
others python-can knows. ``-f FORMAT`` picks the format when the name has no extension (the extension is added);
a name without extension and without ``-f`` records PEAK ``.trc`` 2.1 (``.trc`` is added).

``--max-bytes N`` rotates the file when it grows past about N bytes (python-can's ``can.SizedRotatingLogger``:
the first file gets the given name, the following ones ``NAME_<date>_#001.EXT``, ...).
Recording stops after ``--duration`` seconds or on Ctrl-C; the file is flushed and closed either way.
The bus and the file are printed on stderr at start, the frame count at the end.
Exit codes: 0 recorded; 2 bad input or no bus.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import can
import can.util
from can.io.trc import TRCFileVersion, TRCWriter

from firmware_sim.bus import add_bus_arguments
from tools.canutils import BadInput, writer_suffixes
from tools.common import open_bus_or_report

DEFAULT_SUFFIX = ".trc"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("record", help="record the bus to a .trc/.asc/.blf/.log/.csv file (python-can writers)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_bus_arguments(p)
    p.add_argument("-o", "--output", required=True, metavar="FILE", help="the log file; its extension picks the format")
    p.add_argument("-f", "--format", metavar="FMT", help="format when FILE has no extension: trc (default), asc, "
                                                          "blf, log, csv, ...")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: at Ctrl-C)")
    p.add_argument("--max-bytes", type=int, default=0, metavar="N",
                   help="rotate to a new file when the current one exceeds about N bytes")
    p.set_defaults(func=main)


def resolve_path(output: str, fmt: str | None) -> Path:
    """The file to write: the extension picks the format; -f adds it when missing; the default is .trc."""
    path = Path(output)
    known = writer_suffixes()
    suffix = path.suffix.lower()
    if path.suffix.lower() == ".gz" and len(path.suffixes) >= 2:
        suffix = path.suffixes[-2].lower()
    if fmt is not None:
        want = "." + fmt.lower().lstrip(".")
        if want not in known:
            raise BadInput(f"unknown format {fmt!r} (known: {', '.join(s[1:] for s in known)})")
        if not path.suffix:
            return path.with_name(path.name + want)
        if suffix != want:
            raise BadInput(f"-f {fmt} does not match the extension of {output!r}")
        return path
    if not path.suffix:
        return path.with_name(path.name + DEFAULT_SUFFIX)
    if suffix not in known:
        raise BadInput(f"unknown log format {path.suffix!r} of {output!r} (known: {', '.join(known)})")
    return path


def open_writer(path: Path, max_bytes: int = 0) -> can.Listener:
    """A python-can writer for ``path``; a .trc writer writes PEAK version 2.1."""
    if max_bytes > 0:
        writer: can.Listener = can.SizedRotatingLogger(str(path), max_bytes=max_bytes)
        inner = getattr(writer, "writer", None)
        if isinstance(inner, TRCWriter):
            inner.file_version = TRCFileVersion.V2_1
        return writer
    writer = can.Logger(str(path))
    if isinstance(writer, TRCWriter):
        writer.file_version = TRCFileVersion.V2_1  # python-can's default; stated so a new default cannot change it
    return writer


def rotated_files(path: Path) -> list[Path]:
    """The files a (rotating) recording to ``path`` wrote, the first one first."""
    stem = path.name[: -len("".join(path.suffixes))] if path.suffixes else path.name
    stem = stem.split(".")[0]
    more = sorted(p for p in path.parent.glob(f"{stem}_*_#*{''.join(path.suffixes[-2:])}") if p != path)
    return ([path] if path.exists() else []) + more


def _file_channel(msg: can.Message) -> can.Message:
    """Log formats number their channels (python-can's writers read the digits of the channel name: "vcan0" -> 0,
    "can1" -> 1). A channel name whose digits are no channel number (a virtual bus named "bench-2241308", a
    multicast group) would overflow the BLF/ASC channel field: such a frame is written without a channel."""
    n = can.util.channel2int(msg.channel)
    if msg.channel is not None and (n is None or not 0 <= n <= 255):
        msg.channel = None
    return msg


def record(bus: can.BusABC, path: Path, duration: float | None = None, max_bytes: int = 0) -> int:
    """Record until ``duration`` seconds passed or Ctrl-C; the number of frames written."""
    writer = open_writer(path, max_bytes)
    count = 0
    end = None if duration is None else time.monotonic() + duration
    try:
        while True:
            timeout = 0.2 if end is None else min(0.2, end - time.monotonic())
            if timeout <= 0:
                break
            msg = bus.recv(timeout=timeout)
            if msg is not None:
                writer.on_message_received(_file_channel(msg))
                count += 1
    except KeyboardInterrupt:
        pass
    finally:
        writer.stop()  # flushes and closes
    return count


def main(args: argparse.Namespace) -> int:
    # bad input raises BadInput: tools.cli prints it in one line and exits 2 (--debug: the traceback)
    path = resolve_path(args.output, args.format)
    if args.duration is not None and not args.duration > 0:
        raise BadInput(f"--duration {args.duration:g}: must be > 0 s")
    if args.max_bytes < 0:
        raise BadInput(f"--max-bytes {args.max_bytes}: must be >= 0")
    if not path.parent.is_dir():
        raise BadInput(f"cannot write {str(path)!r}: no directory {str(path.parent)!r}")
    opened = open_bus_or_report(args, "record")
    if opened is None:
        return 2
    bus, choice = opened
    rot = f", rotating at {args.max_bytes} bytes" if args.max_bytes else ""
    print(f"vimu record: recording to {path}{rot} ({'Ctrl-C' if args.duration is None else f'{args.duration:g} s'})",
          file=sys.stderr, flush=True)
    try:
        count = record(bus, path, args.duration, args.max_bytes)
    except OSError as exc:
        print(f"vimu record: error: cannot write {str(path)!r}: {exc}", file=sys.stderr)
        return 2
    finally:
        bus.shutdown()
    files = rotated_files(path) if args.max_bytes else [path]
    where = str(path) if len(files) <= 1 else f"{len(files)} files: {', '.join(str(f) for f in files)}"
    print(f"vimu record: {count} frames -> {where}", file=sys.stderr)
    return 0
