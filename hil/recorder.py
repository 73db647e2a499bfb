"""Collect a node's output frames from the bus, decoded through the DBC (what a host-side tool records).

    with can.Bus(...) as bus:
        got = collect(bus, Frames(base_id), ["IMU_MagRaw", "IMU_Mag"], duration_s=30.0)
        raw = got["IMU_MagRaw"]          # [(timestamp, {"MagRawX": ..., ...}), ...]
"""
from __future__ import annotations

import time
from typing import Any
from collections.abc import Callable, Sequence

import can

from vimu.firmware_sim.errors import ResponseTimeoutError
from vimu.firmware_sim.frames import Frames

Samples = list[tuple[float, dict[str, Any]]]


def collect(bus: can.BusABC, frames: Frames, names: Sequence[str], duration_s: float,
            progress: Callable[[float], None] | None = None, first_within_s: float = 2.0) -> dict[str, Samples]:
    """The frames ``names`` (at ``frames``' base ID) received during ``duration_s`` seconds, decoded (physical
    values, no choice names), with their timestamps. Frames that do not decode are skipped.

    Raises ResponseTimeoutError when none of them arrives within ``first_within_s`` (no node, another base ID).
    ``progress`` is called with the seconds elapsed since the last call.
    """
    wanted = {frames.frame_id(n): n for n in names}
    out: dict[str, Samples] = {n: [] for n in names}
    start = last = time.monotonic()
    end = start + duration_s
    seen = False
    from cantools.database.errors import DecodeError  # loaded with the Frames already; a cheap module import

    while True:
        now = time.monotonic()
        if now >= end:
            break
        if not seen and now - start > first_within_s:
            ids = ", ".join(f"0x{i:03X} ({n})" for i, n in wanted.items())
            raise ResponseTimeoutError(f"no frame on {ids} within {first_within_s:g} s: is a node running on this "
                                       f"bus, with this base ID?")
        msg = bus.recv(min(0.1, end - now))
        if progress is not None and now - last >= 0.25:
            progress(now - last)
            last = now
        if msg is None or msg.is_extended_id or msg.arbitration_id not in wanted:
            continue
        try:
            decoded = frames.decode(msg, decode_choices=False)
        except DecodeError:  # a malformed frame on the ID (too short): not a sample
            continue
        if decoded is None:
            continue
        seen = True
        out[wanted[msg.arbitration_id]].append((float(msg.timestamp), decoded.signals))
    if progress is not None:
        progress(time.monotonic() - last)
    return out
