"""The read task's checks, in one place on whatever the source gave (chips, recording, PIL frames, the sensor
board): a sensor stuck, a reading at full scale, failed reads, the time of the last GPS fix, the EKF's rejected
fixes, and whether the rates the filter integrates are wrong (IMU_Health's flags, the angles' validity)."""
from __future__ import annotations

import logging
import math
from collections import deque

import numpy as np

from vimu.firmware_sim.faults import FaultPlan
from vimu.firmware_sim.samples import Readings
from vimu.firmware_sim.sensors.bmi160 import full_scale

log = logging.getLogger("vimu.node")
#: a sensor whose three readings have not changed for this long reads stuck (IMU_Health)
STUCK_S = 0.25
#: no GPS fix for this long: IMU_Health.GpsLost (5 fixes of the 10 Hz receiver missed)
GPS_LOST_S = 0.5
#: a read error, an RX FIFO overflow, a rejected GPS fix flags IMU_Health for this long (s)
HEALTH_HOLD_S = 1.0


class InputChecks:
    """The checks' state; :meth:`check` runs them on a cycle's readings, :meth:`flags` gives IMU_Health's."""

    def __init__(self) -> None:
        #: failed sensor reads (counted, never reset by a new mode)
        self.read_errors = 0
        self.reset()

    def reset(self) -> None:
        """Start afresh (at power-on, and in a new mode: its clock may start again)."""
        #: the readings kept last (a failed read keeps them), and when each sensor's changed last
        self.kept: Readings | None = None
        self._accel_bytes = self._gyro_bytes = b""
        self._accel_since = self._gyro_since = 0.0
        #: the cycles of the last STUCK_S: (time, accel changed, gyro changed: 1 or 0), and how many changed
        self._changes: deque[tuple[float, int, int]] = deque()
        self._change_counts = [0, 0]
        self.accel_stuck = self.gyro_stuck = False
        self.saturated_accel = self.saturated_gyro = False
        #: when the last GPS fix came, a sensor read failed last, the EKF last rejected a fix (the task's time, s)
        self.last_fix_t: float | None = None
        self.read_error_t = -math.inf
        self._gps_rejected_t = -math.inf
        self._gps_rejected_seen = 0
        self._imu_fail_since: float | None = None
        #: the gyro's rates are wrong now (stuck, saturated, reads failing): the angles are not valid
        self.rates_bad = False

    def run(self, r: Readings, unreadable: set[str], modelled: bool, t: float, plan: FaultPlan,
            ranges: tuple[int, int], gps_sigma: float, watched: bool) -> tuple[Readings, bool]:
        """A cycle's readings with the injected sensor faults (a failed read keeps the last value and counts), then
        :meth:`check`-ed; with them True when the filter starts afresh (``modelled``: the truth is known)."""
        if plan.active:
            r, injected = plan.readings(r, self.kept, full_scale(*ranges), gps_sigma, modelled)
            unreadable = unreadable | injected
        return r, self.check(r, t, unreadable, ranges, watched)

    def check(self, r: Readings, t: float, failed: set[str], ranges: tuple[int, int], watched: bool) -> bool:
        """Watch a cycle's readings (``failed``: the sensors whose read failed); ``watched``: the rates are checked
        too. True when the rates are right again after being wrong: the filter starts afresh."""
        if failed:
            self.read_errors += len(failed)
            self.read_error_t = t
        self._track_changes(r, t, "imu" in failed)
        gyro_saturated = False
        if r.saturated:
            fa, fg = full_scale(*ranges)
            self.saturated_accel |= float(np.max(np.abs(r.accel_g))) >= 0.999 * fa
            gyro_saturated = float(np.max(np.abs(r.gyro_dps))) >= 0.999 * fg
            self.saturated_gyro |= gyro_saturated
        if "imu" not in failed:
            self._imu_fail_since = None
        elif self._imu_fail_since is None:
            self._imu_fail_since = t
        if r.gps_vel is not None:
            self.last_fix_t = t
        return self._watch_rates(t, gyro_saturated) if watched else False

    def _track_changes(self, r: Readings, t: float, read_failed: bool) -> None:
        """When each sensor's readings changed last (a failed read is no reading: not an unchanged one), and which
        reads stuck: unchanged for STUCK_S while the other's readings changed in most cycles of that time (a real
        chip's noise changes them every cycle). An ideal board at rest, or a gyro of exactly 0 deg/s going
        straight, reads unchanged without being stuck."""
        first = self.kept is None
        a, g = r.accel_g.tobytes(), r.gyro_dps.tobytes()
        accel_changed = read_failed or first or a != self._accel_bytes
        gyro_changed = read_failed or first or g != self._gyro_bytes
        if accel_changed:
            self._accel_since = t
        if gyro_changed:
            self._gyro_since = t
        self._accel_bytes, self._gyro_bytes = a, g
        self.kept = r
        window, counts = self._changes, self._change_counts
        window.append((t, int(accel_changed), int(gyro_changed)))
        counts[0] += accel_changed
        counts[1] += gyro_changed
        while t - window[0][0] >= STUCK_S:
            _t, da, dg = window.popleft()
            counts[0] -= da
            counts[1] -= dg
        n = len(window)
        self.accel_stuck = t - self._accel_since >= STUCK_S and 2 * counts[1] > n
        self.gyro_stuck = t - self._gyro_since >= STUCK_S and 2 * counts[0] > n and bool(np.any(r.gyro_dps))

    def _watch_rates(self, t: float, gyro_saturated: bool) -> bool:
        """The rates are wrong while the gyro reads stuck, full scale, or its reads fail for STUCK_S; True once
        they are right again (the angles integrated meanwhile are off by the error's integral)."""
        failing = self._imu_fail_since is not None and t - self._imu_fail_since >= STUCK_S
        bad = gyro_saturated or self.gyro_stuck or failing
        if bad and not self.rates_bad:
            self.rates_bad = True
            log.warning("the gyro's rates are wrong (%s): angles not valid until they are right again",
                        "saturated" if gyro_saturated else "reads failing" if self._imu_fail_since is not None
                        else "stuck")
        elif not bad and self.rates_bad:
            self.rates_bad = False
            log.info("the gyro's rates are right again: the filter starts afresh")
            return True
        return False

    def flags(self, ts: float, gps_rejected: int | None, own_sensors: bool, expects_gps: bool) -> dict[str, int]:
        """IMU_Health's sensor flags at the task's time ``ts``; ``gps_rejected``: the EKF's rejected and skipped
        fixes so far (None for the CF); the saturation flags start again after each status frame."""
        if gps_rejected is not None and gps_rejected != self._gps_rejected_seen:
            self._gps_rejected_seen, self._gps_rejected_t = gps_rejected, ts
        fix = self.last_fix_t
        out = {"AccelStuck": int(own_sensors and self.accel_stuck), "GyroStuck": int(own_sensors and self.gyro_stuck),
               "AccelSaturated": int(self.saturated_accel), "GyroSaturated": int(self.saturated_gyro),
               "ErrSensorRead": int(ts - self.read_error_t < HEALTH_HOLD_S),
               "GpsLost": int((fix is not None or expects_gps) and ts - (fix if fix is not None else 0.0) > GPS_LOST_S),
               "GpsRejected": int(ts - self._gps_rejected_t < HEALTH_HOLD_S)}
        return out
