"""The configuration parameter table: one row per 0x0E5 parameter.

A row names the parameter (CLI name), its DBC signal (which is also its 0x0E5 command), its default and when it
takes effect. Everything else (unit, range, resolution, allowed values, encoding) is read from the DBC signal, so
the node's range checks, the CLI's parsing and listing, and the store all follow ``dbc/vimu.dbc``. A new parameter
is one row here and one signal there.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from collections.abc import Callable

from cantools.database.can import Signal

from vimu import dbc
from vimu.firmware_sim.errors import ConfigError
from vimu.firmware_sim.frames import (CONFIG_ID, DBC_BASE_ID, OUTPUT_NAMES, RESERVED_TOP_ID,
                                  resolution_digits, wheel_speed_id)

CONFIG_MESSAGE = "IMU_Config"
#: the parameters that are CAN IDs (written and read as 0x...)
ID_SIGNALS = ("CanBaseId", "WheelSpeedId")


class ParamError(ConfigError):
    """A value the parameter does not accept; ``reason`` is the DBC ErrorCode name the node answers with."""

    def __init__(self, message: str, reason: str = "OutOfRange") -> None:
        super().__init__(message)
        self.reason = reason


def _check_base_id(raw: int) -> None:
    block = range(raw, raw + len(OUTPUT_NAMES))
    if CONFIG_ID in block:
        raise ParamError(f"base ID 0x{raw:03X} would put an output frame on the reserved ID 0x0E5")
    if block[-1] >= RESERVED_TOP_ID:
        raise ParamError(f"base ID 0x{raw:03X} would put an output frame on the reserved IDs 0x{RESERVED_TOP_ID:03X}"
                         f"..0x7FF (SIM_Pins, the PIL frames): at most 0x{RESERVED_TOP_ID - len(OUTPUT_NAMES):03X}")


def _check_wheel_id(raw: int) -> None:
    if raw == CONFIG_ID:
        raise ParamError("wheel-id 0x0E5 is the reserved configuration ID")
    if raw >= RESERVED_TOP_ID:
        raise ParamError(f"wheel-id 0x{raw:03X} is one of the reserved IDs 0x{RESERVED_TOP_ID:03X}..0x7FF (SIM_Pins, "
                         f"the PIL frames)")


def check_ids(base_id: int, wheel_id: int) -> None:
    """The IDs of two parameters that must not meet: the node's output block and the frame it listens to."""
    if base_id <= wheel_id < base_id + len(OUTPUT_NAMES):
        raise ParamError(f"wheel-id 0x{wheel_id:03X} would be one of the node's own output IDs 0x{base_id:03X}.."
                         f"0x{base_id + len(OUTPUT_NAMES) - 1:03X} (can-id)")


@dataclass(frozen=True)
class Param:
    """One row of the parameter table: name, its 0x0E5 signal (range, scale and unit come from the DBC), default,
    when a write takes effect and whether a Save keeps it."""

    name: str
    signal: str
    default: float
    effect: str = "immediate"  # or "reset"
    doc: str = ""
    #: False: a Save does not keep it (the store holds the default; every boot starts with the default)
    persist: bool = True
    check: Callable[[int], None] | None = field(default=None, compare=False)

    # --- from the DBC ----------------------------------------------------------------------------------------
    @cached_property
    def dbc_signal(self) -> Signal:
        return dbc.load().get_message_by_name(CONFIG_MESSAGE).get_signal_by_name(self.signal)

    @cached_property
    def command(self) -> int:
        """The 0x0E5 command (multiplexer value) that reads and writes this parameter."""
        ids = self.dbc_signal.multiplexer_ids
        assert ids and len(ids) == 1, self.signal
        return ids[0]

    @property
    def unit(self) -> str:
        return self.dbc_signal.unit or ""

    @property
    def scale(self) -> float:
        return float(self.dbc_signal.scale)

    @cached_property
    def choices(self) -> dict[int, str]:
        """Allowed raw values and their names, when the parameter is an enumeration."""
        return {int(k): str(v) for k, v in (self.dbc_signal.choices or {}).items()}

    @property
    def minimum(self) -> float:
        lo = self.dbc_signal.minimum
        assert lo is not None, f"{self.signal} has no minimum in the DBC"
        return float(lo)

    @property
    def maximum(self) -> float:
        hi = self.dbc_signal.maximum
        assert hi is not None, f"{self.signal} has no maximum in the DBC"
        return float(hi)

    @property
    def default_raw(self) -> int:
        return self.to_raw(self.default)

    # --- conversions -----------------------------------------------------------------------------------------
    def to_raw(self, value: float) -> int:
        """Physical value -> raw integer, checked against the DBC range and allowed values."""
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ParamError(f"{self.name}: {value!r} is not a finite number")
        sig = self.dbc_signal
        raw_f = (float(value) - float(sig.offset)) / self.scale
        if not math.isfinite(raw_f):  # 1e308 uT in 0.001 uT steps: beyond any range (and beyond round())
            raise ParamError(f"{self.name}: {value:g} is outside {self.describe_range()}")
        raw = round(raw_f)
        if abs(raw - raw_f) > 1e-6 * max(1.0, abs(raw_f)):
            raise ParamError(f"{self.name}: {value:g} is not a multiple of the resolution "
                             f"{f'{self.scale:g} {self.unit}'.strip()}")
        self.check_raw(raw)
        return raw

    def from_raw(self, raw: int) -> float:
        """The physical value, rounded to the resolution's decimals (0.1 x 68 is 6.8)."""
        sig = self.dbc_signal
        if self.scale == 1 and float(sig.offset) == 0:
            return int(raw)
        return round(raw * self.scale + float(sig.offset), resolution_digits(self.scale))

    def check_raw(self, raw: int) -> None:
        """Raise ParamError unless ``raw`` is a value this parameter may take."""
        if self.choices:
            if raw not in self.choices:
                allowed = ", ".join(self.choices.values())
                raise ParamError(f"{self.name}: {self.format_raw(raw)} is not one of {allowed}")
        else:
            value = raw * self.scale + float(self.dbc_signal.offset)
            lo, hi = self.minimum, self.maximum
            tol = self.scale / 2
            if not (lo - tol <= value <= hi + tol):
                raise ParamError(f"{self.name}: {self.format_raw(raw)} is outside {self.describe_range()}")
        if self.check is not None:
            self.check(raw)

    # --- human text ------------------------------------------------------------------------------------------
    def parse(self, text: str) -> int:
        """Human text ('8g', '500k', '0x200', '20.25', 'cf') -> raw value. Raises ParamError."""
        t = text.strip()
        for raw, label in self.choices.items():
            if t.lower() == label.lower():
                return raw
        candidates = [t]
        unit = self.unit.lower()
        low = t.lower()
        for suffix in {unit, "dps", "hz", "g", "ut"}:
            if suffix and low.endswith(suffix) and len(low) > len(suffix):
                candidates.append(t[: -len(suffix)].strip())
        for cand in candidates:
            try:
                number: float = int(cand, 0)
            except ValueError:
                try:
                    number = float(cand)
                except ValueError:
                    continue
            return self.to_raw(number)
        hint = f" (one of {', '.join(self.choices.values())})" if self.choices else ""
        raise ParamError(f"{self.name}: cannot read {text!r}{hint}")

    def format_raw(self, raw: int) -> str:
        """The value as a person writes it, exactly (every digit of the resolution: -1199.995 uT, not
        -1199.99 uT): what `vimu config export` writes and `import` reads back."""
        if raw in self.choices:
            return self.choices[raw]
        if self.signal in ID_SIGNALS:
            return f"0x{raw:03X}" if raw >= 0 else f"-0x{-raw:03X}"
        value = self.from_raw(raw)
        if isinstance(value, float):
            text = f"{value:.{resolution_digits(self.scale)}f}"
            text = text.rstrip("0").rstrip(".") if "." in text else text
            text = "0" if text in ("-0", "") else text
        else:
            text = str(value)
        return f"{text} {self.unit}".strip()

    def describe_range(self) -> str:
        if self.choices:
            return "|".join(self.choices.values())
        if self.signal in ID_SIGNALS:
            return f"0x000..0x{int(self.maximum):03X}"
        return f"{self.minimum:g}..{self.maximum:g} {self.unit}".strip()


def _filter_check(raw: int) -> None:
    from vimu.firmware_sim.filters import available  # the filters that exist in this firmware

    if raw not in available():
        raise ParamError(f"filter code {raw} is not implemented in this firmware", reason="NotSupported")


PARAMS: tuple[Param, ...] = (
    Param("can-id", "CanBaseId", DBC_BASE_ID, doc="base CAN ID of the output frames", check=_check_base_id),
    Param("bitrate", "Bitrate", 1000, effect="reset", doc="CAN bit rate"),
    Param("accel-range", "AccelRange", 8, doc="accelerometer range"),
    Param("gyro-range", "GyroRange", 250, doc="gyroscope range"),
    Param("accel-cutoff", "AccelCutoff", 20.25, doc="accelerometer 3 dB cut-off"),
    Param("gyro-cutoff", "GyroCutoff", 20.8, doc="gyroscope 3 dB cut-off"),
    Param("filter", "FilterType", 3, doc="attitude filter", check=_filter_check),
    Param("rate", "OutputRate", 100, doc="cycle rate (timer tick)"),
    Param("cf-alpha", "CfAlpha", 0.98, doc="complementary filter weight alpha (eq. 3.5)"),
    Param("mag-offset-x", "MagOffsetX", 0.0, doc="magnetometer hard-iron offset x"),
    Param("mag-offset-y", "MagOffsetY", 0.0, doc="magnetometer hard-iron offset y"),
    Param("mag-offset-z", "MagOffsetZ", 0.0, doc="magnetometer hard-iron offset z"),
    Param("mag-field-n", "MagFieldN", 23.8, doc="Earth field the EKF expects, north (default Bologna)"),
    Param("mag-field-e", "MagFieldE", 1.5, doc="Earth field the EKF expects, east"),
    Param("mag-field-d", "MagFieldD", 40.5, doc="Earth field the EKF expects, down"),
    Param("ekf-timeout", "EkfTimeout", 5.0, doc="fall back (to ekf-backup) after this long without EKF corrections"),
    Param("ekf-roll-var-max", "EkfRollVarMax", 4.0, doc="fall back (to ekf-backup) above this EKF roll variance"),
    Param("ekf-accel-noise", "EkfAccelNoise", 0.002, doc="EKF Q: accelerometer noise per sample"),
    Param("ekf-gyro-noise", "EkfGyroNoise", 0.1, doc="EKF Q: gyroscope noise per sample"),
    Param("ekf-gps-noise", "EkfGpsNoise", 0.1, doc="EKF R: GPS velocity noise per axis"),
    Param("ekf-mag-noise", "EkfMagNoise", 0.3, doc="EKF R: magnetometer noise per axis"),
    Param("ekf-bias", "EkfBiasStates", 3, doc="EKF bias states beyond the thesis"),
    Param("lag-comp", "LagCompensation", 1, doc="advance the angles by the sensor low-pass group delay"),
    Param("wheel-id", "WheelSpeedId", wheel_speed_id(), doc="CAN ID of the ECU's wheel-speed frame the node listens to",
          check=_check_wheel_id),
    Param("wheel-source", "WheelSpeedSource", 1,
          doc="which wheel speed of that frame the filters take: off, front, rear"),
    Param("wheel-crown", "WheelCrownRatio", 0.2, doc="tyre crown radius / rolling radius: the lean correction of the "
          "wheel speed"),
    Param("ekf-backup", "EkfBackup", 1, doc="what an EKF falls back to: ahrs, or cf as in the thesis (4.1)"),
    Param("ekf-fallback", "EkfFallbackRule", 1,
          doc="when an EKF falls back: thesis (4.1), or observability (also while the inclination is unobservable)"),
    Param("mode", "Mode", 0, doc="readings from the sensors (normal) or the PIL frames (pil-lockstep, pil-realtime)",
          persist=False),
)

BY_NAME: dict[str, Param] = {p.name: p for p in PARAMS}
BY_SIGNAL: dict[str, Param] = {p.signal: p for p in PARAMS}


def get(name: str) -> Param:
    """The parameter by CLI name or DBC signal name."""
    p = BY_NAME.get(name) or BY_SIGNAL.get(name)
    if p is None:
        raise ConfigError(f"unknown parameter {name!r}; known: {', '.join(BY_NAME)}")
    return p


def by_command(command: int) -> Param | None:
    for p in PARAMS:
        if p.command == command:
            return p
    return None


# --- temperature compensation table (eq. 3.15), addressed by TcQuantity/TcAxis/TcRange/TcCoef ------------------
TC_QUANTITIES = ("accel", "gyro")
TC_RANGES = {"accel": (2, 4, 8, 16), "gyro": (125, 250, 500, 1000, 2000)}
TC_AXES = ("x", "y", "z")
TC_COEFS = ("A", "B", "C", "D")
