"""Shared helpers of the file and send tools: can-utils frame syntax, candump-like lines, ID filters, log files.

Everything on the wire and in files goes through python-can (buses, ``can.LogReader``, ``can.Logger``); this module
only parses and formats text.
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Iterable, Sequence

import can
import can.io.logger
import can.io.player

from firmware_sim.errors import VimuError

MAX_STD_ID = 0x7FF
MAX_EXT_ID = 0x1FFFFFFF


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
def parse_id_filter(text: str) -> list[tuple[int, int]]:
    """``100,102-104,0x7F0``: IDs in hex (as candump prints them; a ``0x`` prefix is allowed), ranges inclusive."""
    ranges: list[tuple[int, int]] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            raise BadInput(f"bad ID filter {text!r}: empty entry")
        bounds = part.split("-")
        if len(bounds) > 2:
            raise BadInput(f"bad ID filter {text!r}: {part!r} is not an ID or a range lo-hi")
        try:
            vals = [int(b.strip(), 16) for b in bounds]
        except ValueError:
            raise BadInput(f"bad ID filter {text!r}: {part!r} is not a hex ID or range (e.g. 100,102-104)") from None
        lo, hi = vals[0], vals[-1]
        if lo > hi:
            raise BadInput(f"bad ID filter {text!r}: range {part!r} is reversed")
        if hi > MAX_EXT_ID:
            raise BadInput(f"bad ID filter {text!r}: {part!r} is above 0x1FFFFFFF")
        ranges.append((lo, hi))
    return ranges


def id_matches(ranges: Sequence[tuple[int, int]] | None, arbitration_id: int) -> bool:
    return ranges is None or any(lo <= arbitration_id <= hi for lo, hi in ranges)


# --- log files -------------------------------------------------------------------------------------------------
def writer_suffixes() -> list[str]:
    return sorted(can.io.logger.MESSAGE_WRITERS)


def reader_suffixes() -> list[str]:
    return sorted(can.io.player.MESSAGE_READERS)


def read_log(path: str | Path) -> list[can.Message]:
    """Every message of a log file, read with ``can.LogReader`` (format by suffix, ``.gz`` allowed).

    A missing, unreadable, corrupt or empty file is a :class:`BadInput` with a one-line message.
    """
    p = Path(path)
    if not p.is_file():
        raise BadInput(f"cannot read {str(p)!r}: no such file")
    try:
        reader = can.LogReader(str(p))
    except ValueError as exc:  # unknown suffix
        raise BadInput(f"cannot read {str(p)!r}: {exc} (known: {', '.join(reader_suffixes())})") from exc
    except (OSError, ImportError) as exc:
        raise BadInput(f"cannot read {str(p)!r}: {exc}") from exc
    except Exception as exc:  # noqa: BLE001 - a reader that checks the header at once (BLFParseError, ...)
        raise BadInput(f"cannot read {str(p)!r}: corrupt {p.suffix or 'log'} file ({exc})") from exc
    try:
        with reader:
            messages = list(reader)
    except Exception as exc:  # noqa: BLE001 - every reader has its own parse errors (BLFParseError, ValueError, ...)
        raise BadInput(f"cannot read {str(p)!r}: corrupt {p.suffix or 'log'} file "
                       f"({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else 'no detail'})") from exc
    if not messages:
        raise BadInput(f"cannot read {str(p)!r}: no CAN frames in it (empty, or not a {p.suffix} log)")
    return messages


def iter_data_frames(messages: Iterable[can.Message]) -> Iterable[can.Message]:
    """Messages without error frames."""
    return (m for m in messages if not m.is_error_frame)
