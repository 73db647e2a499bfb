"""A receive filter in the kernel for python-can's ``udp_multicast`` bus (Linux), as SocketCAN has one.

python-can sends each frame over ``udp_multicast`` as one datagram, and every socket joined to the group gets it,
the sender's own too: a PIL node hands itself back each of its nine answer frames per step and a PIL host its own
inputs, and python-can unpacks every one (msgpack, a ``Message`` checked) before anyone can drop it. A classic BPF
socket filter (``SO_ATTACH_FILTER``) drops the datagrams of foreign IDs before they are queued: it reads the
arbitration ID where python-can's packing puts it (a msgpack map whose first entries are ``timestamp`` as a float64
and ``arbitration_id``) and keeps every datagram laid out otherwise (another python-can's packing, no CAN frame at
all: python-can decides about those as before). A superset, never fewer frames: the caller still checks IDs.
"""
from __future__ import annotations

import ctypes
import socket
import struct
from collections.abc import Iterable
from typing import Any

SO_ATTACH_FILTER = 26
SO_DETACH_FILTER = 27
#: offsets in the datagram as a socket filter sees it (the UDP header first, 8 bytes)
_UDP_HEADER = 8
#: python-can's packing: 0x8b (a map of 11 entries), "timestamp" (0xa9 + 9 bytes), 0xcb (float64) + 8 bytes,
#: "arbitration_id" (0xae + 14 bytes), then the ID (a positive fixint, 0xcc + 1 byte, 0xcd + 2 bytes, ...)
_LAYOUT = ((0, 0x8B), (1, 0xA9), (11, 0xCB), (20, 0xAE))
_ID_AT = 35
#: classic BPF jumps are 8 bits: beyond this many IDs no filter (python-can filters as before)
MAX_IDS = 200
_LD_B, _LD_H, _LD_LEN, _JEQ, _JGE, _RET = 0x30, 0x28, 0x80, 0x15, 0x35, 0x06
_ACCEPT, _DROP = 0xFFFFFFFF, 0


def _program(ids: list[int]) -> list[tuple[int, int, int, int]]:
    """The filter: (code, jt, jf, k) per instruction; a jump's target is an index here, made relative below."""
    p0, n = _UDP_HEADER, len(ids)
    compare = 9 + 2 * len(_LAYOUT)  # the first ID comparison
    accept, drop = compare + n + 1, compare + n
    prog = [(_LD_LEN, 0, 0, 0), (_JGE, 2, accept, p0 + _ID_AT + 3)]  # too short for the layout: keep
    for off, byte in _LAYOUT:
        i = len(prog)
        prog += [(_LD_B, 0, 0, p0 + off), (_JEQ, i + 2, accept, byte)]
    i = len(prog)
    prog += [(_LD_B, 0, 0, p0 + _ID_AT),
             (_JEQ, i + 6, i + 2, 0xCD),            # uint16: the standard IDs from 0x100
             (_JEQ, i + 4, i + 3, 0xCC),            # uint8: 0x80-0xFF
             (_JGE, accept, compare, 0x80),         # a fixint (< 0x80) is the ID itself; other types: keep
             (_LD_B, 0, 0, p0 + _ID_AT + 1), (_JGE, compare, compare, 0),  # (always: to the comparisons)
             (_LD_H, 0, 0, p0 + _ID_AT + 1)]
    assert len(prog) == compare
    prog += [(_JEQ, accept, compare + k + 1, fid) for k, fid in enumerate(ids)]
    assert len(prog) == drop  # the last comparison falls through to the drop
    prog += [(_RET, 0, 0, _DROP), (_RET, 0, 0, _ACCEPT)]
    out = []
    for i, (code, jt, jf, k) in enumerate(prog):  # targets to offsets after the instruction
        if code in (_JEQ, _JGE):
            jt, jf = jt - i - 1, jf - i - 1
        out.append((code, jt, jf, k))
    return out


def _socket_of(bus: Any) -> socket.socket | None:
    """python-can's UDP socket of a udp_multicast bus (None for any other bus)."""
    sock = getattr(getattr(bus, "_multicast", None), "_socket", None)
    return sock if isinstance(sock, socket.socket) else None


def receive_only(bus: Any, ids: Iterable[int] | None) -> bool:
    """Keep only the datagrams of standard ``ids`` in ``bus``'s kernel (None: remove the filter, keep all). Returns
    whether a filter is in place now: False for another bus than udp_multicast, off Linux, beyond :data:`MAX_IDS`."""
    sock = _socket_of(bus)
    if sock is None:
        return False
    wanted = sorted({int(i) for i in ids}) if ids is not None else []
    if wanted and len(wanted) <= MAX_IDS and 0 <= wanted[0] and wanted[-1] <= 0x7FF:
        code = b"".join(struct.pack("HBBI", *ins) for ins in _program(wanted))
        buf = ctypes.create_string_buffer(code, len(code))
        try:  # struct sock_fprog: the instruction count, a pointer to them (the kernel copies them; replaces one)
            sock.setsockopt(socket.SOL_SOCKET, SO_ATTACH_FILTER,
                            struct.pack("HL", len(code) // 8, ctypes.addressof(buf)))
            return True
        except OSError:
            pass
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_DETACH_FILTER, 0)
    except OSError:
        pass  # none attached (ENOENT), or no socket filters here
    return False


def standard_ids(filters: Any) -> list[int] | None:
    """The IDs of python-can ``filters`` that each accept one standard ID exactly (mask 0x7FF, not extended); None
    when there are none or any filter is of another kind (such filters stay python-can's)."""
    if not filters:
        return None
    ids = []
    for f in filters:
        if f.get("can_mask") != 0x7FF or f.get("extended", False) or not isinstance(f.get("can_id"), int):
            return None
        ids.append(int(f["can_id"]))
    return ids
