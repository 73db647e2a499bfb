"""The filter interface: ``step(sample, dt) -> Attitude`` and ``reset()``."""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(slots=True)
class ImuSample:
    """What the read-sensors task hands to the filter, in the board's units."""

    t: float
    accel_g: np.ndarray  # specific force, g, FRD
    gyro_dps: np.ndarray  # body rates, deg/s, FRD
    temp_c: float
    #: magnetic field in body axes, uT, hard-iron compensated; None when the board has no magnetometer
    mag_ut: np.ndarray | None = None
    #: NED velocity of a GPS fix that arrived this cycle, m/s; None on the cycles without one
    gps_vel: np.ndarray | None = None
    #: how much the IMU readings lag the motion (the BMI160 low-pass group delay), s
    delay_s: float = 0.0
    #: wheel speed, m/s, on the cycles a reading came (the ECU's wheel-speed frame, a recording's speed column)
    speed_ms: float | None = None


@dataclass(slots=True)
class Attitude:
    """Euler angles ZYX in degrees."""

    roll: float
    pitch: float
    yaw: float
    valid: bool = True
    fallback: bool = False


class Settings(Protocol):
    """What a filter is built from: the node's configuration (``firmware_sim.config.Config``), by parameter name.
    A protocol, so that the filters sit below the configuration and never import it."""

    def value(self, name: str) -> float: ...


class Filter(ABC):
    name: str = "?"
    code: int = -1

    @abstractmethod
    def step(self, sample: ImuSample, dt: float) -> Attitude:
        """Advance by ``dt`` seconds with ``sample`` and return the estimate."""

    @abstractmethod
    def reset(self, attitude: Attitude | None = None) -> None:
        """Forget the state; start from ``attitude`` (or initialise from the next sample)."""

    def speed_aided(self) -> bool:
        """The output takes the vehicle's speed into account this cycle (the centripetal and braking acceleration
        of a ride: ``IMU_Angles.AngleSpeedAided``); a filter that never does says False."""
        return False
