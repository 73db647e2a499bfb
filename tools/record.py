"""``vimu record``: record the bus to a log file through python-can's writers.

The format follows the file's extension (python-can's ``can.Logger``): ``.trc`` PEAK trace version 2.1, ``.asc``
Vector ASCII, ``.blf`` Vector binary, ``.log`` candump log, ``.csv``; also ``.txt`` (python-can's printer) and the
others python-can knows. ``-f FORMAT`` picks the format when the name has no extension (the extension is added);
a name without extension and without ``-f`` records PEAK ``.trc`` 2.1 (``.trc`` is added).

``--max-bytes N`` rotates the file when it has grown to about N bytes, with python-can's
``can.SizedRotatingLogger`` (formats ``.asc .blf .csv .log .txt``; not ``.trc``): the given name FILE always holds
the current, newest part; each time FILE is full it is closed and renamed ``NAME_<YYYY-MM-DDTHHMMSS>_#000.EXT``
(the local time of the rollover; ``#001``, ``#002``, ... for the following ones) in the same directory, and a new
FILE is started. In time order the parts are ``NAME_..._#000.EXT``, ``NAME_..._#001.EXT``, ..., FILE; the summary
at the end lists them in that order. (NAME is FILE's name up to its first dot, EXT its last one or two suffixes:
``lap.log`` rolls over to ``lap_2025-01-31T142501_#000.log``.)
--id-filter IDS records only those IDs, in the syntax of `vimu replay --id-filter` and candump's filters: 100,
100-10F, 100:7F0 (can_id:mask), 400~7F0 (inverse), comma-separated, any entry passing. They become python-can's
can_filters: on SocketCAN the kernel drops the other frames (a range is split into aligned ID:mask blocks); on other
interfaces python-can filters in recv. An inverse entry has no python-can filter: with one, every frame is received
and the filter runs in Python.
Recording stops after ``--duration`` seconds or on Ctrl-C; the file is flushed and closed either way (a ``.blf``
gets its final header only then: a killed recorder leaves a file ``vimu decode`` reports as not finalised).
The bus and the file are printed on stderr at start, the frame count and the files at the end.
Exit codes: 0 recorded; 2 bad input or no bus.
"""
from __future__ import annotations

import argparse
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from collections.abc import Callable

import can
import can.util
from can.io.trc import TRCFileVersion, TRCWriter
from can.typechecking import StringPathLike

from vimu.tools import argtypes
from vimu.tools.busargs import add_bus_arguments
from vimu.tools.canutils import ID_FILTER_SYNTAX, BadInput, bus_filter, parse_id_filter, writer_suffixes
from vimu.tools.common import add_out_argument, open_bus_of

DEFAULT_SUFFIX = ".trc"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("record", help="record the bus to a .trc/.asc/.blf/.log/.csv file (python-can writers)",
                       description=__doc__, formatter_class=argtypes.RawDescriptionHelpFormatter)
    add_bus_arguments(p)
    add_out_argument(p, "FILE", "the log file; its extension picks the format", required=True, aliases=["--output"])
    p.add_argument("-f", "--format", metavar="FMT", help="format when FILE has no extension: trc (default), asc, "
                                                          "blf, log, csv, ...")
    p.add_argument("--duration", type=argtypes.positive_seconds, metavar="S",
                   help="stop after S seconds (default: at Ctrl-C)")
    p.add_argument("--id-filter", metavar="IDS", help=f"record only these IDs, {ID_FILTER_SYNTAX}")
    p.add_argument("--max-bytes", type=argtypes.count(0), default=0, metavar="N",
                   help="rotate when FILE has about N bytes (.asc .blf .csv .log .txt): FILE keeps the newest part, "
                        "the full ones are renamed NAME_<YYYY-MM-DDTHHMMSS>_#000.EXT, #001, ... (oldest first); "
                        "default 0: one file")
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


def rotation_suffix_ok(path: Path) -> bool:
    """Whether python-can's SizedRotatingLogger writes this format (it picks the writer by the same suffixes)."""
    supported = getattr(can.SizedRotatingLogger, "_supported_formats", None)
    if not supported:
        return True  # a python-can that does not say: let it decide
    suffixes = [s.lower() for s in path.suffixes]
    return any("".join(suffixes[-n:]) in supported for n in range(len(suffixes), 0, -1))


def open_writer(path: Path, max_bytes: int = 0) -> can.Listener:
    """A python-can writer for ``path`` (rotating with ``max_bytes`` > 0); a .trc writer writes PEAK version 2.1."""
    if max_bytes > 0:
        return can.SizedRotatingLogger(str(path), max_bytes=max_bytes)
    writer = can.Logger(str(path))
    if isinstance(writer, TRCWriter):
        writer.file_version = TRCFileVersion.V2_1  # python-can's default; stated so a new default cannot change it
    return writer


def rotated_files(path: Path) -> list[Path]:
    """The files a rotating recording to ``path`` wrote, oldest first: the rolled-over parts
    ``NAME_<YYYY-MM-DDTHHMMSS>_#NNN.EXT`` by their time and number, then ``path`` itself (the newest part).

    The names are python-can's (``SizedRotatingLogger._default_name``: NAME is the name up to its first dot, EXT
    the last one or two suffixes). Parts left in the directory by an earlier recording to the same name are
    listed too (older, so first); :func:`record` reports exactly its own parts, in the order python-can wrote them.
    """
    path = Path(path)
    name = path.stem.split(".")[0]
    ext = "".join(path.suffixes[-2:])
    pattern = re.compile(re.escape(name) + r"_(\d{4}-\d{2}-\d{2}T\d{6})_#(\d+)" + re.escape(ext))
    rolled: list[tuple[str, int, Path]] = []
    for p in path.parent.iterdir() if path.parent.is_dir() else ():
        m = pattern.fullmatch(p.name)
        if m and p != path and p.is_file():
            rolled.append((m.group(1), int(m.group(2)), p))
    rolled.sort(key=lambda r: (r[0], r[1]))
    return [p for _, _, p in rolled] + ([path] if path.exists() else [])


def _file_channel(msg: can.Message) -> can.Message:
    """Log formats number their channels (python-can's writers read the digits of the channel name: "vcan0" -> 0,
    "can1" -> 1). A channel name whose digits are no channel number (a virtual bus named "bench-2241308", a
    multicast group) would overflow the BLF/ASC channel field: such a frame is written without a channel."""
    n = can.util.channel2int(msg.channel)
    if msg.channel is not None and (n is None or not 0 <= n <= 255):
        msg.channel = None
    return msg


@dataclass
class Recording:
    """What :func:`record` wrote."""

    frames: int
    #: the files written, oldest first (the given name last)
    files: list[Path]


def record(bus: can.BusABC, path: Path, duration: float | None = None, max_bytes: int = 0,
           keep: Callable[[int], bool] | None = None) -> Recording:
    """Record until ``duration`` seconds passed or Ctrl-C: the number of frames written and the files. ``keep``
    (an ID filter the bus cannot apply: :func:`bus_filter`) decides per arbitration ID; error frames are kept."""
    writer = open_writer(path, max_bytes)
    rolled: list[Path] = []
    if isinstance(writer, can.SizedRotatingLogger):
        def remember(default_name: StringPathLike) -> StringPathLike:
            """python-can's own name, unchanged; noted so that the summary lists exactly this recording's parts."""
            rolled.append(path.parent / Path(default_name).name)  # python-can's name is absolute
            return default_name

        writer.namer = remember
    count = 0
    end = None if duration is None else time.monotonic() + duration
    try:
        while True:
            timeout = 0.2 if end is None else min(0.2, end - time.monotonic())
            if timeout <= 0:
                break
            msg = bus.recv(timeout=timeout)
            if msg is not None and (keep is None or msg.is_error_frame or keep(msg.arbitration_id)):
                writer.on_message_received(_file_channel(msg))
                count += 1
    except KeyboardInterrupt:
        pass
    finally:
        writer.stop()  # flushes and closes
    return Recording(count, [p for p in rolled if p.exists()] + [path])


def main(args: argparse.Namespace) -> int:
    # bad input raises BadInput: vimu.tools.cli prints it in one line and exits 2 (--debug: the traceback)
    path = resolve_path(args.out, args.format)
    if args.duration is not None and not args.duration > 0:
        raise BadInput(f"--duration {args.duration:g}: must be > 0 s")
    if args.max_bytes < 0:
        raise BadInput(f"--max-bytes {args.max_bytes}: must be >= 0")
    if args.max_bytes and not rotation_suffix_ok(path):
        raise BadInput(f"--max-bytes: python-can rotates .asc .blf .csv .log .txt files, not {path.suffix or 'this'} "
                       f"({str(path)!r})")
    if not path.parent.is_dir():
        raise BadInput(f"cannot write {str(path)!r}: no directory {str(path.parent)!r}")
    id_filter = parse_id_filter(args.id_filter) if args.id_filter else None
    bus_kwargs, keep = bus_filter(id_filter)
    bus, choice = open_bus_of(args, "record", **bus_kwargs)
    rot = f", rotating at {args.max_bytes} bytes" if args.max_bytes else ""
    only = "" if id_filter is None else f", only IDs {id_filter.text}"
    print(f"vimu record: recording to {path}{rot}{only} "
          f"({'Ctrl-C' if args.duration is None else f'{args.duration:g} s'})", file=sys.stderr, flush=True)
    try:
        rec = record(bus, path, args.duration, args.max_bytes, keep)
    except OSError as exc:
        raise BadInput(f"cannot write {str(path)!r}: {exc}") from None
    finally:
        bus.shutdown()
    files = rec.files
    where = str(path) if len(files) <= 1 else f"{len(files)} files, oldest first: {', '.join(str(f) for f in files)}"
    print(f"vimu record: {rec.frames} frames -> {where}", file=sys.stderr)
    return 0
