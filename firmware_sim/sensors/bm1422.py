"""ROHM BM1422AGMV 3-axis magnetometer (the Magneto 7 click soldered on the board's I2C pins, thesis 3.4, 3.8).

    m_body = S (R(Theta) m_ned) + h + white noise  -> quantise to 0.042 uT/LSB -> saturate at +-1200 uT (int16)

``h`` is the hard-iron offset (the thesis measured a sphere centred near [-60, -40, -60] uT), ``S`` the soft-iron
matrix (identity: the part resists soft iron), ``m_ned`` the Earth field.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np

from vimu.firmware_sim import equations, kernels
from vimu.firmware_sim.samples import Truth
from vimu.firmware_sim.sensors.noise import NormalRows

UT_PER_LSB = 0.042
FULL_SCALE_UT = 1200.0
#: Earth field at Bologna (WMM, 2021): 47.0 uT, inclination 59.5 deg, declination 3.5 deg east; NED, uT
BOLOGNA_FIELD_NED = (23.8, 1.5, 40.5)


@dataclass
class Bm1422:
    """The BM1422 magnetometer model: the earth's field in body axes with hard and soft iron, white noise and windows
    of extra field (a magnet, a motor)."""
    rng: np.random.Generator
    field_ned: np.ndarray = field(default_factory=lambda: np.array(BOLOGNA_FIELD_NED))
    hard_iron: np.ndarray = field(default_factory=lambda: np.zeros(3))
    soft_iron: np.ndarray = field(default_factory=lambda: np.eye(3))
    white_ut: float = 0.3
    #: (start, end, field in uT, body) windows of scenario time with an extra field (a magnet, a motor)
    disturbances: tuple[tuple[float, float, tuple[float, float, float]], ...] = ()

    def __post_init__(self) -> None:
        self.field_ned = np.asarray(self.field_ned, dtype=float)
        self.hard_iron = np.asarray(self.hard_iron, dtype=float)
        self.soft_iron = np.asarray(self.soft_iron, dtype=float)
        self._identity = bool(np.array_equal(self.soft_iron, np.eye(3)))
        self._white = NormalRows(self.rng, 3)
        #: the compiled read (:mod:`vimu.firmware_sim.kernels`, bit-identical), with an identity soft iron only
        self._k = kernels.load() if self._identity else None
        self._no_noise = np.zeros((1, 3))

    def use_kernels(self, k: SimpleNamespace) -> None:
        """From now on the compiled read (with an identity soft iron; its only state is the noise stream, shared):
        when the kernels were compiled in the background (:func:`vimu.firmware_sim.kernels.background`)."""
        if self._identity:
            self._k = k

    def read_lsb(self, truth: Truth) -> np.ndarray:
        return np.rint(self._read_ut(truth) / UT_PER_LSB).astype(np.int16)

    def _read_ut(self, truth: Truth) -> np.ndarray:
        return np.array(self._read_ut3(truth))

    def _read_ut3(self, truth: Truth) -> list[float]:
        """The field in uT before the quantisation, on floats (the per-cycle path: no numpy call on three
        elements but the draw; the same operations in the same order as on a 3-vector)."""
        phi, theta, psi = truth.euler.tolist()
        fn, fe, fd = self.field_ned.tolist()
        m0, m1, m2, *_ = equations.F64.mag_model(phi, theta, psi, fn, fe, fd)  # R(Theta) m, eq. 2.3
        if not self._identity:
            m0, m1, m2 = (self.soft_iron @ np.array([m0, m1, m2])).tolist()
        h0, h1, h2 = self.hard_iron.tolist()
        m0, m1, m2 = m0 + h0, m1 + h1, m2 + h2
        for a, b, extra in self.disturbances:
            if a <= truth.t < b:
                e0, e1, e2 = (float(e) for e in extra)
                m0, m1, m2 = m0 + e0, m1 + e1, m2 + e2
        if self.white_ut:
            w = self.white_ut
            n0, n1, n2 = self._white.next()
            m0, m1, m2 = m0 + n0 * w, m1 + n1 * w, m2 + n2 * w
        fs = FULL_SCALE_UT
        return [-fs if m0 < -fs else fs if m0 > fs else m0, -fs if m1 < -fs else fs if m1 > fs else m1,
                -fs if m2 < -fs else fs if m2 > fs else m2]

    def read(self, truth: Truth) -> np.ndarray:
        """The body-frame field in uT as the firmware converts the registers (int16 LSB x 0.042 uT)."""
        k = self._k
        if k is not None:
            out = np.empty(3)
            offset = self.hard_iron
            for a, b, extra in self.disturbances:
                if a <= truth.t < b:
                    offset = offset + np.asarray(extra, dtype=float)
            noise, row = self._white.take() if self.white_ut else (self._no_noise, 0)
            k.bm1422_read(kernels.as_f64(truth.euler), kernels.as_f64(self.field_ned), kernels.as_f64(offset), noise,
                          row, float(self.white_ut), FULL_SCALE_UT, UT_PER_LSB, out)
            return out
        c = 1.0 / UT_PER_LSB
        m0, m1, m2 = self._read_ut3(truth)
        return np.array([round(m0 * c) * UT_PER_LSB, round(m1 * c) * UT_PER_LSB, round(m2 * c) * UT_PER_LSB])
