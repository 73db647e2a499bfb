"""Fault injection: one plan of faults, applied at the seams the firmware already has.

A fault has a kind, a start (seconds of node time, as the scenario's), a duration (0: one cycle) and, by kind, a
target (an axis or a sensor) and a value. The plan is given to ``vimu run``, ``vimu simulate`` and ``vimu pil``
(``--fault SPEC``, repeatable, or ``--fault FILE.toml``) and at run time over the bus (``SIM_Fault``, 0x7FD: starts
at once). Where each kind acts:

============================  ======================================================================================
the world (before the chips)  ``temp-step``: the board's surroundings jump by ``value`` degC (the die follows, and the
                              offsets' drift with it; a recording or a PIL input: the temperature reading)
the readings (the read task)  ``gps-outage`` (no fix), ``gps-degraded`` (the fix's noise x ``value``),
                              ``mag-disturbance`` (``value`` uT added on the target axes), ``accel-``/``gyro-stuck``
                              (the reading frozen at ``value``, or at its value when the fault began), ``-spike``
                              (``value`` added, one cycle by default), ``-bias`` (a step of ``value``), ``-saturation``
                              (the reading at full scale, the sign of ``value``), ``read-error`` (the I2C/SPI read of
                              the target sensor fails: the task keeps the last value and counts)
the CAN controller            ``tx-fail`` (``send`` raises, as python-can's does on a full queue or bus-off),
                              ``rx-loss`` (a share ``value`` of the received frames dropped before the RX FIFO)
the clock                     ``clock-stall`` (the host stalls ``value`` ms in the read task: the cycle overruns)
============================  ======================================================================================

The README's fault table says what the node does about each, and the tests check it.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from collections.abc import Iterable
from typing import Any

import can
import numpy as np
from cantools.database import Message
from cantools.database.errors import DecodeError

from vimu.firmware_sim.errors import ConfigError
from vimu.firmware_sim.frames import decode_raw
from vimu.firmware_sim.samples import Readings, Truth

log = logging.getLogger("vimu.faults")

#: kind -> (the DBC's FaultKind code, the targets it takes, its default target, its default value, the value's unit)
KINDS: dict[str, tuple[int, tuple[str, ...], str, float | None, str]] = {
    "gps-outage": (1, ("all",), "all", None, ""),
    "gps-degraded": (2, ("all",), "all", 10.0, "x noise"),
    "mag-disturbance": (3, ("all", "x", "y", "z"), "x", 50.0, "uT"),
    "accel-stuck": (4, ("all", "x", "y", "z"), "all", None, "g"),
    "gyro-stuck": (5, ("all", "x", "y", "z"), "all", None, "deg/s"),
    "accel-spike": (6, ("all", "x", "y", "z"), "z", 8.0, "g"),
    "gyro-spike": (7, ("all", "x", "y", "z"), "x", 500.0, "deg/s"),
    "accel-bias": (8, ("all", "x", "y", "z"), "all", 0.05, "g"),
    "gyro-bias": (9, ("all", "x", "y", "z"), "all", 1.0, "deg/s"),
    "accel-saturation": (10, ("all", "x", "y", "z"), "all", 1.0, "sign"),
    "gyro-saturation": (11, ("all", "x", "y", "z"), "all", 1.0, "sign"),
    "temp-step": (12, ("all",), "all", 10.0, "degC"),
    "read-error": (13, ("all", "imu", "mag", "gps"), "imu", None, ""),
    "tx-fail": (14, ("all",), "all", None, ""),
    "rx-loss": (15, ("all",), "all", 1.0, "share"),
    "clock-stall": (16, ("all",), "all", 50.0, "ms"),
}
KIND_BY_CODE = {code: name for name, (code, *_rest) in KINDS.items()}
#: the DBC's FaultTarget codes
TARGETS = {"all": 0, "x": 1, "y": 2, "z": 3, "imu": 4, "mag": 5, "gps": 6}
TARGET_BY_CODE = {v: k for k, v in TARGETS.items()}
AXES = {"x": (0,), "y": (1,), "z": (2,), "all": (0, 1, 2)}
#: the longest fault the SIM_Fault frame carries (its 16-bit duration at 0.01 s) and the longest stall taken
MAX_DURATION_S = 655.35
MAX_STALL_MS = 10_000.0
SPEC_RE = re.compile(r"^(?P<kind>[a-z-]+)@(?P<start>[^+:=]+)(?:\+(?P<dur>[^:=]+))?(?::(?P<target>[a-z]+))?"
                     r"(?:=(?P<value>.+))?$")
SPEC_HELP = ("KIND@START[+DURATION][:TARGET][=VALUE], e.g. gps-outage@30+10, gyro-stuck@20+5:x=12.5, "
             "clock-stall@40=80; kinds: " + ", ".join(KINDS))


@dataclass(frozen=True)
class Fault:
    """One fault: ``kind`` from :data:`KINDS`, active from ``start_s`` for ``duration_s`` (0: the first cycle at or
    after ``start_s``), on ``target``, of ``value`` (None: the kind's default, or for a stuck sensor its reading when
    the fault began)."""

    kind: str
    start_s: float
    duration_s: float = 0.0
    target: str = ""
    value: float | None = None

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ConfigError(f"unknown fault kind {self.kind!r}; kinds: {', '.join(KINDS)}")
        _code, targets, default_target, default_value, _unit = KINDS[self.kind]
        if not self.target:
            object.__setattr__(self, "target", default_target)
        if self.target not in targets:
            raise ConfigError(f"fault {self.kind}: target {self.target!r}; it takes {', '.join(targets)}")
        if not (math.isfinite(self.start_s) and self.start_s >= 0.0):
            raise ConfigError(f"fault {self.kind}: start {self.start_s!r} s, a time >= 0")
        if not (math.isfinite(self.duration_s) and 0.0 <= self.duration_s <= 1e7):
            raise ConfigError(f"fault {self.kind}: duration {self.duration_s!r} s, 0 (one cycle) or more")
        if self.value is None and default_value is not None:
            object.__setattr__(self, "value", float(default_value))
        v = self.value
        if v is not None and not math.isfinite(v):
            raise ConfigError(f"fault {self.kind}: value {v!r} is not a number")
        if self.kind == "gps-degraded" and v is not None and not 1.0 <= v <= 1000.0:
            raise ConfigError(f"fault gps-degraded: the noise factor {v:g} is not within 1..1000")
        if self.kind == "rx-loss" and v is not None and not 0.0 <= v <= 1.0:
            raise ConfigError(f"fault rx-loss: the share of frames dropped {v:g} is not within 0..1")
        if self.kind == "clock-stall" and v is not None and not 0.0 < v <= MAX_STALL_MS:
            raise ConfigError(f"fault clock-stall: {v:g} ms, a stall of 0..{MAX_STALL_MS:g} ms")
        if self.kind.endswith("-saturation") and v is not None and v == 0.0:
            raise ConfigError(f"fault {self.kind}: value is the sign of the full scale, +1 or -1")

    @property
    def code(self) -> int:
        return KINDS[self.kind][0]

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s

    def describe(self) -> str:
        unit = KINDS[self.kind][4]
        text = f"{self.kind} at {round(self.start_s, 2):g} s " + (f"for {self.duration_s:g} s" if self.duration_s
                                                                    else "for one cycle")
        if self.target not in ("all", ""):
            text += f" on {self.target}"
        if self.value is not None:
            text += f", {self.value:g}" + (f" {unit}" if unit and unit not in ("sign", "share", "x noise") else
                                           f" ({unit})" if unit else "")
        return text


def parse_spec(text: str) -> Fault:
    """A fault from ``KIND@START[+DURATION][:TARGET][=VALUE]`` (seconds, the kind's unit); ConfigError says why not."""
    m = SPEC_RE.match(text.strip())
    if m is None:
        raise ConfigError(f"fault {text!r}: not {SPEC_HELP}")

    def number(name: str, raw: str | None) -> float | None:
        if raw is None:
            return None
        try:
            return float(raw)
        except ValueError:
            raise ConfigError(f"fault {text!r}: {name} {raw!r} is not a number") from None

    start = number("start", m["start"])
    assert start is not None
    return Fault(m["kind"], start, number("duration", m["dur"]) or 0.0, m["target"] or "", number("value",
                                                                                                   m["value"]))


def load_toml(path: Path) -> list[Fault]:
    """The faults of a TOML file: ``[[fault]]`` tables of ``kind``, ``start``, ``duration``, ``target``, ``value``.
    A file that cannot be read or holds anything else is a ConfigError naming the file and the entry."""
    try:
        doc = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"{path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text file (UTF-8 TOML expected)") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not TOML: {exc}") from None
    extra = set(doc) - {"fault"}
    if extra:
        raise ConfigError(f"{path}: unknown table(s) {', '.join(sorted(extra))}; a fault plan has [[fault]] entries")
    entries = doc.get("fault", [])
    if not isinstance(entries, list) or not all(isinstance(e, dict) for e in entries):
        raise ConfigError(f"{path}: 'fault' must be an array of tables ([[fault]])")
    faults = []
    for i, e in enumerate(entries, 1):
        unknown = set(e) - {"kind", "start", "duration", "target", "value"}
        if unknown:
            raise ConfigError(f"{path}: fault {i}: unknown key(s) {', '.join(sorted(unknown))}")
        try:
            kind, start = e["kind"], e["start"]
        except KeyError as exc:
            raise ConfigError(f"{path}: fault {i}: no {exc.args[0]!r}") from None
        numbers = {k: e[k] for k in ("start", "duration", "value") if k in e}
        for k, v in numbers.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ConfigError(f"{path}: fault {i}: {k} {v!r} is not a number")
        if not isinstance(kind, str) or not isinstance(e.get("target", ""), str):
            raise ConfigError(f"{path}: fault {i}: kind and target are strings")
        try:
            faults.append(Fault(kind, float(start), float(e.get("duration", 0.0)), e.get("target", ""),
                                None if "value" not in e else float(e["value"])))
        except ConfigError as exc:
            raise ConfigError(f"{path}: fault {i}: {exc}") from None
    return faults


def from_arguments(specs: Iterable[str]) -> list[Fault]:
    """``--fault`` values: a spec each, or a ``.toml`` file of faults."""
    faults: list[Fault] = []
    for spec in specs:
        if spec.endswith(".toml"):
            faults.extend(load_toml(Path(spec)))
        else:
            faults.append(parse_spec(spec))
    return faults


@dataclass
class FaultCounters:
    """What the fault plan did so far (SIM_FaultStatus): faults started, ended, frames dropped, sends failed."""
    started: int = 0
    ended: int = 0
    #: received frames the rx-loss fault dropped
    rx_dropped: int = 0
    #: sends the tx-fail fault made raise
    tx_failed: int = 0


class FaultPlan:
    """The faults of a run and which are active this cycle. :meth:`cycle` at the start of each cycle (the read task),
    with the cycle's time; the seams ask it the rest."""

    def __init__(self, faults: Iterable[Fault] = (), seed: int = 0) -> None:
        self.faults: list[Fault] = sorted(faults, key=lambda f: f.start_s)
        self.active: list[Fault] = []
        self.counters = FaultCounters()
        self._fired: set[int] = set()
        self._was_active: set[int] = set()
        # a stream of its own: faults leave the sensors' noise draws as they are without them
        self._rng = np.random.default_rng([int(seed), 0xFA17])
        self._stuck: dict[int, np.ndarray] = {}
        self.t = 0.0

    def __bool__(self) -> bool:
        return bool(self.faults)

    def add(self, fault: Fault) -> None:
        self.faults.append(fault)
        self.faults.sort(key=lambda f: f.start_s)

    def clear(self) -> None:
        """Every fault ends now (the SIM_Fault clear action)."""
        for f in self.active:
            self._ended(f)
        self.faults.clear()
        self.active = []
        self._was_active.clear()
        self._stuck.clear()

    # --- time ----------------------------------------------------------------------------------------------
    def cycle(self, t: float) -> None:
        """Which faults act in the cycle at ``t``: a fault of a duration while ``start <= t < start + duration``,
        a fault of one cycle in the first cycle at or after its start."""
        self.t = t
        if not self.faults:
            return
        active = []
        for f in self.faults:
            key = id(f)
            if f.duration_s > 0.0:
                on = f.start_s <= t < f.end_s
            else:
                on = t >= f.start_s and key not in self._fired
                if on:
                    self._fired.add(key)
            if on:
                active.append(f)
                if key not in self._was_active:
                    self._was_active.add(key)
                    self.counters.started += 1
                    log.info("fault %s: active", f.describe())
            elif key in self._was_active:
                self._was_active.discard(key)
                self._stuck.pop(key, None)
                self._ended(f)
        self.active = active
        # a plan whose faults all ended is dropped (a long run keeps no list of past faults)
        if not active and all(f.duration_s > 0.0 and t >= f.end_s or f.duration_s == 0.0 and id(f) in self._fired
                              for f in self.faults):
            self.faults.clear()
            self._fired.clear()

    def _ended(self, f: Fault) -> None:
        self.counters.ended += 1
        log.info("fault %s: ended", f.describe())

    def of(self, kind: str) -> list[Fault]:
        return [f for f in self.active if f.kind == kind]

    @property
    def active_mask(self) -> int:
        """Bit ``code - 1`` for each kind active (SIM_FaultStatus.FaultActiveMask)."""
        mask = 0
        for f in self.active:
            mask |= 1 << (f.code - 1)
        return mask

    # --- the seams -----------------------------------------------------------------------------------------
    def truth(self, truth: Truth) -> Truth:
        """The world the chips feel this cycle (``temp-step``)."""
        steps = self.of("temp-step")
        if not steps:
            return truth
        return dataclasses.replace(truth, ambient_c=truth.ambient_c + sum(float(f.value or 0.0) for f in steps))

    def readings(self, r: Readings, last: Readings | None, full_scale: tuple[float, float], gps_sigma: float,
                 modelled: bool) -> tuple[Readings, set[str]]:
        """This cycle's readings with the sensor faults applied, and the sensors whose read failed (``imu``,
        ``mag``, ``gps``). ``last``: the readings the task kept last cycle; ``full_scale``: accel g, gyro deg/s at
        the configured ranges; ``gps_sigma``: the receiver's noise (m/s); ``modelled``: the temperature came from
        the chip models (a temp-step acted on the world already)."""
        if not self.active:
            return r, set()
        accel = np.array(r.accel_g, dtype=float)
        gyro = np.array(r.gyro_dps, dtype=float)
        temp, mag = r.temp_c, None if r.mag_ut is None else np.array(r.mag_ut, dtype=float)
        gps = None if r.gps_vel is None else np.array(r.gps_vel, dtype=float)
        saturated = r.saturated
        failed: set[str] = set()
        for f in self.active:
            k, axes, v = f.kind, AXES.get(f.target, (0, 1, 2)), f.value
            if k == "gps-outage":
                gps = None
            elif k == "gps-degraded" and gps is not None and v is not None:
                gps = gps + self._rng.normal(0.0, gps_sigma * math.sqrt(max(0.0, v * v - 1.0)), 3)
            elif k == "mag-disturbance" and mag is not None and v is not None:
                mag[list(axes)] += v
            elif k in ("accel-stuck", "gyro-stuck"):
                vec = accel if k == "accel-stuck" else gyro
                held = self._stuck.setdefault(id(f), vec.copy())
                for a in axes:
                    vec[a] = held[a] if v is None else v
            elif k in ("accel-spike", "gyro-spike", "accel-bias", "gyro-bias") and v is not None:
                (accel if k.startswith("accel") else gyro)[list(axes)] += v
            elif k in ("accel-saturation", "gyro-saturation"):
                fs = full_scale[0] if k.startswith("accel") else full_scale[1]
                (accel if k.startswith("accel") else gyro)[list(axes)] = math.copysign(fs, v or 1.0)
                saturated = True
            elif k == "temp-step" and not modelled:
                temp += float(v or 0.0)
            elif k == "read-error":
                sensors = ("imu", "mag", "gps") if f.target == "all" else (f.target,)
                failed.update(sensors)
        fa, fg = full_scale
        accel, gyro = np.clip(accel, -fa, fa), np.clip(gyro, -fg, fg)  # the chip's registers end at full scale
        if "imu" in failed and last is not None:
            accel, gyro, temp = np.array(last.accel_g), np.array(last.gyro_dps), last.temp_c
        if "mag" in failed and mag is not None:
            mag = None if last is None or last.mag_ut is None else np.array(last.mag_ut)
        if "gps" in failed and gps is None:
            failed.discard("gps")  # no fix was due: no read to fail
        elif "gps" in failed:
            gps = None  # a failed read of the receiver: no fix this cycle (a kept fix would count twice)
        if "mag" in failed and r.mag_ut is None:
            failed.discard("mag")
        out = dataclasses.replace(r, accel_g=accel, gyro_dps=gyro, temp_c=temp, mag_ut=mag, gps_vel=gps,
                                  saturated=saturated, imu6=None)
        return out, failed

    @property
    def tx_failing(self) -> bool:
        """``send`` raises this cycle (tx-fail)."""
        return bool(self.active) and any(f.kind == "tx-fail" for f in self.active)

    def drop_rx(self) -> bool:
        """A received frame is lost before the RX FIFO (rx-loss, its share of them)."""
        if not self.active:
            return False
        for f in self.active:
            if f.kind == "rx-loss" and (f.value is None or f.value >= 1.0 or self._rng.random() < f.value):
                self.counters.rx_dropped += 1
                return True
        return False

    def stall_ns(self) -> int:
        """How long the host stalls in this cycle's read task (clock-stall), ns."""
        if not self.active:
            return 0
        return int(sum(float(f.value or 0.0) for f in self.of("clock-stall")) * 1e6)


def from_frame(values: dict[str, Any], now_s: float) -> Fault | None:
    """The fault a ``SIM_Fault`` frame injects (raw signal values), starting at ``now_s``; None for a clear. A value
    of NaN (or 0, but for a stuck sensor) is the kind's default, so that ``vimu send SIM_Fault FaultKind=clock-stall``
    works as written. ConfigError when the frame names no kind or a target the kind does not take."""
    if int(values["FaultAction"]) == 1:
        return None
    code = int(values["FaultKind"])
    if code not in KIND_BY_CODE:
        raise ConfigError(f"SIM_Fault: unknown fault kind {code}")
    target = TARGET_BY_CODE.get(int(values["FaultTarget"]))
    if target is None:
        raise ConfigError(f"SIM_Fault: unknown target {int(values['FaultTarget'])}")
    value: float | None = float(values["FaultValue"])
    kind = KIND_BY_CODE[code]
    # NaN, or 0 for a kind whose value 0 would do nothing (or is no value: a stall, a noise factor, a sign), is the
    # kind's default; a sensor stuck at 0 is one
    if value is not None and (math.isnan(value) or value == 0.0 and KINDS[kind][3] is not None):
        value = None
    if KINDS[kind][3] is None and not kind.endswith("-stuck"):  # a kind without a value (an outage, tx-fail)
        value = None
    return Fault(kind, now_s, int(values["FaultDuration"]) * 0.01, target, value)


def apply_frame(plan: FaultPlan, msg: can.Message, message: Message, now_s: float) -> bool:
    """Apply a received ``SIM_Fault`` (``message``: its DBC definition) to ``plan`` at ``now_s``: a fault injected,
    or every fault cleared. False (said) for a frame that cannot be: a remote frame, one too short for the DBC
    (cantools' DecodeError), one naming no kind or target (ConfigError): a receive error, not a stopped node."""
    try:
        if msg.is_remote_frame:
            raise ValueError("a remote frame")
        fault = from_frame(decode_raw(message, bytes(msg.data[:message.length])), now_s)
    except (DecodeError, ConfigError, ValueError) as exc:
        log.warning("SIM_Fault ignored: %s", exc)
        return False
    if fault is None:
        log.info("every fault cleared (SIM_Fault)")
        plan.clear()
    else:
        plan.add(fault)
    return True
