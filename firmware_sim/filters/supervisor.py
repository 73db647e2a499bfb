"""The fallback of the thesis' section 4.1: with an EKF selected, a backup filter always runs beside it: by default
``ahrs`` (the best estimate without aiding), or the thesis' complementary filter (``ekf-backup cf``). The node
outputs the EKF's angles while the EKF is healthy, and the backup's (flagged ``fallback``) otherwise. Two rules
(parameter ``ekf-fallback``):

``thesis`` (section 4.1 as built): fall back while

* the EKF's corrections have been missing for longer than ``timeout_s`` (a GPS outage beyond a short gap, a
  magnetometer disturbed for long: the EKF coasts on the gyro through shorter gaps), or
* its roll variance exceeds ``roll_var_max_deg2``,

and return as soon as neither holds (so a variance hovering at the bound flaps at every crossing).

``observability`` (the default): fall back when either of the above holds, or when the EKF **cannot observe the
inclination**: the corrections of the last ``timeout_s`` leave an attitude direction unobservable that tilts the
vertical (:meth:`vimu.firmware_sim.filters.ekf.Ekf.unobservable_attitude_axis`, the structure that
``vimu observability`` finds numerically, thesis 2.4). That is the thesis' ``ekf-mag`` always (no velocity
measurement: the accelerometer never corrects the attitude, and the magnetometer leaves the rotation about the
field unobservable), and an ``ekf-gps`` without a fix. Its covariance says nothing there: no innovation can reveal
an error along that direction, so the variance is the prior plus the gyro's random walk, and the EKF's own
linearisation even shrinks it spuriously (on the ride ekf-mag's roll variance stays under 0.2 deg^2 at a roll
error of 2-4 deg RMS). Hysteresis: the EKF is output again only when the inclination is observable, a correction
is recent, the roll variance is under a quarter of the bound (half its standard deviation), and the fallback has
lasted ``MIN_DWELL_S``. The reason is kept in ``reason``; each entry is logged with it (``fallbacks`` counts them),
and each return to the EKF with how long the backup was output and why (not the first output of the EKF at start).
"""
from __future__ import annotations

import logging
from dataclasses import replace
from typing import Any

from vimu.firmware_sim.filters.base import Attitude, Filter, ImuSample, Work
from vimu.firmware_sim.filters.ahrs import Ahrs
from vimu.firmware_sim.filters.complementary import ComplementaryFilter
from vimu.firmware_sim.filters.ekf import Ekf

log = logging.getLogger(__name__)

RULES = ("thesis", "observability")
#: the observability rule leaves a fallback only once the roll variance is under this share of the bound
LEAVE_VARIANCE_SHARE = 0.25
#: ... and the fallback has lasted this long (s)
MIN_DWELL_S = 1.0


class Supervised(Filter):
    """An EKF watched by the node: its output while healthy, the backup filter's (ahrs or CF) while it is not
    (the rule of thesis 4.1, or also while it cannot observe the inclination)."""
    def __init__(self, ekf: Ekf, backup: ComplementaryFilter | Ahrs, timeout_s: float = 5.0,
                 roll_var_max_deg2: float = 4.0, rule: str = "observability") -> None:
        if rule not in RULES:
            raise ValueError(f"fallback rule {rule!r}; known: {', '.join(RULES)}")
        self.ekf = ekf
        self.backup = backup
        self.timeout_s = timeout_s
        self.roll_var_max_deg2 = roll_var_max_deg2
        self.rule = rule
        self.name = ekf.name
        self.code = ekf.code
        self.fallback = False
        self.fallbacks = 0
        #: why the node outputs the backup ("" while it outputs the EKF)
        self.reason = ""
        self._since = 0.0
        #: the reason the fallback of the moment was logged with ("": none logged)
        self._why = ""

    def reset(self, attitude: Attitude | None = None) -> None:
        self.ekf.reset(attitude)
        self.backup.reset(attitude)
        self.fallback = False
        self.reason = ""
        self._why = ""

    def use_kernels(self, k: Any) -> None:
        self.ekf.use_kernels(k)
        self.backup.use_kernels(k)

    def unhealthy_reason(self, t: float, leaving: bool = False) -> str:
        """Why the EKF's angles should not be output at ``t`` ("" when they should). ``leaving``: the stricter
        test of the observability rule's hysteresis (variance under ``LEAVE_VARIANCE_SHARE`` of the bound)."""
        e = self.ekf
        if not e.initialised or e.last_correction_t is None:
            return "EKF not initialised"
        if t - e.last_correction_t > self.timeout_s:
            return f"no correction for {self.timeout_s:g} s"
        if self.rule == "observability" and not e.inclination_observable(t, self.timeout_s):
            return "inclination unobservable (no velocity measurement: the accelerometer cannot correct the attitude)"
        bound = self.roll_var_max_deg2 * (LEAVE_VARIANCE_SHARE if leaving and self.rule == "observability" else 1.0)
        if e.roll_variance_deg2() > bound:
            return f"roll variance over {bound:g} deg^2"
        return ""

    def speed_aided(self) -> bool:
        return self.backup.speed_aided() if self.fallback else self.ekf.speed_aided()

    def work(self) -> Work:
        """The EKF's :class:`Work` of the last step, with its backup's (which advances every step) and whether
        the backup's angles were output."""
        return replace(self.ekf.work(), backup=self.backup.work(), fallback=self.fallback)

    def step(self, sample: ImuSample, dt: float) -> Attitude:
        backup, ekf = self.backup, self.ekf
        backup.advance(sample, dt)  # its angles are computed only when output
        ekf.advance(sample, dt)  # and so are the EKF's
        t = sample.t
        if self.fallback:
            reason = self.unhealthy_reason(t, leaving=True)
            if self.rule == "observability" and not reason and t - self._since < MIN_DWELL_S:
                reason = self.reason  # the minimum dwell
        else:
            reason = self.unhealthy_reason(t)
        if reason and not self.fallback:
            self.fallbacks += 1
            self._since = t
            backup.set_yaw(ekf.attitude().yaw)  # carry the EKF's heading on (the CF has no reference of its own)
            if ekf.initialised:  # the start-up (waiting for the first fix) is no event
                log.info("%s: falling back to %s at t=%.2f s: %s", self.name, self.backup.name, t, reason)
                self._why = reason
        elif reason and reason != self.reason and self.rule == "observability" and ekf.initialised \
                and self.reason == "EKF not initialised":
            log.info("%s: staying on %s at t=%.2f s: %s", self.name, self.backup.name, t, reason)
            self._why = reason
        elif not reason and self.fallback and self._why:  # a logged fallback ends (not the wait for a first fix)
            log.info("%s: back on the EKF at t=%.2f s after %.2f s on %s (fallen back: %s)", self.name, t,
                     t - self._since, self.backup.name, self._why)
            self._why = ""
        self.fallback = bool(reason)
        self.reason = reason
        if self.fallback:
            att = backup.output()  # a fresh Attitude
            att.fallback = True
            return att
        return ekf.attitude()
