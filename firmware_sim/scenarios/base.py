"""The truth a scenario gives at each instant."""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from firmware_sim.sensors.board import Readings


@dataclass(slots=True)
class Truth:
    t: float
    #: Euler angles ZYX [phi, theta, psi], rad
    euler: np.ndarray
    #: body rates [p, q, r] FRD, rad/s
    omega: np.ndarray
    #: specific force in body FRD, m/s^2 (level at rest: [0, 0, -g0])
    specific_force: np.ndarray
    #: velocity NED, m/s
    velocity: np.ndarray
    #: ambient temperature around the board, degC
    ambient_c: float = 25.0


class Scenario(ABC):
    """A motion source. ``sample(t)`` is the truth at time ``t`` (s since the start), fed to the sensor models.

    A recorded scenario (telemetry) already holds the sensor readings: ``recorded`` is True and ``readings(t)``
    gives them; its ``sample(t)`` gives what truth the recording has (NaN where it has none).
    """

    name: str = "?"
    #: seconds; None for endless
    duration: float | None = None
    recorded: bool = False

    def __init__(self, seed: int = 0) -> None:
        self.seed = seed

    @abstractmethod
    def sample(self, t: float) -> Truth: ...

    def readings(self, t: float) -> "Readings":
        raise NotImplementedError(f"scenario {self.name} has no recorded readings")
