r"""``ahrs``: a quaternion attitude filter for the case without aiding, after VQF (D. Laidig and T. Seel, "VQF:
Highly accurate IMU orientation estimation with bias estimation and magnetic disturbance rejection", Information
Fusion 91, 2023), with the gyro-bias idea of Mahony et al. (IEEE TAC 53(5), 2008) and the motorbike's centripetal
compensation of the thesis' section 5.2.

Why a module of our own and not the ``vqf`` package behind the Filter interface (measured side by side,
``bench/bench_broad.py``): the accuracy is the same (inclination 1.00x VQF 2.1.2's on the five BROAD trials, 1.02x at
worst), and VQF's compiled update is faster (1.2 M updates/s against about 110 k steps/s of this module's Python
and 360 k of its compiled step, :class:`CompiledAhrs`; all far beyond the loop's 100 Hz). But this is the
firmware's code: it must be the arithmetic the board's MCU runs (plain float operations,
portable to C, countable by an MCU cost model, computable in float32), take the bike's speed inside the filter (the
centripetal term before the low-pass, the rest detector told by the speed), and show its state (rest, bias, skipped
magnetometer samples); ``vqf`` is only in the ``bench`` extra. In float64 with numba the step runs compiled
(:mod:`vimu.firmware_sim.kernels`: the same equations, bit-identical angles).

Frames: body FRD, Earth NED. ``q`` rotates body vectors into the Earth frame, ``v_E = q v_b q*``. Quantities:
``u = -f`` is the specific force negated (g units), the gravity direction "down" at rest (|u| = 1 g).

1. **Strapdown** (no gimbal lock, unlike the Euler rates of thesis eq. 2.2):

       q_gyr(k) = q_gyr(k-1) (x) exp(0.5 dt (omega_k - b))                  (omega: body rates, b: bias)

2. **Inclination from the accelerometer, in an almost inertial frame** (VQF's core): the accelerometer's
   direction is rotated by the gyro quaternion into the frame ``I`` that only the gyro's drift moves, and low-passed
   there (second-order Butterworth, time constant ``tau_acc`` = 3 s):

       u_I = q_gyr u_b q_gyr*,     u_I_lp = LP(u_I)

   In ``I`` a linear acceleration integrates to a velocity change, which is bounded: it averages out, while gravity
   stays. A fixed-gain filter (the thesis' CF, eq. 3.5, Mahony, Madgwick) trusts every sample instead, and
   is pulled by every acceleration. ``q_acc`` is then the smallest rotation that takes ``q_acc u_I_lp q_acc*`` onto
   the down axis (0, 0, 1), applied in full every cycle (the low-pass is the filtering). The 6D attitude is
   ``q6 = q_acc (x) q_gyr``.

3. **Rest and gyro bias**: at rest (each sample's gyro within 2 deg/s and accelerometer within 0.05 g of their 1 s
   means, as VQF's deviation tests; the means' rates each under 3 deg/s, the bias the gyro may carry, and their
   |f| within 0.05 g of 1 g, what an accelerometer may read; no speed; for ``rest_s`` = 1.5 s) the bias is the mean
   of the low-passed gyro over the rest, over its last 20 s at most and its first second not more than a 1 s
   low-pass (a rest is the one time the gyro reads its bias alone; 20 s average a 0.15 deg/s noise down to
   3 mdeg/s and still follow a warm-up drift of the 0.01 deg/s in half a minute seen on the BROAD rests; the first
   samples of a rest still hold the motion's tail in the low-pass and get no more weight than that):

       b_k = b_(k-1) + dt / min(max(t_rest - rest_s + dt, 1 s), 20 s) (omega_lp,k - b_(k-1))

   The tests are on the means, not on the samples: a rest of 150 samples in a row must survive the noise (a test of
   each sample's |f| against 1.02 g took a rest 2 % of the time from a 1.01 g accelerometer with 5 mg of noise,
   none from a 1.015 g one). A long steady corner is as steady as a rest, but it turns (a real one faster than
   3 deg/s), reads 1/cos(lean) g and moves: without a speed, a corner under 3 deg/s and 18 deg of lean is, to an
   IMU, a rest with a bias (the speed tells them apart, and the field turning in body axes, which the detector
   does not use).

4. **Heading from the magnetometer, heading only**: the field in the 6D frame, ``m6 = q6 m q6*``, gives an azimuth;
   the heading offset ``delta`` (a rotation about the down axis) brings it onto the configured field's azimuth,
   low-passed with ``tau_mag`` = 9 s. A sample whose magnitude is off the configured field by more than 20 % or
   whose dip is off by more than 10 deg is a disturbance and skipped (the inclination never sees the magnetometer).

       q = R_z(delta) (x) q6

5. **Centripetal compensation** (the motorbike: in a balanced turn the accelerometer reads no lean): with the speed
   ``v`` along the body x axis, the linear acceleration of the turn is ``a_c = omega x (v, 0, 0)``, and the gravity
   direction is ``u = -f + a_c / g0``, with ``dv/dt`` along x added for braking and drive. The speed comes from
   the GPS (the horizontal speed of the last fix) or, without a fix, from the ECU's wheel-speed frame
   (``ImuSample.speed_ms``); a reading is held for ``SPEED_HOLD_S``, then the compensation stops.

Outputs: ZYX Euler angles of ``q`` (roll positive right side down, pitch nose up, yaw clockwise from north);
``valid`` from the first sample on.
"""
from __future__ import annotations

import math
from typing import Any, cast

import numpy as np

from vimu.firmware_sim import equations, kernels
from vimu.firmware_sim.filters.arith import F64, TWO_PI, Arith, arith
from vimu.firmware_sim.filters.base import Attitude, Filter, ImuSample, Work
from vimu.firmware_sim.kernel_state import (AHRS_STATE, AT_REST, BIAS, DELTA, HEADING_KNOWN, LP_DT, Q_ACC, Q_GYR,
                                            REST_T, STARTED)
from vimu.firmware_sim.units import DEG, RAD

Quat = tuple[Any, Any, Any, Any]  #: scalars of the filter's precision
#: a rest, on the 1 s means: each rate below the gyro's zero-rate offset (BMI160 datasheet: +-3 deg/s per axis),
#: |f| within 0.05 g of 1 g (a real accelerometer reads 1 g to a few percent: the BMI160's zero-g offset is
#: +-40 mg, its sensitivity +-1 %; a balanced turn at 18 deg of lean reads 1.05 g), no speed above 0.5 m/s
REST_MAX_RATE = 3.0 * DEG
REST_NORM_TOL_G = 0.05
REST_MAX_SPEED = 0.5
#: a speed reading is used this long after it came (a wheel-speed frame at 50 Hz, a GPS fix at 10 Hz), then none
SPEED_HOLD_S = 1.0
#: the GPS's speed is used while its last fix is younger than this (10 Hz fixes: three missed), then the wheel's
GPS_STALE_S = 0.3


def qmul(a: Quat, b: Quat) -> Quat:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


def qrot(q: Quat, x: Any, y: Any, z: Any) -> tuple[Any, Any, Any]:
    """q v q* for a unit quaternion."""
    w, a, b, c = q
    # t = 2 (q_vec x v); v' = v + w t + q_vec x t
    tx, ty, tz = 2 * (b * z - c * y), 2 * (c * x - a * z), 2 * (a * y - b * x)
    return (x + w * tx + b * tz - c * ty, y + w * ty + c * tx - a * tz, z + w * tz + a * ty - b * tx)


def qnorm(q: Quat, *, o: Arith = F64) -> Quat:
    n = o.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if not n > 0.0 or not math.isfinite(n):
        return (o.one, o.zero, o.zero, o.zero)
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def euler(q: Quat, *, o: Arith = F64) -> tuple[Any, Any, Any]:
    """ZYX roll, pitch, yaw (rad) of a body-to-NED quaternion."""
    w, x, y, z = q
    r20 = 2 * (x * z - w * y)
    r21 = 2 * (y * z + w * x)
    r22 = 1 - 2 * (x * x + y * y)
    r10 = 2 * (x * y + w * z)
    r00 = 1 - 2 * (y * y + z * z)
    one = o.one
    return o.atan2(r21, r22), -o.asin(max(-one, min(one, r20))), o.atan2(r10, r00)


class _Slot:
    """A scalar of the ahrs' state (``_st``: its layout in :mod:`~vimu.firmware_sim.kernel_state`) as an attribute,
    in the filter's precision (``kind`` bool: a flag)."""

    def __init__(self, index: int, kind: type = float) -> None:
        self.index, self.kind = index, kind

    def __get__(self, obj: Any, owner: Any = None) -> Any:
        v = obj._st[self.index]
        return bool(v) if self.kind is bool else obj._o.f(v)

    def __set__(self, obj: Any, value: Any) -> None:
        obj._st[self.index] = obj._o.f(value)


class _Slots:
    """``size`` consecutive scalars of the state as a tuple (``kind`` list: a list, a copy)."""

    def __init__(self, index: int, size: int, kind: type = tuple) -> None:
        self.index, self.size, self.kind = index, size, kind

    def __get__(self, obj: Any, owner: Any = None) -> Any:
        f = obj._o.f
        return self.kind(f(v) for v in obj._st[self.index:self.index + self.size])

    def __set__(self, obj: Any, value: Any) -> None:
        f = obj._o.f
        obj._st[self.index:self.index + self.size] = [f(v) for v in value]


class Ahrs(Filter):
    """The filter of this module. Its state is one list of scalars of its precision (``_st``, the layout of
    :mod:`~vimu.firmware_sim.kernel_state`) that sections 1-5 update through the one source of their equations,
    :mod:`vimu.firmware_sim.equations` (``ahrs_advance``, ``ahrs_mag``, ``ahrs_euler``) run uncompiled in this
    filter's precision; :class:`CompiledAhrs` runs the same compiled on a float64 array. The speed's source
    (GPS or wheel, held, its rate) is chosen here."""

    name = "ahrs"
    code = 4
    q_gyr = _Slots(Q_GYR, 4)
    q_acc = _Slots(Q_ACC, 4)
    delta = _Slot(DELTA)
    heading_known = _Slot(HEADING_KNOWN, bool)
    bias = _Slots(BIAS, 3, list)
    _rest_t = _Slot(REST_T)
    at_rest = _Slot(AT_REST, bool)
    _started = _Slot(STARTED, bool)

    def __new__(cls, *args: Any, **kwargs: Any) -> Ahrs:
        # float64 with the compiled kernels: the same filter, its step compiled (CompiledAhrs)
        dtype = kwargs.get("dtype", args[5] if len(args) > 5 else np.float64)
        if cls is Ahrs and np.dtype(dtype).type is np.float64 and kernels.load() is not None:
            cls = CompiledAhrs
        return super().__new__(cls)

    def __init__(self, field_ned_ut: tuple[float, float, float] | None = None, tau_acc_s: float = 3.0,
                 tau_mag_s: float = 9.0, rest_s: float = 1.5, use_mag: bool = True, dtype: Any = np.float64) -> None:
        self.field = field_ned_ut
        self.tau_acc = tau_acc_s
        self.tau_mag = tau_mag_s
        self.rest_s = rest_s
        self.use_mag = use_mag and field_ned_ut is not None
        self._o = o = arith(dtype)
        self.dtype = o.dtype
        self._prm: Any = [rest_s, tau_acc_s, REST_MAX_RATE, REST_NORM_TOL_G, REST_MAX_SPEED]
        if self.field is not None:
            n, e, d = (float(v) for v in self.field)
            self._field_norm = o.f(math.sqrt(n * n + e * e + d * d))
            self._field_dip = o.f(math.atan2(d, math.hypot(n, e)))
            self._field_az = o.f(math.atan2(e, n))
        self.reset()

    def _new_state(self) -> None:
        """The state zeroed (the low-pass's rate unset), in this filter's precision."""
        o = self._o
        self._st: Any = [o.zero] * AHRS_STATE
        self._st[LP_DT] = o.f(-1.0)

    def _eq(self) -> Any:
        """The equations this filter runs: uncompiled in its precision."""
        return equations.of(self._o)

    def reset(self, attitude: Attitude | None = None) -> None:
        o = self._o
        self._new_state()
        self.q_gyr = (o.one, o.zero, o.zero, o.zero)
        self.q_acc = (o.one, o.zero, o.zero, o.zero)
        self.speed_ms: Any = None
        self._speed_t: float | None = None
        self._speed_source: str | None = None
        self.accel_long = o.zero
        self.mag_disturbed = 0
        self._start = attitude
        self._predicted = False
        self._mag_work: tuple[tuple[str, int], ...] = ()

    # --- the filter ----------------------------------------------------------------------------------------------
    def step(self, sample: ImuSample, dt: float) -> Attitude:
        self.advance(sample, dt)
        return self.attitude()

    def advance(self, sample: ImuSample, dt: float) -> None:
        """The step without its output (an EKF's backup: the angles are needed only in a fallback): sections 1-3
        and 5 (``ahrs_advance``), then the heading (4)."""
        o = self._o
        self._predicted = False
        self._mag_work = ()
        fx, fy, fz = o.vec(sample.accel_g)
        gx, gy, gz = o.vec(sample.gyro_dps)
        gx, gy, gz = gx * DEG, gy * DEG, gz * DEG
        isfinite = math.isfinite
        if not (isfinite(fx) and isfinite(fy) and isfinite(fz) and isfinite(gx) and isfinite(gy) and isfinite(gz)
                and dt > 0.0 and isfinite(dt)):
            return  # nothing usable this cycle: hold
        dt = o.f(min(dt, 1.0))
        self._update_speed(sample)
        first = not self._started
        speed = self.speed_ms
        self._predicted = bool(self._eq().ahrs_advance(self._st, fx, fy, fz, gx, gy, gz, dt,
                                                       math.nan if speed is None else speed, self.accel_long,
                                                       self._prm))
        if first and self._start is not None:
            self.q_acc = _from_euler(self._start.roll * DEG, self._start.pitch * DEG, 0.0, o=o)
            self.delta = o.f(self._start.yaw * DEG)
            self.heading_known = True
        if self.use_mag and sample.mag_ut is not None:
            self._mag(sample.mag_ut, dt)

    def _update_speed(self, sample: ImuSample) -> None:
        """The speed along the body x axis and its rate: the GPS's horizontal speed while it has a fix (ground
        speed, 0.1 m/s), else a wheel-speed reading (at 50 deg of lean a motorcycle tyre rolls on a smaller radius
        and the wheel reads about 6 % high: the second choice) once no fix came for ``GPS_STALE_S``. The last
        reading is held for ``SPEED_HOLD_S``, then the compensation stops. The rate is the difference of two
        readings of one source."""
        o = self._o
        new, source = None, None
        speed = sample.speed_ms
        if sample.gps_vel is not None:
            vel = o.vec(sample.gps_vel)
            new, source = o.hypot(vel[0], vel[1]), "gps"
        elif speed is not None and math.isfinite(float(speed)) and (
                self._speed_source != "gps" or self._speed_t is None or sample.t - self._speed_t > GPS_STALE_S):
            new, source = o.f(speed), "wheel"
        if new is not None and math.isfinite(new):
            if (self.speed_ms is not None and self._speed_t is not None and source == self._speed_source
                    and sample.t - self._speed_t > 0.0):
                # noisy (0.1 m/s over 0.1 s is 1.4 m/s^2), but the inclination's low-pass averages it; a low-pass
                # here would add a lag the braking shows as pitch error
                self.accel_long = (new - self.speed_ms) / o.f(sample.t - self._speed_t)
            self.speed_ms, self._speed_t, self._speed_source = new, sample.t, source
        elif self._speed_t is not None and sample.t - self._speed_t > SPEED_HOLD_S:
            self.speed_ms, self._speed_t, self._speed_source = None, None, None
            self.accel_long = o.zero

    def _mag(self, m: object, dt: Any) -> None:
        """Section 4, the heading: :func:`vimu.firmware_sim.equations.ahrs_mag` on the state."""
        o = self._o
        mx, my, mz = o.vec(m)
        outcome = self._eq().ahrs_mag(self._st, mx, my, mz, dt, self._field_norm, self._field_dip, self._field_az,
                                      self.tau_mag)
        if outcome == 1:
            self.mag_disturbed += 1
            self._mag_work = (("mag", 0),)
        elif outcome == 2:
            self._mag_work = (("mag", 1),)

    # --- outputs ---------------------------------------------------------------------------------------------
    def quaternion(self) -> Quat:
        """q = R_z(delta) (x) q_acc (x) q_gyr, normalised (what ``ahrs_euler`` turns into the angles)."""
        o = self._o
        half = 0.5 * self.delta
        return qnorm(qmul((o.cos(half), o.zero, o.zero, o.sin(half)), qmul(self.q_acc, self.q_gyr)), o=o)

    def attitude(self) -> Attitude:
        if not self._started:
            return Attitude(0.0, 0.0, 0.0, valid=False)
        roll, pitch, yaw = self._eq().ahrs_euler(self._st)
        return Attitude(float(roll * RAD), float(pitch * RAD), float(yaw * RAD), valid=True)

    def work(self) -> Work:
        """The quaternion (n = 4); ``updates``: the heading correction ``("mag", 1)`` on a magnetometer sample it
        took; ``gated``: ``("mag", 0)`` for one it skipped as disturbed (the field rotated into the 6D frame, its
        magnitude and dip compared). The strapdown, the low-passed inclination and the rest test run whenever
        ``predicted``."""
        mw = self._mag_work
        took = mw and mw[0][1] == 1
        return Work(self.name, 4, self._predicted, updates=mw if took else (), gated=() if took else mw,
                    precision=self._o.name)

    def speed_aided(self) -> bool:
        return self.speed_ms is not None

    def output(self) -> Attitude:
        return self.attitude()

    def set_yaw(self, yaw_deg: float) -> None:
        o = self._o
        _, _, yaw = self._eq().ahrs_euler(self._st)
        self.delta = o.remainder(self.delta + yaw_deg * DEG - yaw, TWO_PI)

    def use_kernels(self, k: Any) -> None:
        """Become a :class:`CompiledAhrs` (float64 only), the state carried into its array: the kernels compiled in
        the background while this one ran (the same equations, bit for bit: the run goes on as if compiled from
        its start)."""
        if type(self) is not Ahrs or self.dtype is not np.float64:
            return
        st = np.array(self._st, dtype=np.float64)
        self.__class__ = CompiledAhrs
        compiled = cast(CompiledAhrs, self)
        compiled._k = k
        compiled._st = st
        compiled._prm = np.array(self._prm, dtype=float)


class CompiledAhrs(Ahrs):
    """:class:`Ahrs` in float64 with its step compiled (:mod:`vimu.firmware_sim.kernels`: ``ahrs_advance``,
    ``ahrs_mag``, ``ahrs_euler``, the same source). ``Ahrs(...)`` is one when the kernels are there. The state
    lives in one float64 array."""

    def _new_state(self) -> None:
        if "_k" not in self.__dict__:
            self._k = kernels.load()
        assert self._k is not None
        self._st = np.zeros(AHRS_STATE)
        self._st[LP_DT] = -1.0
        self._prm = np.array(self._prm, dtype=float)

    def _eq(self) -> Any:
        return self._k


def _from_euler(phi: float, theta: float, psi: float, *, o: Arith = F64) -> Quat:
    cr, sr = math.cos(phi / 2), math.sin(phi / 2)
    cp, sp = math.cos(theta / 2), math.sin(theta / 2)
    cy, sy = math.cos(psi / 2), math.sin(psi / 2)
    f = o.f
    return (f(cr * cp * cy + sr * sp * sy), f(sr * cp * cy - cr * sp * sy), f(cr * sp * cy + sr * cp * sy),
            f(cr * cp * sy - sr * sp * cy))
