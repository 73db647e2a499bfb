"""The truth a scenario gives at each instant."""
from __future__ import annotations

import math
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
    #: the highest frequency in the motion, Hz, when it may exceed the loop's Nyquist (None: it does not)
    bandwidth_hz: float | None = None

    def __init__(self, seed: int = 0) -> None:
        self.seed = seed

    @abstractmethod
    def sample(self, t: float) -> Truth: ...

    def sample_mean(self, t0: float, t1: float, k: int) -> Truth:
        """The truth at ``t1`` with the rates and the specific force averaged over ``k`` instants of (t0, t1]:
        what a sensor that samples far faster than the loop and filters before decimating (the BMI160 at its
        1600/3200 Hz output data rate) sees of motion above the loop's Nyquist."""
        last = self.sample(t1)
        if k <= 1:
            return last
        omega = last.omega.copy()
        force = last.specific_force.copy()
        for i in range(1, k):
            tr = self.sample(t1 - (t1 - t0) * i / k)
            omega += tr.omega
            force += tr.specific_force
        return Truth(last.t, last.euler, omega / k, force / k, last.velocity, last.ambient_c)

    def readings(self, t: float) -> "Readings":
        raise NotImplementedError(f"scenario {self.name} has no recorded readings")


# --- tabulated truth ------------------------------------------------------------------------------------------
class TruthTable:
    """A trajectory stored on a uniform time grid, sampled by linear interpolation.

    ``table`` is (N, 12): ``[phi, theta, psi, p, q, r, f_x, f_y, f_z, v_n, v_e, v_d]`` at ``t = i * dt``. The
    angles are stored unwrapped (so that interpolation never crosses a +-pi jump); the columns in ``wrap`` are
    wrapped to [-pi, pi) after interpolation. Outside the grid the first or last row holds.
    """

    def __init__(self, dt: float, table: np.ndarray, ambient_c: float = 25.0, wrap: tuple[int, ...] = (2,)) -> None:
        self.dt = float(dt)
        self.table = np.ascontiguousarray(table, dtype=float)
        self.n = len(self.table)
        self._inv_dt = 1.0 / self.dt
        self.ambient_c = float(ambient_c)
        self.wrap = tuple(wrap)

    def row(self, t: float) -> np.ndarray:
        """The interpolated row at ``t`` (a new array)."""
        x = t * self._inv_dt
        tab = self.table
        if x <= 0.0:
            r = tab[0].copy()
        else:
            i = int(x)
            if i >= self.n - 1:
                r = tab[-1].copy()
            else:
                a = tab[i]
                r = a + (x - i) * (tab[i + 1] - a)
        for k in self.wrap:
            r[k] = (r[k] + math.pi) % (2.0 * math.pi) - math.pi
        return r

    def truth(self, t: float) -> Truth:
        r = self.row(t)
        return Truth(t, r[0:3], r[3:6], r[6:9], r[9:12], self.ambient_c)
