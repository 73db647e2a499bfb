"""The truth a scenario gives at each instant."""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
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
    name: str = "?"
    #: seconds; None for endless
    duration: float | None = None

    def __init__(self, seed: int = 0) -> None:
        self.seed = seed

    @abstractmethod
    def sample(self, t: float) -> Truth: ...
