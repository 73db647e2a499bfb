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
from typing import Any

import numpy as np

from vimu.firmware_sim.filters.arith import F64, TWO_PI, Arith, arith
from vimu.firmware_sim.filters.base import Attitude, Filter, ImuSample, Work
from vimu.firmware_sim.units import DEG, RAD, wrap_deg


def accel_angles(ax: Any, ay: Any, az: Any, *, o: Arith = F64) -> tuple[Any, Any]:
    """Roll and pitch (rad) from the specific force, eqs. 2.14-2.15 (in the precision of ``o``)."""
    phi = o.atan2(-ay, -az)
    # the denominator is |(ay, az)| >= 0; rounding can leave it -0.0 or a hair below 0 (no specific force across x:
    # free fall, or exactly on the x axis), and atan2 would then say +-180 deg instead of 0 or +-90
    den = -(ay * o.sin(phi) + az * o.cos(phi))
    if den <= 0.0:
        den = o.zero
    theta = o.atan2(ax, den)
    return phi, theta


class ComplementaryFilter(Filter):
    """The thesis' complementary filter (eqs. 2.11-2.15 above): the gyro's Euler rates integrated, pulled towards the
    accelerometer's roll and pitch with weight ``1 - alpha`` each step."""
    name = "cf"
    code = 0

    def __init__(self, alpha: float = 0.98, dtype: Any = np.float64) -> None:
        if not 0.0 <= alpha <= 1.0:
            raise ValueError("alpha must be in [0, 1]")
        self.alpha = alpha
        self._o = arith(dtype)
        self.dtype = self._o.dtype
        self._predicted = False
        self.reset()

    def reset(self, attitude: Attitude | None = None) -> None:
        o = self._o
        if attitude is None:
            self._x: tuple[Any, Any, Any] | None = None
        else:
            self._x = (o.f(attitude.roll * DEG), o.f(attitude.pitch * DEG), o.f(attitude.yaw * DEG))

    def step(self, sample: ImuSample, dt: float) -> Attitude:
        self.advance(sample, dt)
        return self._output()

    def advance(self, sample: ImuSample, dt: float) -> None:
        """The step without its output (as an EKF's backup)."""
        o = self._o
        ax, ay, az = o.vec(sample.accel_g)
        gx, gy, gz = o.vec(sample.gyro_dps)
        p, q, r = gx * DEG, gy * DEG, gz * DEG
        phi_a, theta_a = accel_angles(ax, ay, az, o=o)
        if self._x is None:
            self._x = (phi_a, theta_a, o.zero)
            self._predicted = False
            return
        self._predicted = True
        dt = o.f(dt)
        phi, theta, psi = self._x
        sf, cf = o.sin(phi), o.cos(phi)
        ct = o.cos(theta)
        if abs(ct) < 1e-6:
            ct = o.copysign(1e-6, ct)
        tt = o.sin(theta) / ct
        phi_dot = p + q * sf * tt + r * cf * tt
        theta_dot = q * cf - r * sf
        psi_dot = (q * sf + r * cf) / ct
        a = self.alpha
        # eq. 3.5 written as prediction + (1 - alpha) x innovation, the innovation taken the short way round, so
        # that a roll through +-180 deg (the board upside down) blends across the wrap instead of through 0
        phi = phi + dt * phi_dot
        phi = o.remainder(phi + (1 - a) * o.remainder(phi_a - phi, TWO_PI), TWO_PI)
        theta = a * (theta + dt * theta_dot) + (1 - a) * theta_a
        psi = psi + dt * psi_dot
        if abs(theta) > math.pi / 2:  # through the vertical: the same attitude as (phi + pi, pi - theta, psi + pi)
            phi = o.remainder(phi + math.pi, TWO_PI)
            theta = o.copysign(math.pi, theta) - theta
            psi = psi + math.pi
        self._x = (phi, theta, o.remainder(psi, TWO_PI))

    def set_yaw(self, yaw_deg: float) -> None:
        if self._x is not None:
            self._x = (self._x[0], self._x[1], self._o.f(yaw_deg * DEG))

    def output(self) -> Attitude:
        return self._output()

    def work(self) -> Work:
        """Roll, pitch, yaw (n = 3); no measurement update (the accelerometer angles are blended, eq. 3.5)."""
        return Work(self.name, 3, self._predicted, precision=self._o.name)

    def _output(self) -> Attitude:
        assert self._x is not None
        phi, theta, psi = self._x
        return Attitude(wrap_deg(float(phi * RAD)), float(theta * RAD), wrap_deg(float(psi * RAD)), valid=True)
