"""Magnetometer calibration: the board turned by hand in all directions, nearly at rest, for about a minute.

The attitude is a smooth seeded random rotation that reaches every orientation, so that the magnetometer sees the
Earth field from all directions (the sphere a hard-iron fit needs):

* roll ``phi = pi sin(a_r(t))``: sweeps -180..+180 deg back and forth (through the inverted board);
* pitch ``theta = theta_max sin(a_p(t))`` with ``theta_max = 80 deg``: never at the +-90 deg singularity;
* yaw ``psi = psi_0 + 2 pi n t / T + A sin(w t + c)``, ``n`` = 1.2-1.6 turns: every heading 0..360 deg;

with phase-modulated arguments ``a(t) = w t + c + m (sin(w_m t + c_m) - sin(c_m))`` (random frequencies,
phases and depths, ``a`` strictly increasing, the board level at ``t = 0``). The Euler angle rates are analytic;
the body rates follow from the inverse of eq. 2.2. The hand moves the board by a few centimetres
(``x = sum a_k sin(w_k t + c_k)`` per NED axis, 2-5 cm at 0.15-0.5 Hz: accelerations below about 0.05 g), with
analytic velocity and acceleration, and the specific force is ``R(Theta) (a - g)``.

Tabulated at 1 kHz and interpolated linearly by ``sample(t)``; roll and yaw are wrapped to [-pi, pi). The motion
goes on past ``duration`` with the same functions (the yaw keeps turning at the same mean rate).
"""
from __future__ import annotations

import math
from functools import cached_property

import numpy as np

from vimu.firmware_sim.kinematics import body_rates_v, specific_force_v
from vimu.firmware_sim.samples import Truth
from vimu.firmware_sim.scenarios.base import ChunkedTruth, Scenario, TruthTable
from vimu.firmware_sim.units import DEG

#: tabulated this many samples at a time (5 s at 1 kHz)
PIECE_SAMPLES = 5000


class Magcal(Scenario):
    """The hand-turned board; every function of time is analytic, so it goes on for ever (tabulated 5 s at a time,
    :class:`ChunkedTruth`). ``t_grid``, ``accel_ned``, ``euler_unwrapped`` and ``table`` hold the first
    ``duration`` seconds."""

    name = "magcal"
    duration: float

    def __init__(self, seed: int = 0, duration: float = 60.0, dt: float = 0.001, pitch_max_deg: float = 80.0,
                 ambient_c: float = 25.0) -> None:
        super().__init__(seed)
        if not (duration > 0 and dt > 0 and 0 < pitch_max_deg < 89.0):
            raise ValueError("duration > 0, dt > 0 and 0 < pitch_max_deg < 89 are required")
        self.duration = float(duration)
        self.dt = float(dt)
        self.ambient_c = float(ambient_c)
        rng = np.random.default_rng(seed)
        two_pi = 2.0 * math.pi
        # four to five and a half roll and pitch cycles a minute: the full ranges are covered within ~20 s
        w_roll = two_pi * rng.uniform(1 / 15, 1 / 11)
        w_pitch = two_pi * rng.uniform(1 / 16, 1 / 11)
        self._roll_phase = _Phase(rng, w_roll, float(rng.choice([0.0, math.pi])))
        self._pitch_phase = _Phase(rng, w_pitch, float(rng.choice([0.0, math.pi])))
        self._th_max = pitch_max_deg * DEG
        turns = rng.uniform(1.2, 1.6) * math.copysign(1.0, rng.random() - 0.5)
        self._yaw_rate = two_pi * turns / self.duration
        self._wy, self._cy, self._ay = two_pi * rng.uniform(0.05, 0.15), rng.uniform(0, two_pi), rng.uniform(0.1, 0.3)
        self._psi0 = rng.uniform(-math.pi, math.pi)
        # the hand: a few centimetres of smooth translation per NED axis, (amplitude, rad/s, phase) per term
        self._hand = [[(rng.uniform(0.01, 0.025), two_pi * rng.uniform(0.15, 0.5), rng.uniform(0, two_pi))
                       for _ in range(2)] for _axis in range(3)]
        self._n = int(math.ceil(self.duration / self.dt - 1e-9))  # samples in the first duration
        self._chunks = ChunkedTruth(self._chunk, keep=4)

    def _tabulate(self, first: int, samples: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, TruthTable]:
        """Samples ``first .. first + samples`` of the grid (the table's time 0 at ``first``)."""
        t = (first + np.arange(samples + 1)) * self.dt
        a_r, a_r_dot = self._roll_phase(t)
        a_p, a_p_dot = self._pitch_phase(t)
        phi, phi_dot = math.pi * np.sin(a_r), math.pi * np.cos(a_r) * a_r_dot
        theta, theta_dot = self._th_max * np.sin(a_p), self._th_max * np.cos(a_p) * a_p_dot
        wy, cy, ay = self._wy, self._cy, self._ay
        psi = self._psi0 + self._yaw_rate * t + ay * np.sin(wy * t + cy)
        psi_dot = self._yaw_rate + ay * wy * np.cos(wy * t + cy)
        vel = np.zeros((len(t), 3))
        acc = np.zeros((len(t), 3))
        for axis, terms in enumerate(self._hand):
            for amp, w, c in terms:
                vel[:, axis] += amp * w * np.cos(w * t + c)
                acc[:, axis] -= amp * w * w * np.sin(w * t + c)
        omega = body_rates_v(phi, theta, phi_dot, theta_dot, psi_dot)
        f = specific_force_v(phi, theta, psi, acc)
        table = TruthTable(self.dt, np.column_stack((phi, theta, psi, omega, f, vel)), self.ambient_c, wrap=(0, 2))
        return t, np.column_stack((phi, theta, psi)), acc, table

    def _chunk(self, k: int) -> tuple[TruthTable, float]:
        """Piece ``k``: ``PIECE_SAMPLES`` samples (5 s), a few milliseconds of numpy."""
        return self._tabulate(k * PIECE_SAMPLES, PIECE_SAMPLES)[3], PIECE_SAMPLES * self.dt

    @cached_property
    def _first(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, TruthTable]:
        return self._tabulate(0, self._n)

    @property
    def t_grid(self) -> np.ndarray:
        return self._first[0]

    @property
    def euler_unwrapped(self) -> np.ndarray:
        return self._first[1]

    @property
    def accel_ned(self) -> np.ndarray:
        return self._first[2]

    @property
    def table(self) -> TruthTable:
        return self._first[3]

    def joins(self, until: float) -> list[float]:
        """Where the first ``duration`` ends and the motion goes on (the same functions of time: no join at all)."""
        return [k * self.duration for k in range(1, int(until / self.duration) + 1)]

    def sample(self, t: float) -> Truth:
        return self._chunks.truth(t)


class _Phase:
    """A strictly increasing phase ``w t + c + m (sin(w_m t + c_m) - sin(c_m))`` and its rate (``m w_m < w / 2``),
    seeded."""

    def __init__(self, rng: np.random.Generator, w: float, c: float) -> None:
        self.w, self.c = w, c
        self.w_m = w * rng.uniform(0.3, 0.7)
        self.c_m = rng.uniform(0, 2.0 * math.pi)
        self.m = rng.uniform(0.2, 0.5) * w / self.w_m  # m w_m <= w / 2

    def __call__(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        w, c, w_m, c_m, m = self.w, self.c, self.w_m, self.c_m, self.m
        return (w * t + c + m * (np.sin(w_m * t + c_m) - math.sin(c_m)),
                w + m * w_m * np.cos(w_m * t + c_m))
