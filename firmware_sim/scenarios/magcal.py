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

Tabulated at 1 kHz and interpolated linearly by ``sample(t)``; roll and yaw are wrapped to [-pi, pi).
"""
from __future__ import annotations

import math

import numpy as np

from firmware_sim.scenarios.base import Scenario, Truth
from firmware_sim.kinematics import body_rates_v, specific_force_v
from firmware_sim.scenarios.base import TruthTable
from firmware_sim.units import DEG


class Magcal(Scenario):
    name = "magcal"
    duration: float

    def __init__(self, seed: int = 0, duration: float = 60.0, dt: float = 0.001, pitch_max_deg: float = 80.0,
                 ambient_c: float = 25.0) -> None:
        super().__init__(seed)
        if duration <= 0 or dt <= 0 or not 0 < pitch_max_deg < 89.0:
            raise ValueError("duration > 0, dt > 0 and 0 < pitch_max_deg < 89 are required")
        self.duration = float(duration)
        self.dt = float(dt)
        rng = np.random.default_rng(seed)
        n = int(math.ceil(self.duration / self.dt - 1e-9)) + 1
        t = np.arange(n) * self.dt
        two_pi = 2.0 * math.pi
        # four to five and a half roll and pitch cycles a minute: the full ranges are covered within ~20 s
        w_roll = two_pi * rng.uniform(1 / 15, 1 / 11)
        w_pitch = two_pi * rng.uniform(1 / 16, 1 / 11)
        a_r, a_r_dot = _phase(rng, t, w_roll, rng.choice([0.0, math.pi]))
        a_p, a_p_dot = _phase(rng, t, w_pitch, rng.choice([0.0, math.pi]))
        phi, phi_dot = math.pi * np.sin(a_r), math.pi * np.cos(a_r) * a_r_dot
        th_max = pitch_max_deg * DEG
        theta, theta_dot = th_max * np.sin(a_p), th_max * np.cos(a_p) * a_p_dot
        turns = rng.uniform(1.2, 1.6) * math.copysign(1.0, rng.random() - 0.5)
        yaw_rate = two_pi * turns / self.duration
        wy, cy, ay = two_pi * rng.uniform(0.05, 0.15), rng.uniform(0, two_pi), rng.uniform(0.1, 0.3)
        psi = rng.uniform(-math.pi, math.pi) + yaw_rate * t + ay * np.sin(wy * t + cy)
        psi_dot = yaw_rate + ay * wy * np.cos(wy * t + cy)
        # the hand: a few centimetres of smooth translation per NED axis
        vel = np.zeros((n, 3))
        acc = np.zeros((n, 3))
        for axis in range(3):
            for _ in range(2):
                amp, w, c = rng.uniform(0.01, 0.025), two_pi * rng.uniform(0.15, 0.5), rng.uniform(0, two_pi)
                vel[:, axis] += amp * w * np.cos(w * t + c)
                acc[:, axis] -= amp * w * w * np.sin(w * t + c)
        omega = body_rates_v(phi, theta, phi_dot, theta_dot, psi_dot)
        f = specific_force_v(phi, theta, psi, acc)
        self.t_grid = t
        self.accel_ned = acc
        self.euler_unwrapped = np.column_stack((phi, theta, psi))
        self.table = TruthTable(self.dt, np.column_stack((phi, theta, psi, omega, f, vel)), ambient_c, wrap=(0, 2))

    def sample(self, t: float) -> Truth:
        return self.table.truth(t)


def _phase(rng: np.random.Generator, t: np.ndarray, w: float, c: float) -> tuple[np.ndarray, np.ndarray]:
    """A strictly increasing phase ``w t + c + m (sin(w_m t + c_m) - sin(c_m))`` and its rate (``m w_m < w / 2``)."""
    w_m = w * rng.uniform(0.3, 0.7)
    c_m = rng.uniform(0, 2.0 * math.pi)
    m = rng.uniform(0.2, 0.5) * w / w_m  # m w_m <= w / 2
    return (w * t + c + m * (np.sin(w_m * t + c_m) - math.sin(c_m)),
            w + m * w_m * np.cos(w_m * t + c_m))
