"""The board at rest and level in a climate chamber: the ambient temperature swept from 0 to 80 degC.

Ambient ``T(t)``: ``dwell_s`` at ``start_c``, a linear ramp to ``end_c`` over the rest of ``duration`` less the
final dwell, ``dwell_s`` at ``end_c`` (the defaults: 0 -> 80 degC over 2400 s with 120 s dwells, 2.2 degC/min,
slow enough for the die to follow). The sensor model adds the die's self-heating on top of the ambient.

After ``duration`` the chamber cycles back: the ambient runs the same profile backwards (dwell at ``end_c``, ramp
down, dwell at ``start_c``), then forwards again, a triangle of period ``2 duration`` with no step anywhere.

Kinematics: level and at rest (or at the fixed ``roll``/``pitch``/``yaw`` given), body rates 0, velocity 0,
specific force ``R(Theta) (-g)`` (level: ``[0, 0, -g]``).
"""
from __future__ import annotations

import numpy as np

from vimu.firmware_sim.kinematics import specific_force
from vimu.firmware_sim.samples import Truth
from vimu.firmware_sim.scenarios.base import Scenario

_ZERO = np.zeros(3)
_ZERO.setflags(write=False)  # shared by every Truth: read-only


class Thermal(Scenario):
    """Level and at rest in a climate chamber whose ambient is swept from ``start_c`` to ``end_c`` and back."""

    name = "thermal"
    duration: float

    def __init__(self, seed: int = 0, duration: float = 2400.0, start_c: float = 0.0, end_c: float = 80.0,
                 dwell_s: float = 120.0, roll: float = 0.0, pitch: float = 0.0, yaw: float = 0.0) -> None:
        super().__init__(seed)
        if duration <= 2.0 * dwell_s or dwell_s < 0:
            raise ValueError("duration must exceed the two dwells")
        self.duration = float(duration)
        self.start_c, self.end_c = float(start_c), float(end_c)
        self.dwell_s = float(dwell_s)
        self._ramp_s = self.duration - 2.0 * self.dwell_s
        #: degC per second of the ramp
        self.rate_c_per_s = (self.end_c - self.start_c) / self._ramp_s
        self.euler = np.array([roll, pitch, yaw], dtype=float)
        self._f = specific_force(roll, pitch, yaw, _ZERO)

    def ambient(self, t: float) -> float:
        """The chamber temperature at ``t``, degC."""
        if t > self.duration:  # the cycle goes on: backwards on odd sweeps, forwards on even ones
            t = t % (2.0 * self.duration)
            if t > self.duration:
                t = 2.0 * self.duration - t
        x = t - self.dwell_s
        if x <= 0.0:
            return self.start_c
        if x >= self._ramp_s:
            return self.end_c
        return self.start_c + self.rate_c_per_s * x

    def joins(self, until: float) -> list[float]:
        return [k * self.duration for k in range(1, int(until / self.duration) + 1)]

    def sample(self, t: float) -> Truth:
        return Truth(t, self.euler, _ZERO, self._f, _ZERO, self.ambient(t))
