"""Bosch BMI160 6-axis IMU, as the board reads it.

Signal chain per axis, each sample:

    truth -> + constant offset + temperature drift of the offset (a cubic per axis) -> saturate at the range's full scale -> 3 dB low-pass (configured cut-off, run at
    the board's sampling rate) -> + white noise -> quantise to the range's LSB -> int16

The white-noise figures are those of the output (after the low-pass), per sample.

Sensitivities from the datasheet: accel 16384/8192/4096/2048 LSB/g for +-2/4/8/16 g, gyro 262.4/131.2/65.6/32.8/16.4
LSB/(deg/s) for +-125/250/500/1000/2000 deg/s. Temperature: 0x8000 LSB = 23 degC, 1/512 K per LSB, a die that warms
by ``self_heating_c`` above ambient with a time constant ``heating_tau_s``.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from firmware_sim.samples import Truth
from firmware_sim.sensors.lowpass import Butterworth2, group_delay_s
from firmware_sim.units import G0, RAD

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
    def none(cls) -> "Bmi160Noise":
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


@functools.lru_cache(maxsize=None)
def _lsb_scale6(accel_range: int, gyro_range: int) -> np.ndarray:
    return np.array([1.0 / ACCEL_LSB_PER_G[accel_range]] * 3 + [1.0 / GYRO_LSB_PER_DPS[gyro_range]] * 3)


def registers_to_physical(accel_lsb: np.ndarray | Sequence[int], gyro_lsb: np.ndarray | Sequence[int],
                          accel_range: int, gyro_range: int) -> np.ndarray:
    """The driver's conversion of the data registers: [accel g, gyro deg/s] from int16 LSB at the ranges."""
    lsb6 = np.concatenate((np.asarray(accel_lsb, dtype=float), np.asarray(gyro_lsb, dtype=float)))
    return lsb6 * _lsb_scale6(accel_range, gyro_range)


@dataclass
class Bmi160Reading:
    accel_lsb: np.ndarray  # int16[3]
    gyro_lsb: np.ndarray  # int16[3]
    temp_lsb: int  # int16
    accel_saturated: bool = False
    gyro_saturated: bool = False
    #: both, as one int16[6] (accel then gyro)
    lsb6: np.ndarray | None = None


@dataclass
class Bmi160:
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
        self._drift_nowl = [0.0] * 6
        # the chain runs on one 6-vector [accel x y z (g), gyro x y z (deg/s)]
        self._offset6 = np.concatenate((self.accel_offset, self.gyro_offset))
        self._offset6l = self._offset6.tolist()
        self._sigma6 = np.array([n.accel_white_g] * 3 + [n.gyro_white_dps] * 3)
        self._sigma6l = self._sigma6.tolist()
        self._noisy = bool(np.any(self._sigma6))
        self._lp = Butterworth2([self.accel_cutoff] * 3 + [self.gyro_cutoff] * 3, self.rate_hz, n=6)
        self._lp_key: tuple[float, float, float] | None = None
        self.configure(self.accel_range, self.gyro_range, self.accel_cutoff, self.gyro_cutoff, self.rate_hz)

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
        self._sens6l = self._sens6.tolist()
        key = (accel_cutoff, gyro_cutoff, rate_hz)
        if key != self._lp_key:
            self._lp.design([accel_cutoff] * 3 + [gyro_cutoff] * 3, rate_hz)
            self._lp_key = key
            #: how far the gyro's output lags its input at low frequency
            self.gyro_delay_s = group_delay_s(gyro_cutoff, rate_hz)
        self.accel_cutoff, self.gyro_cutoff, self.rate_hz = accel_cutoff, gyro_cutoff, rate_hz

    # --- the chain -------------------------------------------------------------------------------------------
    def die_temperature(self, truth: Truth) -> float:
        return truth.ambient_c + self.self_heating_c * (1.0 - math.exp(-truth.t / self.heating_tau_s))

    def read(self, truth: Truth) -> Bmi160Reading:
        # on plain floats, channel by channel: the same operations in the same order as on a 6-vector (bit-identical
        # to the vectorised chain), without numpy's call overhead on six elements
        c = 1.0 / G0
        fx, fy, fz = truth.specific_force.tolist()
        p, q, r = truth.omega.tolist()
        ox, oy, oz, op, oq, orr = self._offset6l
        x = [fx * c + ox, fy * c + oy, fz * c + oz, p * RAD + op, q * RAD + oq, r * RAD + orr]
        die_c = self.die_temperature(truth)
        if self._drifting:
            if abs(die_c - self._drift_at_c) > 0.005:  # the die warms slowly: re-evaluate every 5 mK
                self._drift_now = self._drift6 @ np.array([die_c ** 3, die_c ** 2, die_c, 1.0])
                self._drift_nowl = self._drift_now.tolist()
                self._drift_at_c = die_c
            x = [v + d for v, d in zip(x, self._drift_nowl)]
        fa, fg = self._fsl
        a_sat = not (-fa <= x[0] <= fa and -fa <= x[1] <= fa and -fa <= x[2] <= fa)
        g_sat = not (-fg <= x[3] <= fg and -fg <= x[4] <= fg and -fg <= x[5] <= fg)
        if a_sat or g_sat:  # saturated at the range's full scale
            x = [min(max(v, -f), f) for v, f in zip(x, (fa, fa, fa, fg, fg, fg))]
        y = self._lp.step(x)
        if self._noisy:
            y = [v + n * s for v, n, s in zip(y, self.rng.standard_normal(6).tolist(), self._sigma6l)]
        lsb = []
        for v, sens in zip(y, self._sens6l):
            v *= sens
            lsb.append(INT16_MAX if v > INT16_MAX else INT16_MIN if v < INT16_MIN else round(v))
        lsb6 = np.array(lsb, dtype=np.int16)
        t_lsb = int(min(max(round((die_c - TEMP_ZERO_C) * TEMP_LSB_PER_K), INT16_MIN), INT16_MAX))
        return Bmi160Reading(lsb6[:3], lsb6[3:], t_lsb, a_sat, g_sat, lsb6)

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
