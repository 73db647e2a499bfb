"""Shared helpers of the file and send tools: can-utils frame syntax, candump-like lines, ID filters, log files.

Everything on the wire and in files goes through python-can (buses, ``can.LogReader``, ``can.Logger``); this module
parses and formats text, and tells a complete log file from a truncated one (:func:`load_log`: python-can's
readers plus checks of the file size against the BLF header, of the last line, of the ASC trailer).
"""
from __future__ import annotations

import io
import locale
import logging
import re
import sqlite3
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from collections.abc import Callable, Iterable

import can
import can.io.blf
import can.io.logger
import can.io.player
from can.typechecking import CanFilter

from vimu.firmware_sim.errors import VimuError

MAX_STD_ID = 0x7FF
MAX_EXT_ID = 0x1FFFFFFF
BLF_FILE_HEADER_SIZE = can.io.blf.FILE_HEADER_SIZE  # 144: what BLFWriter's first, unfinalised header says


class BadInput(VimuError, ValueError):
    """Bad command-line input: the tool prints it in one line and exits 2 without sending anything."""


_FRAME_RE = re.compile(r"^(?P<id>[0-9A-Fa-f]+)#(?P<rest>.*)$")


def parse_frame(text: str) -> can.Message:
    """A frame in can-utils ``cansend`` syntax.

    ``<id>#<data>``: ``id`` is 3 hex digits (standard 11-bit frame) or 8 hex digits (extended 29-bit frame, even when
    the value is below 0x800); ``data`` is 0 to 8 bytes as hex digit pairs, optionally separated by ``.``
    (``0E5#01.02.03``). ``<id>#R`` is a remote frame with DLC 0, ``<id>#R<dlc>`` one with DLC 0..8. CAN FD
    (``<id>##<flags><data>``) is not supported.
    """
    s = text.strip()
    m = _FRAME_RE.match(s)
    if not m:
        raise BadInput(f"malformed frame {text!r}: expected <id>#<data> in can-utils syntax, e.g. 0E5#0102 or 123#R")
    ident, rest = m.group("id"), m.group("rest")
    if len(ident) == 3:
        extended = False
        arb = int(ident, 16)
        if arb > MAX_STD_ID:
            raise BadInput(f"malformed frame {text!r}: standard ID 0x{arb:03X} is above 0x7FF "
                           f"(use 8 hex digits for an extended ID)")
    elif len(ident) == 8:
        extended = True
        arb = int(ident, 16)
        if arb > MAX_EXT_ID:
            raise BadInput(f"malformed frame {text!r}: extended ID 0x{arb:08X} is above 0x1FFFFFFF")
    else:
        raise BadInput(f"malformed frame {text!r}: the ID must have 3 hex digits (standard) or 8 (extended), "
                       f"not {len(ident)}")
    if rest.startswith("#"):
        raise BadInput(f"malformed frame {text!r}: CAN FD frames (##) are not supported")
    if rest[:1] in ("R", "r"):
        dlc_text = rest[1:]
        if dlc_text == "":
            dlc = 0
        elif re.fullmatch(r"[0-9]", dlc_text):
            dlc = int(dlc_text)
            if dlc > 8:
                raise BadInput(f"malformed frame {text!r}: DLC {dlc} > 8")
        else:
            raise BadInput(f"malformed frame {text!r}: a remote frame is <id>#R or <id>#R<dlc 0..8>")
        return can.Message(arbitration_id=arb, is_extended_id=extended, is_remote_frame=True, dlc=dlc, data=None)
    if rest.startswith(".") or rest.endswith(".") or ".." in rest:
        raise BadInput(f"malformed frame {text!r}: '.' goes only between data bytes")
    hexdigits = rest.replace(".", "")
    if not re.fullmatch(r"[0-9A-Fa-f]*", hexdigits):
        raise BadInput(f"malformed frame {text!r}: data must be hex digits (optionally '.' between bytes)")
    for group in rest.split("."):
        if len(group) % 2:
            raise BadInput(f"malformed frame {text!r}: odd number of hex digits in data {group!r}")
    data = bytes.fromhex(hexdigits)
    if len(data) > 8:
        raise BadInput(f"malformed frame {text!r}: {len(data)} data bytes, DLC > 8 (classic CAN carries at most 8)")
    return can.Message(arbitration_id=arb, is_extended_id=extended, data=data)


def format_id(msg: can.Message) -> str:
    return f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"


def format_frame(msg: can.Message) -> str:
    """A candump-like line: ``0E5   [8]  01 00 00 00 56 49 4D 55`` (``123   [4]  remote request``)."""
    ident = format_id(msg)
    if msg.is_remote_frame:
        return f"{ident:>8}   [{msg.dlc}]  remote request"
    data = " ".join(f"{b:02X}" for b in msg.data)
    return f"{ident:>8}   [{msg.dlc}]  {data}".rstrip()


def format_cansend(msg: can.Message) -> str:
    """The frame back in cansend syntax (``0E5#0102``, ``123#R4``)."""
    if msg.is_remote_frame:
        return f"{format_id(msg)}#R{msg.dlc if msg.dlc else ''}"
    return f"{format_id(msg)}#{bytes(msg.data).hex().upper()}"


# --- ID filters ------------------------------------------------------------------------------------------------
ID_FILTER_SYNTAX = ("in hex as candump prints them (a 0x prefix is allowed), comma-separated: 100 (one ID), "
                    "100-10F (a range, inclusive), 100:7F0 (candump's can_id:mask: ID & mask == 100 & mask), "
                    "400~7F0 (candump's inverse: ID & mask != 400 & mask); a frame passes when one entry matches")


@dataclass(frozen=True)
class IdRule:
    """One entry of an ID filter: the IDs ``lo`` to ``hi``, or with ``mask`` candump's ``lo:mask`` (``lo~mask``
    with ``inverse``). IDs are compared on their 29 bits: an entry matches standard and extended frames alike, as
    candump's ``123:7FF`` does."""

    lo: int
    hi: int
    mask: int | None = None
    inverse: bool = False

    def matches(self, arbitration_id: int) -> bool:
        if self.mask is None:
            return self.lo <= arbitration_id <= self.hi
        return ((arbitration_id ^ self.lo) & self.mask == 0) != self.inverse

    def can_filters(self) -> list[CanFilter]:
        """python-can's ``can_filters`` for this entry (a range as aligned blocks, one mask each); not for an
        inverse entry (python-can's filters have no "not")."""
        if self.inverse:
            raise ValueError("an inverse entry has no python-can filter")
        if self.mask is not None:
            return [{"can_id": self.lo & self.mask, "can_mask": self.mask}]
        out: list[CanFilter] = []
        lo = self.lo
        while lo <= self.hi:
            size = lo & -lo if lo else 1 << 29  # the largest block aligned at lo ...
            while lo + size - 1 > self.hi:  # ... that ends inside the range
                size >>= 1
            out.append({"can_id": lo, "can_mask": MAX_EXT_ID & ~(size - 1)})
            lo += size
        return out


@dataclass(frozen=True)
class IdFilter:
    """The ``--id-filter`` of replay, record and monitor (:func:`parse_id_filter`): a frame passes when one rule
    matches its ID."""

    text: str
    rules: tuple[IdRule, ...]

    def matches(self, arbitration_id: int) -> bool:
        return any(r.matches(arbitration_id) for r in self.rules)

    def can_filters(self) -> list[CanFilter] | None:
        """python-can's ``can_filters`` (on SocketCAN the kernel filters; elsewhere python-can does, in ``recv``);
        None when a rule is inverse: then the caller passes every frame and filters with :meth:`matches`."""
        if any(r.inverse for r in self.rules):
            return None
        return [f for r in self.rules for f in r.can_filters()]


def _hex_id(text: str, whole: str, part: str) -> int:
    try:
        value = int(text.strip(), 16)
    except ValueError:
        raise BadInput(f"bad ID filter {whole!r}: {part!r} is not a hex ID, range, ID:mask or ID~mask "
                       f"(e.g. 100,102-104,200:7F0)") from None
    if value < 0 or value > MAX_EXT_ID:
        raise BadInput(f"bad ID filter {whole!r}: {text.strip()!r} in {part!r} is not a CAN ID or mask "
                       f"(0 to 1FFFFFFF)")
    return value


def parse_id_filter(text: str) -> IdFilter:
    """``100,102-104,0x7F0,200:7F0,400~7F0``: see :data:`ID_FILTER_SYNTAX`; a :class:`BadInput` names the entry
    that is wrong."""
    rules: list[IdRule] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            raise BadInput(f"bad ID filter {text!r}: empty entry")
        for sep, inverse in ((":", False), ("~", True)):
            if sep in part:
                ident, _, mask = part.partition(sep)
                rules.append(IdRule(_hex_id(ident, text, part), _hex_id(ident, text, part),
                                    _hex_id(mask, text, part), inverse))
                break
        else:
            bounds = part.split("-")
            if len(bounds) > 2:
                raise BadInput(f"bad ID filter {text!r}: {part!r} is not an ID or a range lo-hi")
            lo, hi = _hex_id(bounds[0], text, part), _hex_id(bounds[-1], text, part)
            if lo > hi:
                raise BadInput(f"bad ID filter {text!r}: range {part!r} is reversed")
            rules.append(IdRule(lo, hi))
    return IdFilter(text, tuple(rules))


def id_matches(id_filter: IdFilter | None, arbitration_id: int) -> bool:
    return id_filter is None or id_filter.matches(arbitration_id)


def bus_filter(id_filter: IdFilter | None, also: Iterable[int] = ()
               ) -> tuple[dict[str, list[CanFilter]], Callable[[int], bool] | None]:
    """(``can.Bus`` keyword arguments, the filter in Python) for an ``--id-filter``: python-can's ``can_filters``
    when they can express it (the standard IDs ``also`` added: the caller's own), and :meth:`IdFilter.matches` per
    frame always (without ``also``). The kernel's filter saves the wake-ups; the check in Python drops what came
    before it: python-can binds a SocketCAN socket before it sets its filters, so a frame of another ID can be
    queued in between (one 0x105 frame in a ``--id-filter 100-102`` monitor's output on vcan0)."""
    if id_filter is None:
        return {}, None
    filters = id_filter.can_filters()
    if filters is None:
        return {}, id_filter.matches
    extra: list[CanFilter] = [{"can_id": i, "can_mask": MAX_EXT_ID, "extended": False} for i in also
                              if not id_filter.matches(i)]
    return {"can_filters": filters + extra}, id_filter.matches


# --- log files -------------------------------------------------------------------------------------------------
def writer_suffixes() -> list[str]:
    return sorted(can.io.logger.MESSAGE_WRITERS)


def reader_suffixes() -> list[str]:
    return sorted(can.io.player.MESSAGE_READERS)


@dataclass
class LogContents:
    """What :func:`load_log` read: the messages and, when the file is incomplete, why (else None)."""

    path: Path
    messages: list[can.Message]
    #: e.g. "truncated: 1594 of the 2658 bytes its BLF header gives"; None for a complete file
    problem: str | None = None

    def warning(self) -> str:
        """The one-line warning for an incomplete file: the file, why, and how many frames were read."""
        return f"{self.path}: {self.problem}; {len(self.messages)} frames read"


TEXT_SUFFIXES = (".asc", ".trc", ".log", ".csv")
#: what python-can's readers raise on a file they cannot parse (read in can/io): the text readers' int()/split()
#: (ValueError, IndexError, KeyError: a TRC column), BLF's BLFParseError, struct.error and zlib.error, TRC's
#: NotImplementedError (a version it does not read), sqlite3's DatabaseError, gzip's EOFError and BadGzipFile (OSError)
READER_ERRORS: tuple[type[Exception], ...] = (
    ValueError, IndexError, KeyError, NotImplementedError, EOFError, OSError, struct.error, zlib.error,
    sqlite3.Error, can.io.blf.BLFParseError, can.CanError)
#: the formats python-can reads, by suffix, as a user knows them (for "not a CAN log in ... format")
FORMAT_NAMES = {".asc": "Vector ASC", ".blf": "Vector BLF", ".csv": "python-can CSV", ".log": "candump -L",
                ".trc": "PEAK TRC", ".mf4": "ASAM MF4", ".db": "python-can SQLite", ".txt": "python-can text"}
#: python-can's CSV header (its CSVWriter's first line, which its CSVReader expects)
CSV_HEADER = "timestamp,arbitration_id,extended,remote,error,dlc,data"
_ASC_BEGIN = re.compile(rb"^\s*begin\s+triggerblock\b", re.IGNORECASE | re.MULTILINE)
_ASC_END = re.compile(rb"^\s*end\s+triggerblock\s*$", re.IGNORECASE)
_PROBE = 64 * 1024  # bytes read from the start and the end of a text log for the checks below


def _format_suffix(p: Path) -> tuple[str, bool]:
    """The format's suffix (``.log`` for ``x.log.gz``) and whether the file is gzip-compressed."""
    suffixes = [s.lower() for s in p.suffixes]
    if suffixes and suffixes[-1] == ".gz":
        return (suffixes[-2] if len(suffixes) >= 2 else ""), True
    return (suffixes[-1] if suffixes else ""), False


def _text_checks(p: Path, suffix: str) -> tuple[str | None, int | None]:
    """(problem, length of the complete lines) of an uncompressed text log, from its first and last bytes.

    A file that does not end in a newline was cut in the middle of a line: every writer (python-can, candump,
    PCAN-View, Vector) ends its lines; the cut line is not handed to python-can's reader (a candump line cut in
    its data would read as a shorter frame). A Vector ASCII file with a ``Begin Triggerblock`` must end with
    ``End TriggerBlock`` (python-can's ASCWriter writes it on stop). Other text formats have no trailer: a file cut
    exactly at the end of a line cannot be told from a complete one.
    """
    size = p.stat().st_size
    if size == 0:
        return None, None
    with open(p, "rb") as fh:
        head = fh.read(_PROBE)
        fh.seek(max(0, size - _PROBE))
        tail = fh.read()
    if not tail.endswith(b"\n"):
        last_newline = tail.rfind(b"\n")
        complete = 0 if last_newline < 0 else size - len(tail) + last_newline + 1
        if last_newline < 0 and size > len(tail):  # one line longer than the probe: find its start
            with open(p, "rb") as fh:
                data = fh.read()
            complete = data.rfind(b"\n") + 1
        return "truncated: the last line is cut off", complete
    if suffix == ".asc" and _ASC_BEGIN.search(head):
        lines = [line for line in tail.splitlines() if line.strip()]
        if not lines or not _ASC_END.match(lines[-1]):
            return "truncated: no End TriggerBlock at the end (cut off, or the recorder did not stop)", None
    return None, None


def _blf_checks(p: Path, reader: can.BLFReader) -> str | None:
    """Compare the BLF file header with the file on disk.

    python-can's BLFWriter writes a header with file size 0x90 (the header alone) and 0 objects at the start and
    the real sizes on ``stop()``: a file whose header still says so has not been finalised (a killed recorder). A
    finalised file shorter than its header's size was truncated; one longer was written on after finalising.
    """
    header_size = getattr(reader, "file_size", None)
    objects = getattr(reader, "object_count", None)
    actual = p.stat().st_size
    if not isinstance(header_size, int):
        return None
    if header_size <= BLF_FILE_HEADER_SIZE and not objects:
        if actual > BLF_FILE_HEADER_SIZE:
            return "not finalised: its BLF header gives no size or object count (the recorder did not stop)"
        return None
    if actual < header_size:
        return f"truncated: {actual} of the {header_size} bytes its BLF header gives"
    if actual > header_size:
        return f"not finalised: {actual} bytes, its BLF header gives {header_size}"
    return None


class _ReaderWarnings(logging.Handler):
    """The warnings python-can's readers log while they read (a TRC line they cannot parse and skip, an ASC frame
    whose DLC disagrees with its data, a BLF object of an unknown kind): held back from stderr, where logging's
    last-resort handler would print one line per entry, and told as one problem of the file."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.records: list[logging.LogRecord] = []
        self._logger = logging.getLogger("can")
        self._propagate = True

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)

    def __enter__(self) -> _ReaderWarnings:
        self._propagate = self._logger.propagate
        self._logger.addHandler(self)
        self._logger.propagate = False
        return self

    def __exit__(self, *exc: object) -> None:
        self._logger.removeHandler(self)
        self._logger.propagate = self._propagate

    def problem(self) -> str | None:
        """``damaged: python-can's reader skipped or changed N entries (the first: ...)``, None without warnings."""
        if not self.records:
            return None
        first = " ".join(self.records[0].getMessage().split())
        first = first if len(first) <= 80 else first[:77] + "..."
        n = len(self.records)
        return f"damaged: python-can's reader skipped or changed {n} {'entry' if n == 1 else 'entries'} ({first})"


def load_log(path: str | Path) -> LogContents:
    """Every message of a log file, read with python-can's readers (format by suffix, ``.gz`` allowed), and
    whether the file is complete.

    Incomplete (``problem`` set, the messages are the frames before the damage, in order):

    * ``.blf``: the file is shorter than its header says, or the header was never finalised (see
      :func:`_blf_checks`); python-can reads such a file partially without a word;
    * ``.asc .trc .log .csv``: the last line is cut off (it is left out), or an ASC file lacks its
      ``End TriggerBlock`` (see :func:`_text_checks`);
    * ``.gz``: the compressed stream ends early;
    * any format: python-can's reader warned while it read (an entry it skipped or changed, e.g. a TRC line it
      cannot parse: see :class:`_ReaderWarnings`); the messages are those it read, the warnings one problem.

    A missing, unreadable, corrupt or empty file is a :class:`BadInput` with a one-line message in words (no
    Python exception text: ``--debug`` shows it); so is an incomplete file with no frame at all.
    """
    p = Path(path)
    if not p.is_file():
        raise BadInput(f"cannot read {str(p)!r}: no such file")
    if p.stat().st_size == 0:
        raise BadInput(f"cannot read {str(p)!r}: an empty file (0 bytes), no CAN log")
    suffix, gzipped = _format_suffix(p)
    problem: str | None = None
    complete_bytes: int | None = None
    try:
        if suffix in TEXT_SUFFIXES and not gzipped:
            problem, complete_bytes = _text_checks(p, suffix)
        if complete_bytes is not None:
            # the complete lines only, to python-can's reader for the suffix (decoded as it decodes a file)
            with open(p, "rb") as fh:
                text = fh.read(complete_bytes).decode(locale.getpreferredencoding(False))
            # python-can's text readers take an open file as well as a path (their own docs); the stubs say path
            reader = can.io.player.MESSAGE_READERS[suffix](io.StringIO(text))  # type: ignore[arg-type]
        else:
            reader = can.LogReader(str(p))
    except ValueError as exc:  # unknown suffix (UnicodeDecodeError is a ValueError too: see below)
        if isinstance(exc, UnicodeDecodeError):
            raise BadInput(f"cannot read {str(p)!r}: corrupt {p.suffix} file ({exc})") from exc
        raise BadInput(f"cannot read {str(p)!r}: {exc} (known: {', '.join(reader_suffixes())})") from exc
    except (OSError, ImportError) as exc:
        raise BadInput(f"cannot read {str(p)!r}: {exc.strerror if isinstance(exc, OSError) and exc.strerror else exc}"
                       ) from exc
    except READER_ERRORS as exc:  # a reader that checks the header at once (BLFParseError, struct.error, ...)
        raise BadInput(f"cannot read {str(p)!r}: {_not_a_log(p, suffix, gzipped)}") from exc
    messages: list[can.Message] = []
    error: Exception | None = None
    skipped = _ReaderWarnings()
    try:
        with reader, skipped:
            for msg in reader:
                messages.append(msg)
    except EOFError:  # gzip: "Compressed file ended before the end-of-stream marker was reached"
        problem = problem or "truncated: the compressed stream ends early"
    except READER_ERRORS as exc:  # every reader has its own parse errors
        error = exc
    if messages:  # with no frame at all the file is no log of this format (below)
        problem = problem or skipped.problem()
    blf_problem = _blf_checks(p, reader) if isinstance(reader, can.BLFReader) and not gzipped else None
    problem = problem or blf_problem
    if error is not None and blf_problem is None:
        # a BLF shorter than its header says may end inside an object (struct.error, BLFParseError): that is the
        # truncation; a parse error in the complete lines of a text log is a corrupt file
        if not messages:
            raise BadInput(f"cannot read {str(p)!r}: {_not_a_log(p, suffix, gzipped)}") from error
        raise BadInput(f"cannot read {str(p)!r}: corrupt {p.suffix} file: python-can's reader stopped after "
                       f"{len(messages)} frames, at an entry it cannot parse") from error
    if not messages:
        if problem is not None:
            raise BadInput(f"cannot read {str(p)!r}: {problem}; no frames in it")
        raise BadInput(f"cannot read {str(p)!r}: no CAN frames in it (empty, or not a {p.suffix} log)")
    return LogContents(p, messages, problem)


def _not_a_log(p: Path, suffix: str, gzipped: bool) -> str:
    """Why python-can's reader for ``suffix`` found no frame in ``p``, in words: ``not a CAN log in python-can CSV
    format (its first line is 'a,b,c'; python-can's CSV begins timestamp,arbitration_id,...)``."""
    what = f"not a CAN log in {FORMAT_NAMES.get(suffix, suffix or 'any')} format"
    if suffix == ".blf" and not gzipped:
        size = p.stat().st_size
        with open(p, "rb") as fh:
            magic = fh.read(4)
        if size < BLF_FILE_HEADER_SIZE:
            return f"{what} ({size} byte{'s' if size != 1 else ''}, shorter than a BLF file header)"
        return f"{what} (no BLF signature: it begins {magic!r}, not b'LOGG')" if magic != b"LOGG" else what
    if suffix in TEXT_SUFFIXES and not gzipped:
        with open(p, "rb") as fh:
            head = fh.read(_PROBE).decode("utf-8", "replace")
        first = next((line.strip() for line in head.splitlines() if line.strip()), "")
        first = first if len(first) <= 60 else first[:57] + "..."
        hint = f"; python-can's CSV begins {CSV_HEADER}" if suffix == ".csv" else ""
        return f"{what} (its first line is {first!r}{hint})"
    return what


def read_log(path: str | Path) -> list[can.Message]:
    """Every message of a complete log file (:func:`load_log`); an incomplete file is a :class:`BadInput` too."""
    log = load_log(path)
    if log.problem is not None:
        raise BadInput(f"cannot read {str(log.path)!r}: {log.problem}; {len(log.messages)} frames read")
    return log.messages


def iter_data_frames(messages: Iterable[can.Message]) -> Iterable[can.Message]:
    """Messages without error frames."""
    return (m for m in messages if not m.is_error_frame)
