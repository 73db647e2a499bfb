"""The filter interface: ``step(sample, dt) -> Attitude`` and ``reset()``."""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, Protocol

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


@dataclass(frozen=True, slots=True)
class Work:
    """What a filter computed in its last step, for the MCU cost model (:meth:`Filter.work`): built on request from
    a few attributes the step sets, so that asking costs nothing in the step itself.

    ``updates`` and ``gated`` name the measurement updates by kind: ``"gps"`` (the GPS velocity, dimension 3),
    ``"course"`` (the GPS course as a yaw measurement, 1), ``"mag"`` (the magnetometer, 3; ahrs: its heading
    correction, 1). An update in ``updates`` ran in full (innovation, S, gate, gain, state and covariance); one in
    ``gated`` stopped at the gate (innovation, S and its inverse, the Mahalanobis distance; no gain, no covariance),
    or, with dimension 0, before any innovation: a magnetometer sample whose magnitude (ahrs: or dip) is off the
    reference field. A rejection the EKF takes de-weighted after a streak (a second inverse of S) is in ``updates``.
    Example, ekf-gps-mag on a GPS cycle: ``Work("ekf-gps-mag", 12, True, (("gps", 3), ("course", 1), ("mag", 3)),
    backup=Work("ahrs", 4, True, (("mag", 1),)))``.
    """

    #: the filter's name (``cf``, ``ahrs``, ``ekf-gps``, ...)
    filter: str
    #: state dimension: an EKF's 6, 9 or 12 (its covariance is n x n); cf 3 (the Euler angles), ahrs 4 (quaternion)
    n: int
    #: the time update (prediction) ran; False on the initialising step or before the filter could start
    predicted: bool
    #: measurement updates that ran, in order, as (kind, dimension)
    updates: tuple[tuple[str, int], ...] = ()
    #: measurement updates rejected at the innovation gate, as (kind, dimension)
    gated: tuple[tuple[str, int], ...] = ()
    #: the covariance update is in Joseph form, (I - K H) P (I - K H)^T + K R K^T, rather than (I - K H) P
    joseph: bool = False
    #: the arithmetic: ``float64`` or ``float32``
    precision: str = "float64"
    #: a supervised EKF: what its backup filter computed in this step (it advances every step), else None
    backup: Work | None = None
    #: a supervised EKF: the node output the backup's angles this step (their Euler angles were computed)
    fallback: bool = False


class Settings(Protocol):
    """What a filter is built from: the node's configuration (``vimu.firmware_sim.config.Config``), by parameter name.
    A protocol, so that the filters sit below the configuration and never import it."""

    def value(self, name: str) -> float: ...


class Filter(ABC):
    """An attitude filter: ``step`` advances it by one cycle's sample and returns the estimate; ``reset`` starts it
    afresh. ``name`` and ``code`` are its names on the command line and in the DBC's FilterType."""
    name: str = "?"
    code: int = -1

    @abstractmethod
    def step(self, sample: ImuSample, dt: float) -> Attitude:
        """Advance by ``dt`` seconds with ``sample`` and return the estimate."""

    @abstractmethod
    def reset(self, attitude: Attitude | None = None) -> None:
        """Forget the state; start from ``attitude`` (or initialise from the next sample)."""

    def work(self) -> Work:
        """What the last step computed (:class:`Work`)."""
        return Work(self.name, 0, True)

    def use_kernels(self, k: Any) -> None:  # noqa: B027 - a no-op by design for filters without a compiled step
        """Run the compiled kernels ``k`` (:mod:`vimu.firmware_sim.kernels`) from the next step on, the state carried
        over, when this filter has a compiled step and does not run it yet (built while they were compiled in the
        background). An optional hook: this default does nothing, for a filter without a compiled step (it ignores
        the kernels); a filter with one overrides it."""

    def speed_aided(self) -> bool:
        """The output takes the vehicle's speed into account this cycle (the centripetal and braking acceleration
        of a ride: ``IMU_Angles.AngleSpeedAided``); a filter that never does says False."""
        return False
