"""Bad input, searched for rather than listed (issue 12, section 4), with hypothesis (a fixed set of examples in CI,
`VIMU_HYPOTHESIS_RANDOM=1 VIMU_HYPOTHESIS_EXAMPLES=N` to search afresh).

* 0x0E5: sequences of arbitrary frames (DLC 0-8, any bytes, remote or not, the Response bit set or not, a standard
  or an extended ID), in batches between node cycles, with valid Unlocks, writes and waits among them, on a node in
  virtual time. Exactly one answer per request, the answer the protocol gives, nothing raises, and the configuration
  (parameters, zero offsets, coefficients, the unlock key, the stored file) changes only as a valid unlocked write
  says: the expectation is a model of the protocol written here from the DBC and the parameter table.
* The file readers of the tools: the telemetry CSV (`vimu simulate --telemetry`, `vimu run --telemetry`), the trace
  readers of `vimu decode` and `vimu replay` (.trc .asc .blf .log .csv), the TOML configuration (`vimu config
  import`, `vimu run --config`), on random bytes, truncated and mutated valid files: exit 0 (a file still valid),
  or exit 2 (decode: 1, a truncated file read as far as it goes) with one line on stderr naming the file, never a
  traceback.
"""
from __future__ import annotations

import contextlib
import io
import logging
import math
import os
import struct
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from collections.abc import Callable, Iterator
from typing import Any

import can
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from vimu import dbc
from vimu.firmware_sim import params
from vimu.firmware_sim.frames import CONFIG_ID
from vimu.firmware_sim.params import TC_RANGES
from vimu.firmware_sim.store import NvStore
from nodeutil import Harness

RANDOM = os.environ.get("VIMU_HYPOTHESIS_RANDOM") == "1"


def _settings(examples: int) -> settings:
    """The house settings: derandomized (the same examples every run) unless VIMU_HYPOTHESIS_RANDOM=1."""
    return settings(max_examples=int(os.environ.get("VIMU_HYPOTHESIS_EXAMPLES", str(examples))), deadline=None,
                    database=None, derandomize=not RANDOM,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.function_scoped_fixture])


# ===================================================================================================================
# 0x0E5: a model of the protocol, from the DBC and the parameter table
# ===================================================================================================================
MSG = dbc.load().get_message_by_name("IMU_Config")
CODES: dict[str, int] = {str(v): int(k) for k, v in MSG.get_signal_by_name("Command").choices.items()}
ERR: dict[str, int] = {str(v): int(k) for k, v in MSG.get_signal_by_name("ErrorCode").choices.items()}
INVALID = CODES["Invalid"]
PARAM_BY_CODE = {CODES[p.signal]: p for p in params.PARAMS}
FACTORY_KEY = 0x554D4956  # README: bytes 56 49 4D 55, "VIMU"
LOCK_NS = 30 * 10**9  # README: the lock returns 30 s after the last accepted write
LOCKOUT_S, LOCKOUT_MAX_S, ATTEMPTS = 10, 320, 3  # README: after 3 wrong keys Busy for 10 s, doubling to 320 s
ZERO_LIMITS = {0: 4.0, 1: 500.0}  # README: ZoValue +-4 g, +-500 deg/s
TC_LIMIT = float(MSG.get_signal_by_name("TcValue").maximum)  # 3.4e38
N_OUTPUTS = 8  # README: the output block is base+0 .. base+7
RESERVED_TOP = 0x7F0  # README: 0x7F0 and up are SIM_Pins and PIL


def _u32(data: bytes) -> int:
    return int.from_bytes(data[4:8], "little")


def _f32(data: bytes) -> float:
    return float(struct.unpack("<f", data[4:8])[0])


def _param_raw(p: params.Param, data: bytes) -> int:
    """The parameter's raw value in bytes 4-7 as its DBC signal lays it out (LSB first from bit 32)."""
    sig = MSG.get_signal_by_name(p.signal)
    assert sig.start == 32 and sig.byte_order == "little_endian"
    raw = _u32(data) & ((1 << sig.length) - 1)
    if sig.is_signed and raw >= 1 << (sig.length - 1):
        raw -= 1 << sig.length
    return raw


def _param_error(p: params.Param, raw: int, current: dict[str, int]) -> str | None:
    """Why the node must refuse ``raw`` for ``p`` (a NACK name), None when it must take it: the DBC's range or
    value table, and the README's rules for the two IDs."""
    sig = MSG.get_signal_by_name(p.signal)
    if sig.choices:
        if raw not in {int(k) for k in sig.choices}:
            return "OutOfRange"
    elif not round(float(sig.minimum) / float(sig.scale)) <= raw <= round(float(sig.maximum) / float(sig.scale)):
        return "OutOfRange"
    base = raw if p.signal == "CanBaseId" else current["CanBaseId"]
    wheel = raw if p.signal == "WheelSpeedId" else current["WheelSpeedId"]
    if p.signal == "CanBaseId" and (base <= CONFIG_ID < base + N_OUTPUTS or base + N_OUTPUTS - 1 >= RESERVED_TOP):
        return "OutOfRange"
    if p.signal == "WheelSpeedId" and (wheel == CONFIG_ID or wheel >= RESERVED_TOP):
        return "OutOfRange"
    if base <= wheel < base + N_OUTPUTS:
        return "OutOfRange"
    return None


def _put(table: dict, key: tuple, value: float) -> None:
    """A coefficient or offset into a model table that holds the nonzero ones only (-0.0 is zero)."""
    if value == 0.0:
        table.pop(key, None)
    else:
        table[key] = value


def _defaults() -> dict[str, int]:
    return {p.signal: p.default_raw for p in params.PARAMS}


@dataclass
class Image:
    """What the model holds of one configuration: raw parameters, coefficients, zero offsets (None: captured by
    Zero, not known to the model until it reads them), the key."""

    raw: dict[str, int] = field(default_factory=_defaults)
    tc: dict[tuple[int, int, int, int], float] = field(default_factory=dict)  # only the nonzero ones
    zero: dict[tuple[int, int], float] | None = field(default_factory=dict)  # only the nonzero ones
    key: int = FACTORY_KEY

    def copy(self) -> Image:
        return Image(dict(self.raw), dict(self.tc), None if self.zero is None else dict(self.zero), self.key)


@dataclass
class Expected:
    """The answer the model expects: its Command, ErrorCode and the signals it checks."""

    command: int
    error: str
    signals: dict[str, Any] = field(default_factory=dict)


class Model:
    """The 0x0E5 protocol as the README and the DBC describe it, written apart from vimu.firmware_sim.protocol."""

    def __init__(self) -> None:
        self.ram = Image()
        self.stored: Image | None = None  # no file yet
        self.saves = 0
        self.unlocked_until: int | None = None
        self.failed = 0
        self.lockouts = 0
        self.busy_until: int | None = None
        self.reset_pending = False
        #: the time the node handled the frame at (the model's clock)
        self.now = 0

    def unlocked(self, now: int) -> bool:
        return self.unlocked_until is not None and now < self.unlocked_until

    def touch(self, now: int) -> None:
        self.unlocked_until = now + LOCK_NS

    def boot(self) -> None:
        """A Reset taking effect: the stored image (the defaults without a file), locked; the lockout stays."""
        assert self.reset_pending, "the node rebooted without an accepted Reset"
        self.reset_pending = False
        self.ram = self.stored.copy() if self.stored is not None else Image()
        self.unlocked_until = None

    def handle(self, msg: can.Message, now: int) -> Expected | None:
        """The answer to one frame on the ID 0x0E5, None for a frame that is no request."""
        if msg.arbitration_id != CONFIG_ID or msg.is_extended_id or msg.is_error_frame:
            return None
        data = bytes(msg.data)
        if msg.is_remote_frame or len(data) != 8:
            if len(data) >= 2 and data[1] & 1:
                return None  # a (short) response
            command = data[0] if data else INVALID
            if command in CODES.values() and command != INVALID:
                return Expected(command, "WrongDlc", self._current(command))
            return Expected(INVALID, "WrongDlc", {"RejectedCommand": command})
        if data[1] & 1:
            return None  # a response
        command, write, error = data[0], (data[1] >> 1) & 1, data[2]
        if command not in CODES.values() or command == INVALID:
            return Expected(INVALID, "UnknownCommand", {"RejectedCommand": command})
        if error:
            return Expected(command, "BadRequest", {"Write": write, **self._current(command)})
        return self._dispatch(command, write, data, now)

    def _current(self, command: int) -> dict[str, Any]:
        p = PARAM_BY_CODE.get(command)
        return {} if p is None else {p.signal: self.ram.raw[p.signal]}

    def _dispatch(self, command: int, write: int, data: bytes, now: int) -> Expected:
        ram = self.ram
        p = PARAM_BY_CODE.get(command)
        if p is not None:
            current = ram.raw[p.signal]
            if not write:
                return Expected(command, "Ack", {"Write": 0, p.signal: current})
            if not self.unlocked(now):
                return Expected(command, "Locked", {"Write": 1, p.signal: current})
            raw = _param_raw(p, data)
            why = _param_error(p, raw, ram.raw)
            if why is not None:
                return Expected(command, why, {"Write": 1, p.signal: current})
            ram.raw[p.signal] = raw
            self.touch(now)
            return Expected(command, "Ack", {"Write": 1, p.signal: raw})
        if command == CODES["TempComp"]:
            q, a, r, c = data[3] & 1, (data[3] >> 1) & 3, (data[3] >> 3) & 7, (data[3] >> 6) & 3
            ranges = TC_RANGES["accel" if q == 0 else "gyro"]
            if a >= 3 or r >= len(ranges):
                return Expected(command, "OutOfRange", {"Write": write})
            current = ram.tc.get((q, r, a, c), 0.0)
            if not write:
                return Expected(command, "Ack", {"TcValue": current})
            if not self.unlocked(now):
                return Expected(command, "Locked", {"Write": 1, "TcValue": current})
            v = _f32(data)
            if not (math.isfinite(v) and abs(v) <= TC_LIMIT):
                return Expected(command, "OutOfRange", {"Write": 1, "TcValue": current})
            _put(ram.tc, (q, r, a, c), v)
            self.touch(now)
            return Expected(command, "Ack", {"Write": 1, "TcValue": v})
        if command == CODES["ZeroOffset"]:
            q, a = data[3] & 1, (data[3] >> 1) & 3
            if a >= 3:
                return Expected(command, "OutOfRange", {"Write": write})
            current = None if ram.zero is None else ram.zero.get((q, a), 0.0)
            known = {} if current is None else {"ZoValue": current}
            if not write:
                return Expected(command, "Ack", known)
            if not self.unlocked(now):
                return Expected(command, "Locked", {"Write": 1, **known})
            v = _f32(data)
            if not (math.isfinite(v) and abs(v) <= ZERO_LIMITS[q]):
                return Expected(command, "OutOfRange", {"Write": 1, **known})
            if ram.zero is not None:
                _put(ram.zero, (q, a), v)
            self.touch(now)
            return Expected(command, "Ack", {"Write": 1, "ZoValue": v})
        if command == CODES["Unlock"]:
            return self._unlock(_u32(data), now)
        if command == CODES["Lock"]:
            self.unlocked_until = None
            return Expected(command, "Ack")
        if command in (CODES["Identify"], CODES["Reset"]):
            self.reset_pending = self.reset_pending or command == CODES["Reset"]
            return Expected(command, "Ack")
        # Save, Defaults, Zero, SetKey: writes
        if not self.unlocked(now):
            return Expected(command, "Locked", {"Write": write})
        if command == CODES["Save"]:
            self.stored = ram.copy()
            self.stored.raw["Mode"] = params.get("mode").default_raw  # README: mode is not saved
            self.saves += 1
        elif command == CODES["Defaults"]:
            self.ram = Image(key=ram.key)  # README: Defaults leaves the key
        elif command == CODES["SetKey"]:
            key = _u32(data)
            if not 0 < key < 0xFFFFFFFF:
                return Expected(command, "OutOfRange", {"Write": 1})
            ram.key = key
            self.touch(now)
            return Expected(command, "Ack", {"Write": 1, "NewKey": key})
        elif command == CODES["Zero"]:
            return Expected(command, "Zero?")  # Ack (offsets captured) or Busy (too few samples): see check
        else:
            raise AssertionError(f"command 0x{command:02X} of the DBC not in the model")
        self.touch(now)
        return Expected(command, "Ack")

    def _unlock(self, key: int, now: int) -> Expected:
        code = CODES["Unlock"]
        if self.busy_until is not None and now < self.busy_until:
            return Expected(code, "Busy", {"UnlockKey": -(-(self.busy_until - now) // 10**9)})
        if key != self.ram.key:
            self.unlocked_until = None
            self.failed += 1
            if self.failed >= ATTEMPTS:
                self.busy_until = now + min(LOCKOUT_S * 2 ** self.lockouts, LOCKOUT_MAX_S) * 10**9
                self.lockouts += 1
                self.failed = 0
            return Expected(code, "BadKey")
        self.failed = self.lockouts = 0
        self.busy_until = None
        self.touch(now)
        return Expected(code, "Ack", {"UnlockKey": key})


def _node_image(h: Harness) -> Image:
    cfg = h.node.config
    tc = {}
    for qi, q in enumerate(("accel", "gyro")):
        for r, by_range in enumerate(cfg.tempcomp[q]):
            for a, coefs in enumerate(by_range):
                for c, v in enumerate(coefs):
                    if v != 0.0:
                        tc[(qi, r, a, c)] = v
    zero = {(qi, a): v for qi, vec in enumerate((cfg.zero_accel, cfg.zero_gyro)) for a, v in enumerate(vec)
            if v != 0.0}
    return Image(dict(cfg.raw), tc, zero, cfg.unlock_key)


def _file_image(path: Path) -> Image:
    r = NvStore(path).load()
    assert r.status == "ok", r.message
    cfg = r.config
    tc = {(qi, ri, a, c): v for qi, q in enumerate(("accel", "gyro")) for ri, by in enumerate(cfg.tempcomp[q])
          for a, coefs in enumerate(by) for c, v in enumerate(coefs) if v != 0.0}
    zero = {(qi, a): v for qi, vec in enumerate((cfg.zero_accel, cfg.zero_gyro)) for a, v in enumerate(vec)
            if v != 0.0}
    return Image(dict(cfg.raw), tc, zero, cfg.unlock_key)


def _same(model: Image, actual: Image, what: str) -> None:
    assert actual.raw == model.raw, (what, {k: (model.raw[k], v) for k, v in actual.raw.items() if model.raw[k] != v})
    assert actual.tc == model.tc, what
    assert actual.key == model.key, what
    if model.zero is not None:
        assert actual.zero == model.zero, what
    else:  # captured by Zero: finite and within the limits of a ZeroOffset write
        assert actual.zero is not None
        assert all(math.isfinite(v) and abs(v) <= ZERO_LIMITS[q] for (q, _a), v in actual.zero.items())


# --- the frames ----------------------------------------------------------------------------------------------------
COMMAND_CODES = sorted(CODES.values())
any_bytes = st.binary(min_size=0, max_size=8)
raw_frame = st.tuples(st.just("raw"), any_bytes, st.booleans(), st.integers(0, 19))  # data, remote, 1/20 extended
structured = st.tuples(st.just("cmd"), st.sampled_from(COMMAND_CODES), st.integers(0, 255),
                       st.sampled_from([0, 0, 0, 0, 1, 3, 255]), st.binary(min_size=5, max_size=5))
param = st.sampled_from(params.PARAMS)
# a write of a value near the parameter's range (in range most of the time), as the tools send it
param_write = st.tuples(st.just("write"), param, st.floats(-0.2, 1.2), st.integers(-3, 3))
float_write = st.tuples(st.just("fwrite"), st.sampled_from(["TempComp", "ZeroOffset"]), st.integers(0, 255),
                        st.floats(width=32, allow_nan=True) | st.sampled_from([4.0, -4.0, 500.0, 3.4e38]))
action = st.one_of(
    raw_frame, structured, param_write, float_write,
    st.tuples(st.just("unlock")),  # with the node's current key (the model's)
    st.tuples(st.just("cycles"), st.integers(1, 5)),
    st.tuples(st.just("wait"), st.sampled_from([0.5, 5.0, 11.0, 31.0])),  # s of bus silence (lock, lockout)
)
actions = st.lists(action, min_size=1, max_size=60)


def _frame(a: tuple, model: Model) -> can.Message:
    kind = a[0]
    if kind == "raw":
        _, data, remote, ext = a
        if remote:
            return can.Message(arbitration_id=CONFIG_ID, is_extended_id=ext == 0, is_remote_frame=True,
                               dlc=len(data), data=None)
        return can.Message(arbitration_id=CONFIG_ID, is_extended_id=ext == 0, data=data)
    if kind == "cmd":
        _, code, flags, error, rest = a
        return can.Message(arbitration_id=CONFIG_ID, is_extended_id=False,
                           data=bytes([code, flags & 0xFE if flags & 0x80 else flags, error]) + rest)
    if kind == "write":
        _, p, where, nudge = a
        sig = MSG.get_signal_by_name(p.signal)
        lo, hi = round(float(sig.minimum) / float(sig.scale)), round(float(sig.maximum) / float(sig.scale))
        raw = round(lo + where * (hi - lo)) + nudge
        if sig.choices:
            raw = sorted(int(k) for k in sig.choices)[int(abs(where) * 100) % len(sig.choices)] + (nudge == 3)
        raw &= (1 << sig.length) - 1
        data = bytes([CODES[p.signal], 0x02, 0, 0]) + raw.to_bytes(4, "little")
        return can.Message(arbitration_id=CONFIG_ID, is_extended_id=False, data=data)
    if kind == "fwrite":
        _, name, address, value = a
        data = bytes([CODES[name], 0x02, 0, address]) + struct.pack("<f", value)
        return can.Message(arbitration_id=CONFIG_ID, is_extended_id=False, data=data)
    assert kind == "unlock"
    data = bytes([CODES["Unlock"], 0, 0, 0]) + model.ram.key.to_bytes(4, "little")
    return can.Message(arbitration_id=CONFIG_ID, is_extended_id=False, data=data)


def _decode_answer(msg: can.Message) -> dict[str, Any]:
    assert msg.arbitration_id == CONFIG_ID and not msg.is_extended_id and not msg.is_remote_frame
    assert len(msg.data) == 8, msg
    d = dict(MSG.decode(bytes(msg.data), decode_choices=False, scaling=False))
    assert d["Response"] == 1, d
    return d


def _check_answer(exp: Expected, got: dict[str, Any], model: Model) -> None:
    assert got["Command"] == exp.command, (exp, got)
    if exp.error == "Zero?":
        assert got["ErrorCode"] in (ERR["Ack"], ERR["Busy"]), got
        if got["ErrorCode"] == ERR["Ack"]:
            model.ram.zero = None  # captured: the model learns the values from the node after the batch
            model.touch(model.now)
        return
    assert got["ErrorCode"] == ERR[exp.error], (exp, got)
    for name, value in exp.signals.items():
        assert got[name] == value or (value != value and got[name] != got[name]), (name, exp, got)


class _Spy:
    """What the node did in a batch, in order: the frames its configuration server was handed (with the time it
    saw) and its reboots. Only the order and the time are taken from the node, never an answer."""

    def __init__(self, h: Harness) -> None:
        self.events: list[tuple[str, can.Message | None, int]] = []
        server, node = h.node.server, h.node
        handle, boot = server.handle, node.boot

        def spy_handle(msg: can.Message, now_ns: int) -> can.Message | None:
            self.events.append(("frame", msg, now_ns))
            return handle(msg, now_ns)

        def spy_boot() -> None:
            self.events.append(("boot", None, 0))
            boot()

        server.handle = spy_handle  # type: ignore[method-assign]
        node.boot = spy_boot  # type: ignore[method-assign]


class _Errors(logging.Handler):
    """The error records of the protocol's logger (an exception inside the server is logged, then answered)."""

    def __init__(self) -> None:
        super().__init__(logging.ERROR)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


@contextlib.contextmanager
def _no_internal_error() -> Iterator[None]:
    errors = _Errors()
    logger = logging.getLogger("vimu.protocol")
    logger.addHandler(errors)
    try:
        yield
    finally:
        logger.removeHandler(errors)
    assert not errors.records, [r.getMessage() for r in errors.records]


def _run_sequence(seq: list[tuple], initial_cycles: int = 40) -> None:
    with tempfile.TemporaryDirectory() as tmp, _no_internal_error():
        path = Path(tmp) / "ee.json"
        h = Harness(store=NvStore(path))
        h.cycles(initial_cycles)
        spy = _Spy(h)
        model = Model()
        batch: list[can.Message] = []
        answered = 0

        def run_batch(cycles: int) -> None:
            nonlocal answered
            file_before = path.read_bytes() if path.exists() else None
            saves_before = model.saves
            h.sent.clear()
            spy.events.clear()
            for m in batch:
                h.node.inject(m)
            h.cycles(cycles)
            answers = [m for m in h.sent if m.arbitration_id == CONFIG_ID]
            handed = [m for kind, m, _ in spy.events if kind == "frame"]
            # every frame on the standard ID reaches the protocol, in order, within the cycles run
            assert [id(m) for m in handed] == [id(m) for m in batch if not m.is_extended_id]
            # exactly one answer per request, the one the model gives, in order; none to a non-request
            left = list(answers)
            for kind, m, now in spy.events:
                if kind == "boot":
                    model.boot()
                    continue
                model.now = now
                exp = model.handle(m, now)  # type: ignore[arg-type]
                if exp is None:
                    continue
                assert left, (f"no answer to {bytes(m.data).hex()}", m, exp)  # type: ignore[union-attr]
                _check_answer(exp, _decode_answer(left.pop(0)), model)
            assert not left, ("answers to no request", [bytes(m.data).hex() for m in left])
            for m in batch:
                if m.is_extended_id:
                    assert model.handle(m, model.now) is None
            assert not model.reset_pending, "an accepted Reset did not take effect within its cycle"
            answered += len(answers)
            actual = _node_image(h)
            if model.ram.zero is None:
                model.ram.zero = actual.zero  # learnt: what Zero captured
            _same(model.ram, actual, "RAM")
            file_after = path.read_bytes() if path.exists() else None
            if model.saves == saves_before:
                assert file_after == file_before, "the stored file changed without an accepted Save"
            else:
                assert file_after is not None and model.stored is not None
                stored = _file_image(path)
                if model.stored.zero is None:
                    model.stored.zero = stored.zero
                _same(model.stored, stored, "stored file")
            batch.clear()

        for a in seq:
            if a[0] == "cycles":
                run_batch(a[1])
            elif a[0] == "wait":
                if batch:
                    run_batch(1)
                h.clock.advance_ns(int(a[1] * 1e9))
            else:
                batch.append(_frame(a, model))
                if len(batch) >= 32:  # within the RX FIFO's 64
                    run_batch(1)
        if batch:
            run_batch(1)


UNLOCK = ("unlock",)
SAVE = ("cmd", CODES["Save"], 0, 0, bytes(5))
RESET = ("cmd", CODES["Reset"], 0, 0, bytes(5))


@pytest.mark.slow
@_settings(300)
@given(seq=actions)
@example(seq=[UNLOCK, ("write", params.get("accel-range"), 0.2, 0), SAVE, ("cycles", 1), RESET, ("cycles", 2),
              ("raw", bytes([0x12, 0, 0, 0, 0, 0, 0, 0]), False, 5)])
@example(seq=[("raw", bytes([0x01, 0, 0, 0, 1, 2, 3, 4]), False, 5)] * 3 + [UNLOCK, ("wait", 11.0), UNLOCK,
                                                                           ("write", params.get("rate"), 0.0, 0)])
@example(seq=[UNLOCK, ("cmd", CODES["SetKey"], 2, 0, bytes([0, 1, 2, 3, 4])), SAVE, RESET, ("cycles", 1), UNLOCK,
              ("fwrite", "TempComp", 0x47, 1.5), ("fwrite", "ZeroOffset", 0x03, -4.0), ("wait", 31.0),
              ("fwrite", "ZeroOffset", 0x03, 1.0)])
@example(seq=[UNLOCK, ("cmd", CODES["Zero"], 0, 0, bytes(5)), ("fwrite", "ZeroOffset", 0x00, 0.5), SAVE,
              ("cmd", CODES["Defaults"], 0, 0, bytes(5)), RESET])
@example(seq=[UNLOCK, ("write", params.get("mode"), 0.5, 0), ("cycles", 1), ("write", params.get("can-id"), 0.0, 0),
              RESET, ("write", params.get("rate"), 1.0, 0), ("cycles", 1)])
def test_config_frames_answer_once_and_change_only_what_a_valid_unlocked_write_says(seq: list[tuple]) -> None:
    _run_sequence(seq)


# ===================================================================================================================
# The file readers of the tools: one line naming the file and exit 2, never a traceback
# ===================================================================================================================
def _cli(argv: list[str]) -> tuple[int, list[str]]:
    """``vimu ARGV`` in this process: (exit code, the lines a user sees on stderr). Warnings and log records of
    WARNING and above count as lines too: outside pytest they reach stderr (warnings' filters, logging's
    last-resort handler), here pytest would catch them."""
    from vimu.tools import cli

    err, out = io.StringIO(), io.StringIO()
    records: list[logging.LogRecord] = []

    class Collect(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            records.append(record)

    handler = Collect(logging.WARNING)
    root = logging.getLogger()
    root.addHandler(handler)
    import warnings

    try:
        with warnings.catch_warnings(record=True) as caught, contextlib.redirect_stderr(err), \
                contextlib.redirect_stdout(out):
            warnings.simplefilter("default")
            rc = cli.main(argv)
    finally:
        root.removeHandler(handler)
    lines = err.getvalue().splitlines()
    lines += [f"warning: {w.message}" for w in caught if not issubclass(w.category, (DeprecationWarning,
                                                                                       PendingDeprecationWarning,
                                                                                       ResourceWarning))]
    lines += [f"log: {r.getMessage()}" for r in records if not r.name.startswith("vimu")]
    return rc, lines


def _one_line_error(rc: int, lines: list[str], path: Path, ok: tuple[int, ...] = (0,)) -> None:
    """Exit 2 with exactly one line, an error naming the file; or one of the exit codes ``ok`` of a file that is
    still valid. Never a traceback."""
    text = "\n".join(lines)
    assert "Traceback" not in text, text
    assert rc in ok + (2,), (rc, text)
    if rc == 2:
        assert len(lines) == 1, lines
        assert "error" in lines[0] and str(path) in lines[0], lines


def _mutations(valid: bytes) -> st.SearchStrategy[bytes]:
    """Random bytes, the valid file cut anywhere, and the valid file with a few bytes replaced, inserted or
    deleted (of its own bytes, of separators and digits, or anything)."""
    def mutate(draw: Callable[[st.SearchStrategy[Any]], Any]) -> bytes:
        data = bytearray(valid)
        for _ in range(draw(st.integers(1, 4))):
            pos = draw(st.integers(0, max(0, len(data) - 1)))
            byte = draw(st.sampled_from(list(b",.;:=-+e\n\r\t \"'[]{}#0123456789nNaIi\x00\xff")) | st.integers(0, 255))
            how = draw(st.sampled_from(["replace", "insert", "delete"]))
            if how == "replace" and data:
                data[pos] = byte
            elif how == "insert":
                data.insert(pos, byte)
            elif data:
                del data[pos]
        return bytes(data)

    return st.one_of(st.binary(max_size=300),
                     st.integers(0, len(valid)).map(lambda n: valid[:n]),
                     st.composite(lambda draw: mutate(draw))())


# --- the telemetry CSV ---------------------------------------------------------------------------------------------
def _valid_telemetry() -> bytes:
    import numpy as np

    from vimu.firmware_sim.scenarios.telemetry import write_telemetry

    n = 6
    t = np.arange(n) * 0.01
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "t.csv"
        gps = [None, (1.0, 2.0, 0.0), None, None, (1.5, 2.0, 0.1), None]
        write_telemetry(path, t, np.tile([0.0, 0.01, -1.0], (n, 1)), np.tile([0.1, -0.2, 0.3], (n, 1)),
                        mag=np.tile([23.8, 1.5, 40.5], (n, 1)), gps=gps, temp=np.full(n, 24.5),
                        truth_deg=np.zeros((n, 3)), speed=np.full(n, 3.0))
        return path.read_bytes()


VALID_TELEMETRY = _valid_telemetry()


def _gz(data: bytes) -> bytes:
    import gzip

    return gzip.compress(data, mtime=0)


@_settings(120)
@given(blob=_mutations(VALID_TELEMETRY) | _mutations(_gz(VALID_TELEMETRY)), tool=st.sampled_from(["simulate", "run"]))
@example(blob=VALID_TELEMETRY, tool="simulate")
@example(blob=VALID_TELEMETRY, tool="run")
def test_a_bad_telemetry_file_is_one_line_and_exit_2(blob: bytes, tool: str) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "rec.csv"
        path.write_bytes(blob)
        if tool == "simulate":
            argv = ["simulate", "--filter", "cf", "--telemetry", str(path), "--out", str(Path(tmp) / "out.csv"),
                    "--duration", "0.05"]
        else:
            argv = ["run", "-i", "virtual", "-c", f"props-{os.getpid()}", "--telemetry", str(path), "--virtual-time",
                    "--duration", "0.05", "--config-store", str(Path(tmp) / "ee.json"), "--quiet"]
        rc, lines = _cli(argv)
        _one_line_error(rc, lines, path)
        if blob == VALID_TELEMETRY:
            assert rc == 0, lines


# --- the trace files of vimu decode and vimu replay ----------------------------------------------------------------
TRACE_SUFFIXES = (".trc", ".asc", ".blf", ".log", ".csv")


def _valid_trace(suffix: str) -> bytes:
    frames = [can.Message(timestamp=100.0 + 0.01 * k, arbitration_id=0x100 + k % 3, data=bytes([k, 1, 2, 3, 4, 5]),
                          is_extended_id=False) for k in range(5)]
    frames.append(can.Message(timestamp=100.06, arbitration_id=0x1ABCDE0, data=b"\x01", is_extended_id=True))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"t{suffix}"
        with can.Logger(str(path)) as writer:
            for m in frames:
                writer.on_message_received(m)
        return path.read_bytes()


VALID_TRACES = {s: _valid_trace(s) for s in TRACE_SUFFIXES}


@st.composite
def trace_files(draw: Callable[[st.SearchStrategy[Any]], Any]) -> tuple[str, bytes]:
    suffix = draw(st.sampled_from(TRACE_SUFFIXES))
    return suffix, draw(_mutations(VALID_TRACES[suffix]))


@pytest.fixture
def no_send(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """vimu replay without its sending (what is tested is what it reads; a mutated timestamp would make it wait)."""
    from vimu.tools import replay

    sent: list[int] = []

    def fake_replay(bus: can.BusABC, frames: Any, loop: bool = False, verbose: bool = False,
                    counter: list[int] | None = None) -> int:
        sent.append(len(frames))
        return len(frames)

    monkeypatch.setattr(replay, "replay", fake_replay)
    return sent


@_settings(250)
@given(trace=trace_files(), tool=st.sampled_from(["decode", "replay"]))
@example(trace=(".blf", VALID_TRACES[".blf"][:-7]), tool="decode")
# python-can's TRC reader logged one line per line it could not parse, on stderr beside the error (fixed in load_log)
@pytest.mark.slow
@example(trace=(".trc", b""), tool="decode")
@example(trace=(".trc", VALID_TRACES[".trc"] + b"garbage line\n"), tool="decode")
@example(trace=(".trc", VALID_TRACES[".trc"] + b"garbage line\n"), tool="replay")
def test_a_bad_trace_file_is_one_line_and_exit_2(no_send: list[int], trace: tuple[str, bytes], tool: str) -> None:
    suffix, blob = trace
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"rec{suffix}"
        path.write_bytes(blob)
        if tool == "decode":
            rc, lines = _cli(["decode", str(path)])
            # decode reads what it can of a truncated file: one warning line naming it, exit 1
            _one_line_error(rc, lines, path, ok=(0, 1))
            if rc == 1:
                assert len(lines) == 1 and "warning" in lines[0] and str(path) in lines[0], lines
        else:
            rc, lines = _cli(["replay", "-i", "virtual", "-c", f"props-{os.getpid()}", "--listen", "0", str(path)])
            _one_line_error(rc, lines, path)
        if blob == VALID_TRACES[suffix]:
            assert rc == 0, lines


@pytest.mark.parametrize("suffix", TRACE_SUFFIXES)
def test_the_valid_traces_are_read(no_send: list[int], suffix: str, tmp_path: Path) -> None:
    """The files the properties mutate are valid: decode and replay take them whole."""
    path = tmp_path / f"rec{suffix}"
    path.write_bytes(VALID_TRACES[suffix])
    rc, lines = _cli(["decode", str(path)])
    assert rc == 0 and not lines, lines
    rc, lines = _cli(["replay", "-i", "virtual", "-c", f"props-{os.getpid()}", "--listen", "0", str(path)])
    assert rc == 0 and no_send == [6], lines


# --- the TOML configuration ----------------------------------------------------------------------------------------
def _valid_toml() -> bytes:
    from vimu.firmware_sim.config import Config
    from vimu.tools.config import write_export

    cfg = Config()
    values = {p.name: cfg.raw[p.signal] for p in params.PARAMS}
    tc = {(q, r, a, c): 0.0 for q in ("accel", "gyro") for r in TC_RANGES[q] for a in "xyz" for c in "ABCD"}
    tc[("accel", 8, "x", "D")] = 0.0125
    zero = {(q, a): 0.0 for q in ("accel", "gyro") for a in "xyz"}
    zero[("gyro", "z")] = -0.25
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "c.toml"
        write_export(path, values, tc, {"FwMajor": 1, "FwMinor": 0, "FwPatch": 0, "HwRevision": 1}, zero)
        return path.read_bytes()


VALID_TOML = _valid_toml()
# structural mutations a byte flip rarely reaches: a table where a value belongs and the reverse, wrong types
TOML_EDITS = st.sampled_from([
    (b"[params]", b"params = 5\n[paramz]"), (b"[zero]", b"zero = 1\n[zerO]"), (b"[tempcomp.accel.2]", b"[tempcomp]"),
    (b"accel = [", b"accel = [[], "), (b"rate = \"100Hz\"", b"rate = 1e400"), (b"rate = \"100Hz\"", b"rate = [1]"),
    (b"mag-offset-x = \"0uT\"", b"mag-offset-x = \"1e308\""), (b"mag-offset-x = \"0uT\"", b"mag-offset-x = 1e308"),
    (b"cf-alpha = \"0.98\"", b"cf-alpha = \"nan\""), (b"can-id = \"0x100\"", b"can-id = \"0x\""),
    (b"format = 1", b"format = \"1\""), (b"[tempcomp.gyro.125]", b"[tempcomp.gyro.125.x.y]"),
    (b"x = [", b"x = 1979-05-27T07:32:00Z\nw = ["), (b"[tempcomp.accel.8]", b"[tempcomp.accel]\n8 = 1\n[q]"),
])


@st.composite
def toml_files(draw: Callable[[st.SearchStrategy[Any]], Any]) -> bytes:
    if draw(st.booleans()):
        return draw(_mutations(VALID_TOML))
    old, new = draw(TOML_EDITS)
    assert old in VALID_TOML, old
    return VALID_TOML.replace(old, new, 1)


@_settings(200)
@given(blob=toml_files(), tool=st.sampled_from(["import", "run"]))
# found: an OverflowError (Param.to_raw), a TypeError (a value where a table belongs) and a UnicodeDecodeError
# (read_export), each printed as one line that did not name the file
@example(blob=VALID_TOML.replace(b"mag-offset-x = \"0uT\"", b"mag-offset-x = \"1e308\""), tool="import")
@example(blob=VALID_TOML.replace(b"[params]", b"params = 5\n[paramz]"), tool="import")
@example(blob=VALID_TOML.replace(b"[tempcomp.accel.8]", b"[tempcomp.accel]\n8 = 1\n[q]"), tool="import")
@example(blob=VALID_TOML.replace(b"format = 1", b"format = 1\n\xff = 1"), tool="import")
# vimu run applied --config after it had printed the bus and the store: the error was the third line
@pytest.mark.slow
@example(blob=VALID_TOML.replace(b"[params]", b"params = 5\n[paramz]"), tool="run")
@example(blob=VALID_TOML.replace(b"rate = \"100Hz\"", b"rate = \"500Hz\""), tool="run")
def test_a_bad_configuration_file_is_one_line_and_exit_2(blob: bytes, tool: str) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "node.toml"
        path.write_bytes(blob)
        channel = f"props-{os.getpid()}"
        if tool == "import":
            # no node on this bus: a valid file is sent and not answered (exit 3)
            rc, lines = _cli(["config", "import", str(path), "-i", "virtual", "-c", channel, "--timeout", "0.01"])
            _one_line_error(rc, lines, path, ok=(3,))
        else:
            rc, lines = _cli(["run", "-i", "virtual", "-c", channel, "--config", str(path), "--virtual-time",
                              "--duration", "0.03", "--config-store", str(Path(tmp) / "ee.json"), "--quiet"])
            _one_line_error(rc, lines, path)


@pytest.mark.parametrize("tool", ["import", "run"])
def test_the_valid_configuration_file_is_accepted(tool: str, tmp_path: Path) -> None:
    path = tmp_path / "node.toml"
    path.write_bytes(VALID_TOML)
    if tool == "import":
        rc, lines = _cli(["config", "import", str(path), "-i", "virtual", "-c", "props-valid", "--timeout", "0.01"])
        assert rc == 3 and "no response" in lines[-1], lines  # checked, sent, and no node to answer
    else:
        rc, lines = _cli(["run", "-i", "virtual", "-c", "props-valid", "--config", str(path), "--virtual-time",
                          "--duration", "0.03", "--config-store", str(tmp_path / "ee.json"), "--quiet"])
        assert rc == 0 and any("configuration in RAM over the stored one" in line for line in lines), lines
