r"""Complementary filter, eq. 3.5 of the thesis:

    x_hat(n) = alpha [x_hat(n-1) + T x_g_dot(n)] + (1 - alpha) x_a(n)

with the gyro Euler rates from eq. 2.2 (eqs. 2.11-2.13, corrected: the thesis' 2.12 and 2.13 carry typos)

    phi_dot   = p + q sin(phi) tan(theta) + r cos(phi) tan(theta)          (2.11)
    theta_dot = q cos(phi) - r sin(phi)                                    (2.12, corrected: sin(phi), not sin(theta))
    psi_dot   = q sin(phi) sec(theta) + r cos(phi) sec(theta)              (2.13, corrected: no p term)

and the accelerometer angles from the specific force at rest, f = g0 [sin(theta), -cos(theta) sin(phi),
-cos(theta) cos(phi)] (FRD, level reads az = -1 g), eqs. 2.14-2.15 with the signs of that convention:

    phi_a   = atan2(-a_y, -a_z)                                            (2.14)
    theta_a = atan2(a_x, -(a_y sin(phi) + a_z cos(phi)))                   (2.15)

Yaw has no accelerometer reference (eq. 2.16 needs a magnetometer): it is the gyro integral, wrapped to
[-180, 180). The filter starts from the accelerometer angles of its first sample.
"""
from __future__ import annotations

import math

from firmware_sim.filters.base import Attitude, Filter, ImuSample
from firmware_sim.units import DEG, RAD, wrap_deg


def accel_angles(ax: float, ay: float, az: float) -> tuple[float, float]:
    """Roll and pitch (rad) from the specific force, eqs. 2.14-2.15."""
    phi = math.atan2(-ay, -az)
    theta = math.atan2(ax, -(ay * math.sin(phi) + az * math.cos(phi)))
    return phi, theta


class ComplementaryFilter(Filter):
    name = "cf"
    code = 0

    def __init__(self, alpha: float = 0.98) -> None:
        if not 0.0 <= alpha <= 1.0:
            raise ValueError("alpha must be in [0, 1]")
        self.alpha = alpha
        self.reset()

    def reset(self, attitude: Attitude | None = None) -> None:
        if attitude is None:
            self._x: tuple[float, float, float] | None = None
        else:
            self._x = (attitude.roll * DEG, attitude.pitch * DEG, attitude.yaw * DEG)

    def step(self, sample: ImuSample, dt: float) -> Attitude:
        ax, ay, az = (float(v) for v in sample.accel_g)
        p, q, r = (float(v) * DEG for v in sample.gyro_dps)
        phi_a, theta_a = accel_angles(ax, ay, az)
        if self._x is None:
            self._x = (phi_a, theta_a, 0.0)
            return self._output()
        phi, theta, psi = self._x
        sf, cf = math.sin(phi), math.cos(phi)
        ct = math.cos(theta)
        if abs(ct) < 1e-6:
            ct = math.copysign(1e-6, ct)
        tt = math.sin(theta) / ct
        phi_dot = p + q * sf * tt + r * cf * tt
        theta_dot = q * cf - r * sf
        psi_dot = (q * sf + r * cf) / ct
        a = self.alpha
        # eq. 3.5 written as prediction + (1 - alpha) x innovation, the innovation taken the short way round, so
        # that a roll through +-180 deg (the board upside down) blends across the wrap instead of through 0
        phi = phi + dt * phi_dot
        phi = math.remainder(phi + (1 - a) * math.remainder(phi_a - phi, 2 * math.pi), 2 * math.pi)
        theta = a * (theta + dt * theta_dot) + (1 - a) * theta_a
        psi = psi + dt * psi_dot
        if abs(theta) > math.pi / 2:  # through the vertical: the same attitude as (phi + pi, pi - theta, psi + pi)
            phi = math.remainder(phi + math.pi, 2 * math.pi)
            theta = math.copysign(math.pi, theta) - theta
            psi = psi + math.pi
        self._x = (phi, theta, math.remainder(psi, 2 * math.pi))
        return self._output()

    def advance(self, sample: ImuSample, dt: float) -> None:
        """The step without its output (as an EKF's backup)."""
        self.step(sample, dt)

    def set_yaw(self, yaw_deg: float) -> None:
        if self._x is not None:
            self._x = (self._x[0], self._x[1], yaw_deg * DEG)

    def output(self) -> Attitude:
        return self._output()

    def _output(self) -> Attitude:
        assert self._x is not None
        phi, theta, psi = self._x
        return Attitude(wrap_deg(phi * RAD), theta * RAD, wrap_deg(psi * RAD), valid=True)
