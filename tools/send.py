"""``vimu send``: send one frame, or a cyclic series, like can-utils' cansend, or a DBC message by name.

Frames:
  vimu send 0E5#0102               standard ID (3 hex digits), data as hex byte pairs
  vimu send 0E5#01.02.03           '.' between bytes is allowed
  vimu send 12345678#DEADBEEF      8 hex digits: extended (29-bit) ID
  vimu send 123#R   /  123#R4      remote frame, DLC 0 / DLC 4
  vimu send IMU_Config Command=Unlock Response=0 Write=0 ErrorCode=0 UnlockKey=0x554D4956
  vimu send IMU_Angles Roll=12.5 Pitch=-3 --base-id 0x200

By name, the message is encoded through dbc/vimu.dbc with cantools (strict: every value must lie in the signal's
DBC range). Values are numbers in physical units (decimal, 0x hex, floats) or choice names from the DBC's value
tables (Command=Unlock, FilterType=ekf-gps). A signal not given is 0, or its DBC minimum when 0 is outside its
range. A multiplexed message (IMU_Config) needs its multiplexer (Command=...); then the signals of the selected
group may be given, the others of that group default as above, and a signal of another group is an error.
``--base-id`` moves the output messages (IMU_Accel ... IMU_StatusTasks) as the node's can-id parameter does.

Timing: without --period and --count one frame is sent. --count N alone sends N frames back to back;
--period MS sends one frame every MS milliseconds (absolute deadlines, no drift) until --count frames have
been sent, or until Ctrl-C without --count.

The bus is printed on stderr at start, every frame sent on stdout (candump-like line).
Exit codes: 0 sent; 1 the bus refused a frame; 2 bad input (nothing sent) or no bus.
"""
from __future__ import annotations

import argparse
import difflib
import sys
import time
from typing import TYPE_CHECKING, Any

import can

from vimu.tools import argtypes
from vimu.tools.busargs import add_bus_arguments
from vimu.firmware_sim.frames import DBC_BASE_ID, Frames
from vimu.tools.canutils import BadInput, format_frame, parse_frame
from vimu.tools.common import int_auto, open_bus_of

if TYPE_CHECKING:
    from cantools.database.can import Message as DbcMessage


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("send", help="send a frame (cansend syntax) or a DBC message by name, once or cyclically",
                       description=__doc__, formatter_class=argtypes.RawDescriptionHelpFormatter)
    add_bus_arguments(p)
    p.add_argument("frame", metavar="FRAME|MESSAGE", help="ID#DATA (can-utils syntax) or a DBC message name")
    p.add_argument("signals", nargs="*", metavar="SIGNAL=VALUE", help="signal values of a DBC message")
    p.add_argument("--period", type=_period, metavar="MS", help="send cyclically, one frame every MS milliseconds")
    p.add_argument("--count", type=argtypes.count(1), metavar="N",
                   help="number of frames to send (default 1; with --period: until Ctrl-C)")
    p.add_argument("--base-id", type=argtypes.base_id, default=DBC_BASE_ID, metavar="ID",
                   help="base ID of the output messages (default 0x100)")
    p.set_defaults(func=main)


#: the shortest cycle time (ms), as in PCAN-View: below it a cyclic transmit is a flood, not a message
MIN_PERIOD_MS = 1.0


def _period(text: str) -> float:
    value = argtypes.positive_number(text)
    if value < MIN_PERIOD_MS:
        raise argparse.ArgumentTypeError(f"{text} ms is below the shortest cycle time, {MIN_PERIOD_MS:g} ms")
    return value


# --- building the frame --------------------------------------------------------------------------------------
def _parse_value(msg: DbcMessage, sig_name: str, text: str) -> Any:
    sig = msg.get_signal_by_name(sig_name)
    try:
        return int_auto(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        pass
    if sig.choices:
        for name in sig.choices.values():
            if str(name) == text:
                return str(name)  # cantools maps choice names to raw values
        for name in sig.choices.values():
            if str(name).lower() == text.lower():
                return str(name)
        names = ", ".join(str(n) for n in sig.choices.values())
        raise BadInput(f"{msg.name}.{sig_name}: {text!r} is neither a number nor one of its choices ({names})")
    raise BadInput(f"{msg.name}.{sig_name}: {text!r} is not a number")


def _default(sig: Any) -> float | int:
    lo, hi = sig.minimum, sig.maximum
    if (lo is None or lo <= 0) and (hi is None or hi >= 0):
        return 0
    return lo if lo is not None else 0


def _check_range(msg: DbcMessage, sig_name: str, value: Any) -> None:
    if isinstance(value, str):
        return
    sig = msg.get_signal_by_name(sig_name)
    lo, hi = sig.minimum, sig.maximum
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        unit = f" {sig.unit}" if sig.unit else ""
        raise BadInput(f"{msg.name}.{sig_name}: value {_number(value)}{unit} out of range "
                       f"[{_number(lo)}, {_number(hi)}]{unit}")


def _number(value: Any) -> str:
    """A limit or value as written: integers in full (and in hex when large: keys, IDs), others as %g."""
    if isinstance(value, int) or (isinstance(value, float) and value.is_integer() and abs(value) < 2 ** 53):
        n = int(value)
        return f"{n} (0x{n:X})" if abs(n) >= 0x10000 else str(n)
    return f"{value:g}"


def _mux_value(msg: DbcMessage, mux_name: str, value: Any) -> int:
    sig = msg.get_signal_by_name(mux_name)
    if isinstance(value, str):
        for raw, name in (sig.choices or {}).items():
            if str(name) == value:
                return int(raw)
        raise BadInput(f"{msg.name}.{mux_name}: unknown choice {value!r}")  # _parse_value already checked
    if value != int(value):
        raise BadInput(f"{msg.name}.{mux_name}: the multiplexer needs an integer, not {value:g}")
    return int(value)  # multiplexers are unscaled


def build_dbc_frame(name: str, assignments: list[str], base_id: int = DBC_BASE_ID) -> can.Message:
    """The python-can message of a DBC message from ``SIGNAL=VALUE`` texts; BadInput on any bad input."""
    frames = Frames(base_id)
    names = [m.name for m in frames.db.messages]
    if name not in names:
        close = difflib.get_close_matches(name, names, n=3, cutoff=0.5)
        hint = f" (did you mean {', '.join(close)}?)" if close else f" (known: {', '.join(names)})"
        raise BadInput(f"unknown message {name!r}{hint}")
    msg = frames.message(name)
    given: dict[str, Any] = {}
    all_signals = [s.name for s in msg.signals]
    for item in assignments:
        if "=" not in item:
            raise BadInput(f"{name}: {item!r} is not SIGNAL=VALUE")
        key, text = (part.strip() for part in item.split("=", 1))
        if key not in all_signals:
            close = difflib.get_close_matches(key, all_signals, n=3, cutoff=0.5)
            hint = f" (did you mean {', '.join(close)}?)" if close else f" (signals: {', '.join(all_signals)})"
            raise BadInput(f"unknown signal {key!r} in {name}{hint}")
        if key in given:
            raise BadInput(f"{name}.{key} given twice")
        if text == "":
            raise BadInput(f"{name}.{key}: no value")
        value = _parse_value(msg, key, text)
        _check_range(msg, key, value)
        given[key] = value

    # which signals belong in the frame: the plain ones, plus the selected group of every multiplexer
    muxers = [s for s in msg.signals if s.is_multiplexer]
    selected: dict[str, int] = {}
    for mux in muxers:
        if mux.name not in given:
            choices = ", ".join(str(n) for n in (mux.choices or {}).values())
            raise BadInput(f"{name} is multiplexed: give its multiplexer {mux.name}=... ({choices})")
        selected[mux.name] = _mux_value(msg, mux.name, given[mux.name])

    def active(sig: Any) -> bool:
        if sig.multiplexer_ids is None:
            return True
        mux_name = sig.multiplexer_signal
        return mux_name in selected and selected[mux_name] in sig.multiplexer_ids

    for mux in muxers:
        if not active(mux):  # a nested multiplexer outside the selected group
            raise BadInput(f"{name}.{mux.name} is not part of the selected multiplexer group")
    for key in given:
        sig = msg.get_signal_by_name(key)
        if not active(sig):
            owner = str(sig.multiplexer_signal)
            owner_choices: dict[Any, Any] = dict(msg.get_signal_by_name(owner).choices or {})
            groups = ", ".join(str(owner_choices.get(i, i)) for i in (sig.multiplexer_ids or []))
            raise BadInput(f"{name}.{key} belongs to {owner}={groups}, not to the selected "
                           f"{owner}={given[owner]}")
    values = {s.name: given.get(s.name, _default(s)) for s in msg.signals if active(s)}
    from cantools.database.errors import EncodeError  # loaded with the frames' DBC already

    try:
        # strict: cantools checks every value against its DBC range again
        return frames.encode(name, values, clamp=False)
    except (EncodeError, ValueError) as exc:  # cantools' range check; ValueError: round(NaN) in its scaling
        raise BadInput(f"cannot encode {name}: {exc}") from exc


def build_frame(frame: str, signals: list[str], base_id: int = DBC_BASE_ID) -> can.Message:
    if "#" in frame:
        if signals:
            raise BadInput(f"{frame!r} is a raw frame: SIGNAL=VALUE arguments ({' '.join(signals)}) only go "
                           f"with a DBC message name")
        return parse_frame(frame)
    return build_dbc_frame(frame, signals, base_id)


# --- sending ---------------------------------------------------------------------------------------------------
def _send(bus: can.BusABC, msg: can.Message) -> None:
    out = can.Message(arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id,
                      is_remote_frame=msg.is_remote_frame, dlc=msg.dlc,
                      data=None if msg.is_remote_frame else bytes(msg.data))
    bus.send(out)
    print(format_frame(out), flush=True)


def main(args: argparse.Namespace) -> int:
    # bad input raises BadInput: vimu.tools.cli prints it in one line and exits 2 (--debug: the traceback)
    msg = build_frame(args.frame, args.signals, args.base_id)
    bus, choice = open_bus_of(args, "send")
    count = args.count if args.count is not None else (None if args.period is not None else 1)
    sent = 0
    try:
        if args.period is None:
            for _ in range(count or 1):
                _send(bus, msg)
                sent += 1
        else:
            period = args.period / 1000.0
            start = time.perf_counter()
            while count is None or sent < count:
                deadline = start + sent * period  # absolute deadlines: no drift
                delay = deadline - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                _send(bus, msg)
                sent += 1
    except KeyboardInterrupt:
        pass  # Ctrl-C ends a cyclic send normally
    except can.CanError as exc:
        if getattr(args, "debug", False):
            raise
        print(f"vimu send: error: the bus refused frame {sent + 1}: {exc}", file=sys.stderr)
        return 1
    finally:
        bus.shutdown()
    if count != 1:
        print(f"vimu send: {sent} frames sent", file=sys.stderr)
    return 0
