"""The motion of the HIL rig as its frames tell it: the IMU node in HIL mode (``vimu run --hil``) sits on the rig's
shaft, and its sensor models are driven by the motion the rig publishes on the bus (``RIG_State``: the shaft angle
from the step count, the mean rate over the last period), as the lab's mechanical coupling drove the real chips
(thesis 4.2.4, 4.3.4).

The node's CAN task takes a frame at the end of a cycle, so the read task of the next cycle samples the motion up
to a period after the rig's report. The rig reports the shaft angle ``phi_k`` and the mean rate over its last period
``T`` (``r_k``, the steps in it); two reports give the acceleration ``alpha = (r_k - r_{k-1}) / T`` and the rate at
the report ``w_k = r_k + alpha T / 2``, and the motion is carried forward from there at constant acceleration:

    phi(t) = phi_k + w_k a + alpha a^2 / 2,    omega(t) = w_k + alpha a,    a = t - t_k

exact on the rig's trapezoidal moves but for the corners of a ramp. The gyro gets the mean rate over the node's own
period (:meth:`RigMotion.sample_mean`, as the BMI160's low-pass over its fast samples gives it), the accelerometer the
mean specific force: without that a rate a period old would make the angle lag a period (0.25 deg at 25 deg/s).
Frames that stop coming (a lost frame, a rig that went away) leave the shaft where the motion put it after
``HOLD_S``, at rest. Roll only, about an axis through the IMU, as on the rig: pitch and yaw 0, no velocity, the
specific force ``[0, -g sin(phi), -g cos(phi)]``. Before the first frame the shaft is at its home position, level.
"""
from __future__ import annotations

import math

import numpy as np

from vimu.firmware_sim.samples import Truth
from vimu.firmware_sim.scenarios.base import Scenario
from vimu.firmware_sim.units import G0

#: a report is carried forward this long at most (s), then the shaft is taken to be at rest
HOLD_S = 0.05
#: the rig's period (s): RigRate is the mean over it
RIG_PERIOD_S = 0.01
#: the node's mean over its period is taken on this many instants (the force; the rate's mean is exact)
MEAN_POINTS = 8
_ZERO = np.zeros(3)


class RigMotion(Scenario):
    """The shaft's roll as the rig's ``RIG_State`` frames report it, carried forward at constant acceleration
    between reports (``feed`` each frame)."""

    name = "rig"
    #: the node averages the motion over its period (sample_mean): the rig's motion is not sampled at an instant
    bandwidth_hz = 100.0

    def __init__(self, seed: int = 0, ambient_c: float = 25.0) -> None:
        super().__init__(seed)
        self.ambient_c = float(ambient_c)
        self._angle = 0.0
        self._rate = 0.0  #: the rate at the report, w_k
        self._acc = 0.0
        self._mean_rate: float | None = None  #: the last report's r_k
        self._t: float | None = None
        self.frames = 0
        #: frames the rig's counter says were lost on the bus
        self.lost = 0
        self._counter: int | None = None

    def feed(self, angle_rad: float, rate_rads: float, t: float, counter: int | None = None) -> None:
        """A report of the rig: the shaft at ``angle_rad`` turning at ``rate_rads`` at the node's time ``t`` (s)."""
        self.frames += 1
        if counter is not None:
            if self._counter is not None:
                self.lost += (counter - self._counter - 1) % 256
            self._counter = counter
        r = float(rate_rads)
        self._acc = 0.0 if self._mean_rate is None else (r - self._mean_rate) / RIG_PERIOD_S
        self._mean_rate = r
        self._angle, self._rate, self._t = float(angle_rad), r + 0.5 * self._acc * RIG_PERIOD_S, float(t)

    @property
    def started(self) -> bool:
        """A report has come."""
        return self._t is not None

    def angle_rate(self, t: float) -> tuple[float, float]:
        """The shaft's roll (rad) and rate (rad/s) at ``t``, from the last reports."""
        if self._t is None:
            return 0.0, 0.0
        a = t - self._t
        w, acc = self._rate, self._acc
        if a > HOLD_S:
            return self._angle + w * HOLD_S + 0.5 * acc * HOLD_S * HOLD_S, 0.0
        return self._angle + w * a + 0.5 * acc * a * a, w + acc * a

    def sample(self, t: float) -> Truth:
        phi, p = self.angle_rate(t)
        sf, cf = math.sin(phi), math.cos(phi)
        return Truth(t, np.array([phi, 0.0, 0.0]), np.array([p, 0.0, 0.0]), np.array([0.0, -G0 * sf, -G0 * cf]),
                     _ZERO, self.ambient_c)

    def sample_mean(self, t0: float, t1: float, k: int) -> Truth:
        """The truth at ``t1``, its rate the mean over (t0, t1] (the angle's change over the period), its specific
        force the mean over MEAN_POINTS instants."""
        last = self.sample(t1)
        if t1 <= t0:
            return last
        p = (last.euler[0] - self.angle_rate(t0)[0]) / (t1 - t0)
        fy = fz = 0.0
        for i in range(MEAN_POINTS):
            phi = self.angle_rate(t1 - (t1 - t0) * (i + 0.5) / MEAN_POINTS)[0]
            fy -= G0 * math.sin(phi)
            fz -= G0 * math.cos(phi)
        return Truth(last.t, last.euler, np.array([p, 0.0, 0.0]),
                     np.array([0.0, fy / MEAN_POINTS, fz / MEAN_POINTS]), _ZERO, self.ambient_c)
