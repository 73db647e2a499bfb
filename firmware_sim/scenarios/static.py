"""The board level and at rest."""
from __future__ import annotations

import numpy as np

from vimu.firmware_sim.kinematics import specific_force
from vimu.firmware_sim.samples import Truth
from vimu.firmware_sim.scenarios.base import Scenario

_ZERO = np.zeros(3)
_ZERO.setflags(write=False)  # shared by every Truth this scenario gives: nobody may write into it


class Static(Scenario):
    """At rest at a fixed attitude (level by default) and ambient temperature."""

    name = "static"

    def __init__(self, seed: int = 0, roll: float = 0.0, pitch: float = 0.0, yaw: float = 0.0,
                 ambient_c: float = 25.0) -> None:
        super().__init__(seed)
        self.euler = np.array([roll, pitch, yaw], dtype=float)
        self._f = specific_force(roll, pitch, yaw, _ZERO)
        self.ambient_c = ambient_c

    def sample(self, t: float) -> Truth:
        return Truth(t, self.euler, _ZERO, self._f, _ZERO, self.ambient_c)
