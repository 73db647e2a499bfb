"""Bosch BMI160 6-axis IMU, as the board reads it.

Signal chain per axis, each sample:

    truth -> + constant offset + temperature drift of the offset (a cubic per axis)
          -> saturate at the range's full scale -> 3 dB low-pass (configured cut-off, run at the board's sampling rate)
          -> + white noise -> quantise to the range's LSB -> int16

The white-noise figures are those of the output (after the low-pass), per sample.

Sensitivities from the datasheet: accel 16384/8192/4096/2048 LSB/g for +-2/4/8/16 g, gyro 262.4/131.2/65.6/32.8/16.4
LSB/(deg/s) for +-125/250/500/1000/2000 deg/s. Temperature: 0x8000 LSB = 23 degC, 1/512 K per LSB, a die that warms
by ``self_heating_c`` above ambient with a time constant ``heating_tau_s``.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any
from collections.abc import Sequence

import numpy as np

from vimu.firmware_sim import equations, kernels
from vimu.firmware_sim.samples import Truth
from vimu.firmware_sim.sensors.lowpass import design, group_delay_s
from vimu.firmware_sim.sensors.noise import NormalRows

ACCEL_LSB_PER_G = {2: 16384.0, 4: 8192.0, 8: 4096.0, 16: 2048.0}
GYRO_LSB_PER_DPS = {125: 262.4, 250: 131.2, 500: 65.6, 1000: 32.8, 2000: 16.4}
ACCEL_CUTOFFS_HZ = (10.12, 20.25, 40.50)
GYRO_CUTOFFS_HZ = (10.7, 20.8, 39.9)
INT16_MIN, INT16_MAX = -32768, 32767
TEMP_LSB_PER_K = 512.0
TEMP_ZERO_C = 23.0


@dataclass(frozen=True)
class Bmi160Noise:
    """Noise figures of one device: white noise (1 sigma per sample) and 1-sigma spread of the constant offsets."""

    accel_white_g: float = 0.001
    gyro_white_dps: float = 0.05
    accel_offset_g: float = 0.005
    gyro_offset_dps: float = 0.1
    #: scale of the temperature drift of the offsets: about the largest |drift| over 0..80 degC (0 at 25 degC)
    accel_drift_g: float = 0.01
    gyro_drift_dps: float = 0.3

    @classmethod
    def none(cls) -> Bmi160Noise:
        return cls(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def random_drift(rng: np.random.Generator, scale: float) -> np.ndarray:
    """(3, 4) coefficients [A, B, C, D] per axis of a cubic offset drift ``A T^3 + B T^2 + C T + D`` (T in degC),
    zero at 25 degC and of size about ``scale`` at the ends of 0..80 degC (fig. 3.6: a device-specific curve)."""
    out = np.zeros((3, 4))
    if not scale:
        return out
    for axis in range(3):
        a = rng.normal(0.0, scale / math.sqrt(3.0), 3)  # in u = (T - 25) / 55, u in [-0.45, 1]
        poly_u = np.polynomial.Polynomial([0.0, a[0], a[1], a[2]])
        poly_t = poly_u(np.polynomial.Polynomial([-25.0 / 55.0, 1.0 / 55.0]))
        out[axis] = poly_t.coef[::-1]
    return out


def drift_at(coefs: np.ndarray, temp_c: float) -> np.ndarray:
    """Evaluate (3, 4) cubic coefficients at one temperature (eq. 3.15)."""
    return coefs @ np.array([temp_c ** 3, temp_c ** 2, temp_c, 1.0])


def full_scale(accel_range: int, gyro_range: int) -> tuple[float, float]:
    """The largest reading of each at the ranges: +32767 LSB (g, deg/s)."""
    return INT16_MAX / ACCEL_LSB_PER_G[accel_range], INT16_MAX / GYRO_LSB_PER_DPS[gyro_range]


def range_advice(kind: str, peak: float, configured: int, which: str = "configured") -> tuple[str | None, int | None]:
    """(warning, range) when readings peaking at ``peak`` (g for ``kind`` accel, deg/s for gyro) lie beyond the
    ``configured`` range, where the BMI160 clips them: the warning names the setting that holds them (``replay
    with --set gyro-range=2000``), the range is that setting; (None, None) when they fit. ``which`` names the
    range in the warning (configured, default)."""
    ranges = sorted(ACCEL_LSB_PER_G if kind == "accel" else GYRO_LSB_PER_DPS)
    fs = {r: full_scale(r, 250)[0] if kind == "accel" else full_scale(8, r)[1] for r in ranges}
    unit = "g" if kind == "accel" else "deg/s"
    if peak <= fs[configured]:
        return None, None
    fits = next((r for r in ranges if peak <= fs[r]), None)
    name = f"{kind}-range"
    head = f"{kind} peaks at {peak:,.4g} {unit}, beyond the {which} range {configured} {unit}"
    if fits is None:
        return (f"{head} and the BMI160's largest ({ranges[-1]} {unit}): clipped even with --set "
                f"{name}={ranges[-1]}"), ranges[-1]
    return f"{head}: replay with --set {name}={fits}", fits


@functools.cache
def _lsb_scale6(accel_range: int, gyro_range: int) -> np.ndarray:
    return np.array([1.0 / ACCEL_LSB_PER_G[accel_range]] * 3 + [1.0 / GYRO_LSB_PER_DPS[gyro_range]] * 3)


def registers_to_physical(accel_lsb: np.ndarray | Sequence[int], gyro_lsb: np.ndarray | Sequence[int],
                          accel_range: int, gyro_range: int) -> np.ndarray:
    """The driver's conversion of the data registers: [accel g, gyro deg/s] from int16 LSB at the ranges."""
    lsb6 = np.concatenate((np.asarray(accel_lsb, dtype=float), np.asarray(gyro_lsb, dtype=float)))
    return lsb6 * _lsb_scale6(accel_range, gyro_range)


def _lsb(v: float) -> int:
    """A reading in LSB rounded to the nearest (half to even, as np.rint) and saturated to int16."""
    return INT16_MAX if v > INT16_MAX else INT16_MIN if v < INT16_MIN else round(v)


@dataclass
class Bmi160Reading:
    """One read of the BMI160's data registers: accel and gyro in LSB (int16), temperature, saturation flags."""
    accel_lsb: np.ndarray  # int16[3]
    gyro_lsb: np.ndarray  # int16[3]
    temp_lsb: int  # int16
    accel_saturated: bool = False
    gyro_saturated: bool = False
    #: both, as one int16[6] (accel then gyro)
    lsb6: np.ndarray | None = None


@dataclass
class Bmi160:
    """The Bosch BMI160 model: accelerometer and gyro with their ranges, noise, bias and low-pass at the output data
    rate, read as the chip's int16 registers (0.001 g / 0.1 deg/s on the bus after conversion)."""
    rng: np.random.Generator
    noise: Bmi160Noise = field(default_factory=Bmi160Noise)
    accel_range: int = 8
    gyro_range: int = 250
    accel_cutoff: float = 20.25
    gyro_cutoff: float = 20.8
    rate_hz: float = 100.0
    self_heating_c: float = 6.0
    heating_tau_s: float = 120.0

    def __post_init__(self) -> None:
        n = self.noise
        self.accel_offset = self.rng.normal(0.0, n.accel_offset_g, 3) if n.accel_offset_g else np.zeros(3)
        self.gyro_offset = self.rng.normal(0.0, n.gyro_offset_dps, 3) if n.gyro_offset_dps else np.zeros(3)
        self.accel_drift = random_drift(self.rng, n.accel_drift_g)
        self.gyro_drift = random_drift(self.rng, n.gyro_drift_dps)
        self._drift6 = np.vstack((self.accel_drift, self.gyro_drift))
        self._drifting = bool(np.any(self._drift6))
        self._drift_at_c = float("inf")
        self._drift_now = np.zeros(6)
        # the chain runs on one 6-vector [accel x y z (g), gyro x y z (deg/s)]
        self._offset6 = np.concatenate((self.accel_offset, self.gyro_offset))
        self._sigma6 = np.array([n.accel_white_g] * 3 + [n.gyro_white_dps] * 3)
        self._sigmal = (float(n.accel_white_g), float(n.gyro_white_dps))
        self._noisy = bool(np.any(self._sigma6))
        self._white = NormalRows(self.rng, 6)
        self._lp_key: tuple[float, float, float] | None = None
        #: the compiled chain (:mod:`vimu.firmware_sim.kernels`), or None: the same source uncompiled
        #: (:mod:`vimu.firmware_sim.equations`, ``bmi160_filter``); the chain's state (kernel_state's B_* layout): a
        #: list of floats for the uncompiled chain, an array for the compiled one
        self._k: SimpleNamespace | None = None
        self._st: Any = None
        self.configure(self.accel_range, self.gyro_range, self.accel_cutoff, self.gyro_cutoff, self.rate_hz)
        self._st = self._new_state()
        k = kernels.load()
        if k is not None:
            self.use_kernels(k)

    def use_kernels(self, k: SimpleNamespace) -> None:
        """From now on the compiled chain (kernels.bmi160_read), the state carried over into an array: at
        construction, or mid-run when the kernels were compiled in the background
        (:func:`vimu.firmware_sim.kernels.background`)."""
        if self._k is not None:
            return
        self._st = np.array(self._st, dtype=np.float64)
        self._lsb_out = np.empty(6, dtype=np.int16)
        self._no_noise = np.zeros((1, 6))
        self._k = k

    def _new_state(self) -> list[float]:
        """The chain's state (offsets, drift, ranges, low-pass coefficients, not primed, noise) as a list."""
        st = [0.0] * kernels.BMI_STATE
        st[kernels.B_OFF:kernels.B_OFF + 6] = self._offset6.tolist()
        st[kernels.B_DRIFT:kernels.B_DRIFT + 6] = self._drift_now.tolist()
        st[kernels.B_DRIFTING] = float(self._drifting)
        st[kernels.B_FS:kernels.B_FS + 2] = self._fsl
        st[kernels.B_SENS:kernels.B_SENS + 2] = self._sensl
        st[kernels.B_LPA:kernels.B_LPA + 5] = self._lp_accel
        st[kernels.B_LPG:kernels.B_LPG + 5] = self._lp_gyro
        st[kernels.B_SIGMA:kernels.B_SIGMA + 2] = self._sigmal
        st[kernels.B_NOISY] = float(self._noisy)
        return st

    def configure(self, accel_range: int, gyro_range: int, accel_cutoff: float, gyro_cutoff: float,
                  rate_hz: float) -> None:
        if accel_range not in ACCEL_LSB_PER_G or gyro_range not in GYRO_LSB_PER_DPS:
            raise ValueError(f"BMI160 has no range {accel_range} g / {gyro_range} deg/s")
        self.accel_range, self.gyro_range = accel_range, gyro_range
        self.accel_sens = ACCEL_LSB_PER_G[accel_range]
        self.gyro_sens = GYRO_LSB_PER_DPS[gyro_range]
        self._fs6 = np.array([float(accel_range)] * 3 + [float(gyro_range)] * 3)
        self._sens6 = np.array([self.accel_sens] * 3 + [self.gyro_sens] * 3)
        self._inv_sens6 = 1.0 / self._sens6
        self._fsl = (float(accel_range), float(gyro_range))
        self._sensl = (float(self.accel_sens), float(self.gyro_sens))
        st = self._st
        if st is not None:
            self._st[kernels.B_FS:kernels.B_FS + 2] = self._fsl
            self._st[kernels.B_SENS:kernels.B_SENS + 2] = self._sensl
        key = (accel_cutoff, gyro_cutoff, rate_hz)
        if key != self._lp_key:
            # the 3 dB low-pass of each group (b0, b1, b2, a1, a2: lowpass.design, as Butterworth2 runs it), its state
            # [z1 x6, z2 x6] primed at the next input (steady state, no start-up transient)
            self._lp_accel: tuple[float, float, float, float, float] = design(accel_cutoff, rate_hz)
            self._lp_gyro: tuple[float, float, float, float, float] = design(gyro_cutoff, rate_hz)
            self._lp_key = key
            if st is not None:
                self._st[kernels.B_LPA:kernels.B_LPA + 5] = self._lp_accel
                self._st[kernels.B_LPG:kernels.B_LPG + 5] = self._lp_gyro
                self._st[kernels.B_PRIMED] = 0.0
            #: how far the gyro's output lags its input at low frequency
            self.gyro_delay_s = group_delay_s(gyro_cutoff, rate_hz)
        self.accel_cutoff, self.gyro_cutoff, self.rate_hz = accel_cutoff, gyro_cutoff, rate_hz

    # --- the chain -------------------------------------------------------------------------------------------
    def die_temperature(self, truth: Truth) -> float:
        return truth.ambient_c + self.self_heating_c * (1.0 - math.exp(-truth.t / self.heating_tau_s))

    def read(self, truth: Truth) -> Bmi160Reading:
        if self._k is not None:
            lsb6 = np.empty(6, dtype=np.int16)
            flags, die_c = self._read_compiled(truth, lsb6, np.empty(6))
            return Bmi160Reading(lsb6[:3], lsb6[3:], self._temp_lsb(die_c), bool(flags & 1), bool(flags & 2), lsb6)
        y0, y1, y2, y3, y4, y5, a_sat, g_sat, die_c = self._filtered(truth)
        if self._noisy:
            n0, n1, n2, n3, n4, n5 = self._white.next()
            sa, sg = self._sigmal
            y0, y1, y2, y3, y4, y5 = y0 + n0 * sa, y1 + n1 * sa, y2 + n2 * sa, y3 + n3 * sg, y4 + n4 * sg, y5 + n5 * sg
        sa, sg = self._sensl
        lsb6 = np.array([_lsb(y0 * sa), _lsb(y1 * sa), _lsb(y2 * sa), _lsb(y3 * sg), _lsb(y4 * sg), _lsb(y5 * sg)],
                        dtype=np.int16)
        return Bmi160Reading(lsb6[:3], lsb6[3:], self._temp_lsb(die_c), a_sat, g_sat, lsb6)

    @staticmethod
    def _temp_lsb(die_c: float) -> int:
        return int(min(max(round((die_c - TEMP_ZERO_C) * TEMP_LSB_PER_K), INT16_MIN), INT16_MAX))

    def read_physical(self, truth: Truth) -> tuple[np.ndarray, float, bool]:
        """One read as the driver hands it on: ([accel g, gyro deg/s], the temperature in degC, saturated):
        :meth:`read`, :meth:`physical` and :meth:`temperature_c` in one (the read task's path)."""
        if self._k is not None:
            phys6 = np.empty(6)
            flags, die_c = self._read_compiled(truth, self._lsb_out, phys6)
            return phys6, TEMP_ZERO_C + self._temp_lsb(die_c) / TEMP_LSB_PER_K, bool(flags)
        reading = self.read(truth)
        return (self.physical(reading), self.temperature_c(reading),
                reading.accel_saturated or reading.gyro_saturated)

    def _read_compiled(self, truth: Truth, lsb6: np.ndarray, phys6: np.ndarray) -> tuple[int, float]:
        """The chain of :meth:`read` compiled (kernels.bmi160_read, bit-identical): (saturation flags, die degC)."""
        die_c = self.die_temperature(truth)
        if self._drifting:
            self._drift_update(die_c)
        noise, k = self._white.take() if self._noisy else (self._no_noise, 0)
        assert self._k is not None
        flags = self._k.bmi160_read(self._st, kernels.as_f64(truth.specific_force), kernels.as_f64(truth.omega),
                                    noise, k, lsb6, phys6)
        return flags, die_c

    def _drift_update(self, die_c: float) -> None:
        """The offsets' temperature drift at ``die_c`` (re-evaluated every 5 mK: the die warms slowly)."""
        if abs(die_c - self._drift_at_c) > 0.005:
            self._drift_now = self._drift6 @ np.array([die_c ** 3, die_c ** 2, die_c, 1.0])
            self._drift_at_c = die_c
            self._st[kernels.B_DRIFT:kernels.B_DRIFT + 6] = self._drift_now.tolist()

    def track(self, truth: Truth) -> None:
        """A sample the chip takes at its output data rate that no one reads: its low-pass runs on it (offset,
        drift and saturation before it, as in :meth:`read`); the data registers are overwritten by the next. After a
        cycle that overran, the firmware reads only the latest sample, filtered over the ones in between."""
        if self._k is not None:
            if self._drifting:
                self._drift_update(self.die_temperature(truth))
            self._k.bmi160_filter(self._st, kernels.as_f64(truth.specific_force), kernels.as_f64(truth.omega))
            return
        self._filtered(truth)

    def _filtered(self, truth: Truth) -> tuple[float, float, float, float, float, float, bool, bool, float]:
        """The chain up to the low-pass's output (one sample at the output data rate): offset, drift, saturation,
        the low-pass (:func:`vimu.firmware_sim.equations.bmi160_filter`, uncompiled on the state list); and the
        saturation flags and the die temperature."""
        die_c = self.die_temperature(truth)
        if self._drifting:
            self._drift_update(die_c)
        y0, y1, y2, y3, y4, y5, flags = equations.F64.bmi160_filter(self._st, truth.specific_force.tolist(),
                                                                    truth.omega.tolist())
        return y0, y1, y2, y3, y4, y5, bool(flags & 1), bool(flags & 2), die_c

    # --- register values to physical units (what the firmware does after the SPI read) ------------------------
    def physical(self, reading: Bmi160Reading) -> np.ndarray:
        """[accel (g), gyro (deg/s)] as one 6-vector."""
        lsb6 = reading.lsb6 if reading.lsb6 is not None else np.concatenate((reading.accel_lsb, reading.gyro_lsb))
        return lsb6 * self._inv_sens6

    def accel_g(self, reading: Bmi160Reading) -> np.ndarray:
        return reading.accel_lsb.astype(float) / self.accel_sens

    def gyro_dps(self, reading: Bmi160Reading) -> np.ndarray:
        return reading.gyro_lsb.astype(float) / self.gyro_sens

    @staticmethod
    def temperature_c(reading: Bmi160Reading) -> float:
        return TEMP_ZERO_C + reading.temp_lsb / TEMP_LSB_PER_K
