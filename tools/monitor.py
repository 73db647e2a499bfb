"""``vimu monitor``: a live receive list, like PCAN-View's.

One row per arbitration ID: the message name from the DBC at the node's base ID (below), the count, the cycle
time from the frames' timestamps (last, mean, min, max, in ms), the DLC, the data bytes (on a terminal the bytes
that changed since the previous refresh are shown in reverse video) and the decoded signals with their units. The
header shows the bus load, the error frames the interface reported (``is_error_frame``) and the bus state when the
interface reports one (an interface that does not override python-can's ``BusABC.state`` has no state to show).

Bus load: the bits of every frame received over the refresh interval (the whole run for the final figures),
divided by the bit rate (``--bitrate-for-load``; default ``-b``, else the configured bit rate, else 1 Mbit/s). A
frame's length is can-utils' ``canbusload`` estimate with worst-case bit stuffing: standard frame
47 + 8*n + floor((34 + 8*n - 1) / 4) bits, extended frame 67 + 8*n + floor((54 + 8*n - 1) / 4) bits, n the number
of data bytes (0 for a remote frame); the fixed part includes the 3-bit intermission. CAN FD frames are counted
with the same formula (no separate data-phase rate): an approximation. Error frames add no bits.

On a terminal the list refreshes in place about 4 times a second (ANSI cursor home and clear, no curses). When
stdout is not a terminal nothing is printed live, only the list once at the end. ``--duration S`` ends the run,
Ctrl-C (or SIGTERM) ends it cleanly. ``--json`` prints the final list as one JSON list of objects
(``id``, ``extended``, ``name``, ``count``, ``cycle_ms`` (mean), ``cycle_ms_last``, ``cycle_ms_min``,
``cycle_ms_max``, ``dlc``, ``data`` (hex), ``changed`` (indexes of the bytes that ever changed), ``signals``
(decoded with ``decode_choices=False``: every value is a number), ``units``, ``load_percent`` (this ID's share of
the bit rate)); the totals (frames, error frames, bus load, state) go to stderr at the end.

The node's base ID (parameter can-id; the output frames sit at base+0 ... base+9). Without --base-id the monitor
finds the node: at start it sends one request on 0x0E5, a Get of can-id (CanBaseId, what `vimu config get can-id`
sends), and decodes at the base the answer gives (the DBC's 0x100 when no answer comes within 1 s). Then it
follows the node on 0x0E5: every CanBaseId answer, whoever asked (`vimu config set can-id 0x200` from another
terminal), moves the decoding at once; after an answered Defaults or Reset, and when rows appear at IDs the DBC
cannot place (a node started later at another base), it asks again: 2 s after the last time at the earliest, the
gap doubling up to a minute while the answers change nothing. --passive sends nothing and follows the answers it
sees; --base-id ID decodes at ID, fixed, and sends nothing. A row whose last frame came before the node moved keeps
the decoding it had. The base and where it comes from are in the header, and on stderr when not live.

--id-filter IDS lists only those IDs, in the syntax of `vimu replay --id-filter` and candump's filters: 100,
100-10F, 100:7F0 (can_id:mask), 400~7F0 (inverse), comma-separated, any entry passing. They become python-can's
can_filters (SocketCAN: in the kernel; a range split into aligned ID:mask blocks), with 0x0E5 added while following
the node (read to follow it, listed only when the filter passes it); an inverse entry has no python-can filter, and
with one the filter runs in Python. The bus load counts the frames listed.

The receive loop only counts: per frame a dict lookup, counters and the interval's min/max; the last frame of
each ID is decoded only when it is shown.

Exit codes: 0 done; 2 no bus or a bad --id-filter.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from dataclasses import dataclass, field
from typing import Any, TextIO
from collections.abc import Callable

import can

from vimu.tools import argtypes
from vimu.tools.busargs import add_bus_arguments
from vimu.firmware_sim.frames import CONFIG_ID, DBC_BASE_ID, Frames, decode_raw
from vimu.tools.canutils import ID_FILTER_SYNTAX, IdFilter, bus_filter, parse_id_filter
from vimu.tools.common import open_bus_of, sigterm_interrupts

DEFAULT_LOAD_BITRATE = 1_000_000
REFRESH_S = 0.25
MAX_DATA = 64  # CAN FD
#: a Get of can-id waits this long for its answer
PROBE_TIMEOUT_S = 1.0
#: a probe goes out this long after what asked for it (a Reset's reboot, the first rows of a node that starts): an
#: answer seen on 0x0E5 meanwhile makes it unnecessary
PROBE_SETTLE_S = 0.3
#: rows the DBC cannot place ask again this long after the last probe at first, the gap doubling up to the maximum
#: while the answers change nothing (a bus with foreign traffic is asked about once a minute)
PROBE_GAP_S = 2.0
PROBE_GAP_MAX_S = 60.0
#: the Get waits at most this long for room in the interface's transmit queue
SEND_TIMEOUT_S = 0.1


def frame_bits(n_data: int, extended: bool = False) -> int:
    """Bits on the wire of one frame with ``n_data`` data bytes, worst-case stuffing (can-utils canbusload)."""
    if extended:
        return 67 + 8 * n_data + (54 + 8 * n_data - 1) // 4
    return 47 + 8 * n_data + (34 + 8 * n_data - 1) // 4


_STD_BITS = tuple(frame_bits(n, False) for n in range(MAX_DATA + 1))
_EXT_BITS = tuple(frame_bits(n, True) for n in range(MAX_DATA + 1))


def load_percent(bits: int, seconds: float, bitrate: int) -> float:
    """Bus load in percent: ``bits`` over ``seconds`` at ``bitrate``; 0 for an empty interval."""
    if seconds <= 0 or bitrate <= 0:
        return 0.0
    return 100.0 * bits / (bitrate * seconds)


class _Row:
    """Bookkeeping of one ID: kept small, updated in O(1) per frame."""

    __slots__ = ("arbitration_id", "extended", "count", "first_ts", "last_ts", "dt_last", "dt_min", "dt_max",
                 "msg", "bits", "changed_recent", "changed_ever", "moved", "_decoded_for", "_decoded_with", "_decoded")

    def __init__(self, msg: can.Message, bits: int) -> None:
        self.arbitration_id = msg.arbitration_id
        self.extended = bool(msg.is_extended_id)
        self.count = 1
        self.first_ts = self.last_ts = msg.timestamp
        self.dt_last: float | None = None
        self.dt_min = float("inf")
        self.dt_max = float("-inf")
        self.msg = msg
        self.bits = bits
        self.changed_recent = 0  # XOR of the data as little-endian ints: bit 8*i..8*i+7 set = byte i changed
        self.changed_ever = 0
        #: (the Frames before the node moved, the count then): the row decodes with them until a new frame comes
        self.moved: tuple[Frames, int] | None = None
        self._decoded_for: can.Message | None = None
        self._decoded_with: Frames | None = None
        self._decoded: tuple[dict[str, Any] | None, str | None] = (None, None)


@dataclass
class RowView:
    """One row of a snapshot, ready to render or to dump as JSON."""

    arbitration_id: int
    extended: bool
    name: str | None
    count: int
    cycle_ms_last: float | None
    cycle_ms_mean: float | None
    cycle_ms_min: float | None
    cycle_ms_max: float | None
    dlc: int
    data: bytes
    changed: list[int]  # byte indexes changed since the previous snapshot that cleared them
    changed_ever: list[int]
    signals: dict[str, Any] | None
    units: dict[str, str] = field(default_factory=dict)
    decode_error: str | None = None
    bits: int = 0
    remote: bool = False

    def as_json(self, seconds: float, bitrate: int) -> dict[str, Any]:
        return {
            "id": self.arbitration_id, "extended": self.extended, "name": self.name, "count": self.count,
            "cycle_ms": _round(self.cycle_ms_mean), "cycle_ms_last": _round(self.cycle_ms_last),
            "cycle_ms_min": _round(self.cycle_ms_min), "cycle_ms_max": _round(self.cycle_ms_max),
            "dlc": self.dlc, "data": self.data.hex(), "changed": self.changed_ever, "remote": self.remote,
            "signals": self.signals, "units": self.units, "decode_error": self.decode_error,
            "load_percent": round(load_percent(self.bits, seconds, bitrate), 3),
        }


def _round(v: float | None, nd: int = 3) -> float | None:
    return None if v is None else round(v, nd)


def _byte_indexes(mask: int) -> list[int]:
    out = []
    i = 0
    while mask:
        if mask & 0xFF:
            out.append(i)
        mask >>= 8
        i += 1
    return out


class ReceiveList:
    """The receive list's state: ``add(msg)`` per received frame (cheap), ``snapshot()`` when showing it."""

    def __init__(self, frames: Frames | None = None, on_new_row: Callable[[can.Message], None] | None = None) -> None:
        self.frames = frames
        #: called with the first frame of every new row
        self.on_new_row = on_new_row
        self._rows: dict[int, _Row] = {}
        self.frames_total = 0
        self.error_frames = 0
        self.last_error: can.Message | None = None
        self.bits = 0  # every frame since the start
        self._mark_bits = 0  # ``bits`` at the last ``interval_bits()``

    def add(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            self.error_frames += 1
            self.last_error = msg
            return
        ext = msg.is_extended_id
        data = msg.data
        n = len(data) if not msg.is_remote_frame else 0
        bits = _EXT_BITS[n] if ext else _STD_BITS[n]
        self.frames_total += 1
        self.bits += bits
        key = msg.arbitration_id | 0x20000000 if ext else msg.arbitration_id
        row = self._rows.get(key)
        if row is None:
            self._rows[key] = _Row(msg, bits)
            if self.on_new_row is not None:
                self.on_new_row(msg)
            return
        ts = msg.timestamp
        dt = ts - row.last_ts
        row.last_ts = ts
        row.dt_last = dt
        if dt < row.dt_min:
            row.dt_min = dt
        if dt > row.dt_max:
            row.dt_max = dt
        row.count += 1
        row.bits += bits
        old = row.msg.data
        if data != old:
            x = int.from_bytes(data, "little") ^ int.from_bytes(old, "little")
            row.changed_recent |= x
            row.changed_ever |= x
        row.msg = msg

    def __len__(self) -> int:
        return len(self._rows)

    def interval_bits(self) -> int:
        """The bits received since the previous call (for the live bus load)."""
        b = self.bits - self._mark_bits
        self._mark_bits = self.bits
        return b

    def set_base(self, base_id: int) -> None:
        """Decode at ``base_id`` from now on; a row the old base placed keeps its decoding until its next frame."""
        old = self.frames
        if old is None or base_id == old.base_id:
            return
        self.frames = Frames(base_id, old.db, old.wheel_id)
        for row in self._rows.values():
            if row.moved is not None and row.moved[1] == row.count:
                continue  # silent since an earlier move: decoded as then
            placed = old.lookup(row.arbitration_id, row.extended) is not None
            row.moved = (old, row.count) if placed else None

    def frames_of(self, row: _Row) -> Frames | None:
        """The Frames ``row`` decodes with: the current base, or the one before a move for a row silent since."""
        moved = row.moved
        return moved[0] if moved is not None and moved[1] == row.count else self.frames

    def placed(self, msg: can.Message) -> bool:
        """Whether the DBC at the current base knows this frame's ID."""
        return self.frames is not None and self.frames.lookup(msg.arbitration_id, msg.is_extended_id) is not None

    def _decode(self, row: _Row, decode_choices: bool) -> tuple[dict[str, Any] | None, str | None]:
        frames = self.frames_of(row)
        if row._decoded_for is row.msg and row._decoded_with is frames:
            return row._decoded
        result: tuple[dict[str, Any] | None, str | None] = (None, None)
        if frames is not None and not row.msg.is_remote_frame:
            from cantools.database.errors import DecodeError  # loaded with the frames' DBC already

            try:
                dec = frames.decode(row.msg, decode_choices=decode_choices)
                if dec is not None:
                    result = (dict(dec.signals), None)
            except DecodeError as exc:  # a frame of the wrong length, a mux value this DBC does not know
                result = (None, str(exc) or type(exc).__name__)
        row._decoded_for = row.msg
        row._decoded_with = frames
        row._decoded = result
        return result

    def snapshot(self, decode: bool = True, decode_choices: bool = False, clear_changed: bool = True) -> list[RowView]:
        """The rows sorted by ID (standard before extended); the last frame of each ID decoded if ``decode``."""
        out: list[RowView] = []
        for key in sorted(self._rows):
            row = self._rows[key]
            msg = row.msg
            frames = self.frames_of(row)
            db_msg = frames.lookup(row.arbitration_id, row.extended) if frames is not None else None
            signals, err = self._decode(row, decode_choices) if decode else (None, None)
            units = {}
            if db_msg is not None and signals is not None:
                units = {s.name: s.unit for s in db_msg.signals if s.unit and s.name in signals}
            n = row.count
            out.append(RowView(
                arbitration_id=row.arbitration_id, extended=row.extended,
                name=db_msg.name if db_msg is not None else None, count=n,
                cycle_ms_last=None if row.dt_last is None else row.dt_last * 1e3,
                cycle_ms_mean=(row.last_ts - row.first_ts) / (n - 1) * 1e3 if n > 1 else None,
                cycle_ms_min=row.dt_min * 1e3 if n > 1 else None,
                cycle_ms_max=row.dt_max * 1e3 if n > 1 else None,
                dlc=msg.dlc, data=bytes(msg.data), changed=_byte_indexes(row.changed_recent),
                changed_ever=_byte_indexes(row.changed_ever), signals=signals, units=units, decode_error=err,
                bits=row.bits, remote=bool(msg.is_remote_frame)))
            if clear_changed:
                row.changed_recent = 0
        return out

class BaseFollower:
    """The node's base ID for ``rl``, followed on 0x0E5 (see the module's help): :meth:`on_config` with every
    frame on 0x0E5, ``rl.on_new_row`` set to :meth:`on_new_row`, :meth:`poll` every refresh (it sends the Get of
    can-id when one is due). ``send`` None: passive, nothing sent. ``source`` says where the base comes from; the
    changes are queued in ``events`` as sentences."""

    def __init__(self, rl: ReceiveList, send: Callable[[can.Message], None] | None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        assert rl.frames is not None
        self.rl = rl
        self.send = send
        self.clock = clock
        self.base_id = rl.frames.base_id
        self.source = ("DBC default; passive: following the CanBaseId answers on 0x0E5" if send is None else
                       "DBC default; asking the node: Get can-id on 0x0E5")
        self.events: list[str] = []
        self.probes = 0
        self.answers = 0
        self._config = rl.frames.message("IMU_Config")
        command = self._config.get_signal_by_name("Command")
        self._codes = {str(name): int(code) for code, name in (command.choices or {}).items()}
        # a Get of can-id, as ConfigClient sends it (the protocol's modules stay unloaded: numpy, the parameters)
        self._request = rl.frames.encode("IMU_Config", {"Command": self._codes["CanBaseId"], "Response": 0, "Write": 0,
                                                        "ErrorCode": 0, "CanBaseId": 0}, scaling=False)
        self._due: float | None = clock() if send is not None else None
        self._forced = False  # the due probe follows a Defaults or Reset: an earlier answer does not cancel it
        self._sent_at: float | None = None
        self._next_allowed = clock()
        self._gap = PROBE_GAP_S
        rl.on_new_row = self.on_new_row

    # --- what the bus says -------------------------------------------------------------------------------------
    def on_config(self, msg: can.Message) -> None:
        """A frame on 0x0E5: a CanBaseId answer (read or write, ACK or NACK: each carries the node's value) gives
        the base; an ACKed Defaults or Reset asks again once the node applied it."""
        data = bytes(msg.data)
        if msg.is_remote_frame or len(data) != 8 or not data[1] & 0x01:
            return  # a request (the answer tells) or no frame of the protocol
        from cantools.database.errors import DecodeError  # loaded with the frames' DBC already

        try:
            r = decode_raw(self._config, data)
        except DecodeError:  # a command this DBC does not know
            return
        command, codes = int(r["Command"]), self._codes
        if command == codes["CanBaseId"]:
            self._answered(int(r["CanBaseId"]), bool(r["Write"]) and not r["ErrorCode"])
        elif command in (codes["Defaults"], codes["Reset"]) and not r["ErrorCode"]:
            self._ask(self.clock() + PROBE_SETTLE_S, forced=True)

    def on_new_row(self, msg: can.Message) -> None:
        """A new row: an ID the DBC cannot place at the current base asks the node (within the gap)."""
        if not self.rl.placed(msg):
            self._ask(self.clock() + PROBE_SETTLE_S)

    def _answered(self, base_id: int, written: bool) -> None:
        self.answers += 1
        self._sent_at = None
        if not self._forced:
            self._due = None
        how = "a can-id write answered on 0x0E5" if written else "CanBaseId answered on 0x0E5"
        if base_id != self.base_id:
            old = self.base_id
            self.base_id = base_id
            self.rl.set_base(base_id)
            self._gap = PROBE_GAP_S
            self.events.append(f"the node is at base 0x{base_id:03X} ({how}): decoding 0x{base_id:03X}-0x"
                               f"{base_id + 9:03X}, no longer 0x{old:03X}")
        elif self.source.startswith("DBC default"):
            self.events.append(f"the node is at base 0x{base_id:03X} ({how})")
        self.source = f"the node's: {how}"

    # --- asking ------------------------------------------------------------------------------------------------
    def _ask(self, at: float, forced: bool = False) -> None:
        if self.send is None or (self._sent_at is not None and not forced):
            return
        if forced:
            self._forced = True
        else:
            at = max(at, self._next_allowed)
        if self._due is None or at < self._due:
            self._due = at

    def poll(self) -> None:
        """Send the due Get of can-id; note an unanswered one."""
        now = self.clock()
        if self._sent_at is not None and now - self._sent_at >= PROBE_TIMEOUT_S:
            self._sent_at = None
            if self.source.startswith("DBC default"):
                self.source = f"DBC default: no answer to Get can-id on 0x0E5 in {PROBE_TIMEOUT_S:g} s"
                self.events.append(f"no node answered Get can-id on 0x0E5 within {PROBE_TIMEOUT_S:g} s: decoding "
                                   f"at 0x{self.base_id:03X} (--base-id ID decodes at another base)")
        if self._due is None or now < self._due or self.send is None:
            return
        self._due = None
        self._forced = False
        self._sent_at = now
        self._next_allowed = now + self._gap
        self._gap = min(2 * self._gap, PROBE_GAP_MAX_S)
        self.probes += 1
        try:
            self.send(self._request)
        except can.CanError as exc:  # a listen-only interface, say
            self.send = None
            self._sent_at = None
            self.events.append(f"cannot send Get can-id on 0x0E5 ({exc}): following the CanBaseId answers seen")


# --- rendering -----------------------------------------------------------------------------------------------
REVERSE, RESET = "\x1b[7m", "\x1b[0m"
HOME, CLEAR, CLEAR_EOL, CLEAR_EOS = "\x1b[H", "\x1b[2J", "\x1b[K", "\x1b[J"


def _fmt_ms(v: float | None) -> str:
    return "-" if v is None else f"{v:.1f}"


def _fmt_value(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def format_data(row: RowView, highlight: bool) -> str:
    if row.remote:
        return "RTR"
    parts = []
    changed = set(row.changed)
    for i, b in enumerate(row.data):
        s = f"{b:02X}"
        parts.append(f"{REVERSE}{s}{RESET}" if highlight and i in changed else s)
    return " ".join(parts)


def bus_state_of(bus: can.BusABC | None) -> str | None:
    """The bus state when the interface reports one (overrides ``BusABC.state``), else ``None``."""
    if bus is None or getattr(type(bus), "state", None) is can.BusABC.state:
        return None
    try:
        state = bus.state
    except (can.CanError, OSError):  # an interface's driver call failed (VCIError, PcanError, a ctypes OSError)
        return None
    return getattr(state, "name", str(state))


def render(rows: list[RowView], header: str, highlight: bool, width: int = 120) -> list[str]:
    lines = [header, "",
             f"{'ID':>10}  {'Message':<16} {'Count':>8} {'Last':>7} {'Mean':>7} {'Min':>7} {'Max':>7} "
             f"{'DLC':>3}  Data"]
    for r in rows:
        ident = f"{r.arbitration_id:08X}h" if r.extended else f"{r.arbitration_id:03X}h"
        lines.append(f"{ident:>10}  {(r.name or ''):<16} {r.count:>8} {_fmt_ms(r.cycle_ms_last):>7} "
                     f"{_fmt_ms(r.cycle_ms_mean):>7} {_fmt_ms(r.cycle_ms_min):>7} {_fmt_ms(r.cycle_ms_max):>7} "
                     f"{r.dlc:>3}  {format_data(r, highlight)}")
        if r.decode_error:
            lines.append(f"{'':12}decode error: {r.decode_error}")
        elif r.signals:
            items = [f"{k}={_fmt_value(v)}" + (f" {r.units[k]}" if k in r.units else "") for k, v in r.signals.items()]
            line = f"{'':12}"
            for it in items:
                if len(line) + len(it) + 2 > width and line.strip():
                    lines.append(line.rstrip())
                    line = f"{'':12}"
                line += it + "  "
            lines.append(line.rstrip())
    return lines


# --- the command ---------------------------------------------------------------------------------------------
def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("monitor", help="live receive list: one row per ID, cycle times, decoded signals, bus load",
                       description=__doc__, formatter_class=argtypes.RawDescriptionHelpFormatter)
    add_bus_arguments(p)
    p.add_argument("--base-id", type=argtypes.base_id, metavar="ID",
                   help="decode at this base ID, fixed, and send nothing (default: the node's, asked with one Get of "
                        "can-id on 0x0E5 at start and followed on 0x0E5)")
    p.add_argument("--passive", action="store_true",
                   help="send nothing: follow only the CanBaseId answers seen on 0x0E5 (the DBC's 0x100 until one)")
    p.add_argument("--id-filter", metavar="IDS", help=f"list only these IDs, {ID_FILTER_SYNTAX}")
    p.add_argument("--bitrate-for-load", type=argtypes.count(1), metavar="BIT/S",
                   help="bit rate for the bus load (default: -b, else the configured bit rate, else 1000000)")
    p.add_argument("--duration", type=argtypes.positive_seconds, metavar="S",
                   help="stop after S seconds (default: until Ctrl-C)")
    p.add_argument("--json", action="store_true", help="print the final list as JSON (nothing live)")
    p.set_defaults(func=main)


def receive_loop(bus: can.BusABC, rl: ReceiveList, end: float | None,
                 on_tick: Callable[[], None] | None = None, tick_s: float = REFRESH_S,
                 clock: Callable[[], float] = time.monotonic,
                 add: Callable[[can.Message], None] | None = None) -> None:
    """recv + ``add`` (default ``rl.add``) until ``end`` (a ``clock`` time; ``None``: forever); ``on_tick`` every
    ``tick_s``."""
    recv = bus.recv
    add = rl.add if add is None else add
    next_tick = clock() + tick_s if on_tick is not None else float("inf")
    stop = end if end is not None else float("inf")
    while True:
        now = clock()
        if now >= stop:
            return
        if now >= next_tick:
            on_tick()  # type: ignore[misc]
            next_tick = max(next_tick + tick_s, now + tick_s / 2)
        wait = min(next_tick, stop) - now
        msg = recv(wait if wait < 1.0 else 1.0)
        if msg is not None:
            add(msg)


def receiver(rl: ReceiveList, keep: Callable[[int], bool] | None, follower: BaseFollower | None,
             list_config: bool) -> Callable[[can.Message], None]:
    """What the receive loop does with a frame: 0x0E5 to ``follower`` (listed only when ``list_config``: the ID
    filter passes it), the ID filter python-can could not apply (``keep``), then ``rl.add``."""
    add = rl.add
    if follower is None and keep is None:
        return add
    on_config = follower.on_config if follower is not None else None

    def receive(msg: can.Message) -> None:
        if on_config is not None and msg.arbitration_id == CONFIG_ID and not msg.is_extended_id:
            on_config(msg)
            if not list_config:
                return
        if keep is not None and not msg.is_error_frame and not keep(msg.arbitration_id):
            return
        add(msg)

    return receive


def _summary(rl: ReceiveList, seconds: float, bitrate: int, state: str | None) -> str:
    s = (f"{rl.frames_total} frames, {len(rl)} IDs, {rl.error_frames} error frames, bus load "
         f"{load_percent(rl.bits, seconds, bitrate):.1f} % of {bitrate} bit/s over {seconds:.1f} s")
    return s + (f", bus state {state}" if state else "")


def main(args: argparse.Namespace, out: TextIO | None = None) -> int:
    out = out if out is not None else sys.stdout
    id_filter: IdFilter | None = parse_id_filter(args.id_filter) if args.id_filter else None  # BadInput: exit 2
    follow = args.base_id is None
    bus_kwargs, keep = bus_filter(id_filter, also=(CONFIG_ID,) if follow else ())
    bus, choice = open_bus_of(args, "monitor", **bus_kwargs)
    bitrate = int(args.bitrate_for_load or args.bitrate or choice.options.get("bitrate") or DEFAULT_LOAD_BITRATE)
    rl = ReceiveList(Frames(DBC_BASE_ID if follow else args.base_id))
    send = None if args.passive else lambda msg: bus.send(msg, timeout=SEND_TIMEOUT_S)
    follower = BaseFollower(rl, send) if follow else None
    add = receiver(rl, keep, follower, id_filter is None or id_filter.matches(CONFIG_ID))
    live = not args.json and out.isatty()
    start = time.monotonic()
    last_tick = [start]

    def base() -> str:
        if follower is None:
            return f"base 0x{args.base_id:03X} (--base-id)"
        return f"base 0x{follower.base_id:03X} ({follower.source})"

    def header(load: float) -> str:
        state = bus_state_of(bus)
        return (f"vimu monitor | {choice.describe()} | {time.monotonic() - start:.1f} s | bus load {load:.1f} % "
                f"of {bitrate} bit/s | frames {rl.frames_total} | error frames {rl.error_frames}"
                + (f" | state {state}" if state else "") + f" | {base()}"
                + (f" | IDs {id_filter.text}" if id_filter is not None else ""))

    def follow_node() -> None:
        if follower is None:
            return
        follower.poll()
        if not live:  # on a terminal the header says it
            for event in follower.events:
                print(f"vimu monitor: {event}", file=sys.stderr, flush=True)
        follower.events.clear()

    def tick() -> None:
        follow_node()
        now = time.monotonic()
        load = load_percent(rl.interval_bits(), now - last_tick[0], bitrate)
        last_tick[0] = now
        width = shutil.get_terminal_size((120, 40)).columns
        lines = render(rl.snapshot(decode_choices=True), header(load), True, width)
        out.write(HOME + "".join(line + CLEAR_EOL + "\n" for line in lines) + CLEAR_EOS)
        out.flush()

    with sigterm_interrupts():  # SIGTERM ends the list as Ctrl-C does (vimu.tools.cli does the same)
        try:
            if live:
                out.write(HOME + CLEAR)
                out.flush()
            end = start + args.duration if args.duration is not None else None
            try:
                follow_node()  # the first Get of can-id goes out now
                receive_loop(bus, rl, end, tick if live else follow_node if follower is not None else None, add=add)
                follow_node()
            except KeyboardInterrupt:
                pass
            elapsed = time.monotonic() - start
            state = bus_state_of(bus)
            if args.json:
                rows = rl.snapshot(decode_choices=False)
                print(json.dumps([r.as_json(elapsed, bitrate) for r in rows]), file=out)
            elif live:
                tick()
            else:
                rows = rl.snapshot(decode_choices=True, clear_changed=False)
                load = load_percent(rl.bits, elapsed, bitrate)
                print("\n".join(render(rows, header(load), False)), file=out)
            print(f"vimu monitor: {_summary(rl, elapsed, bitrate, state)}; {base()}", file=sys.stderr)
            out.flush()
            return 0
        finally:
            bus.shutdown()
