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

3. **Rest and gyro bias**: at rest (the gyro within 2 deg/s and the accelerometer within 0.05 g of their 1 s means,
   the rates under 3 deg/s, the specific force within 0.02 g of 1 g and no speed, for ``rest_s`` = 1.5 s: a long
   steady corner is as steady as a rest, but it turns, reads 1/cos(lean) g and moves) the bias follows the
   low-passed gyro with a 1 s time constant (a rest is the one time the gyro reads its bias alone).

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
from vimu.firmware_sim.units import DEG, G0, RAD

Quat = tuple[Any, Any, Any, Any]  #: scalars of the filter's precision
#: a rest: rates below the gyro's zero-rate offset (BMI160 datasheet: +-3 deg/s), |f| within 0.02 g of 1 g (a
#: balanced turn at 11 deg of lean reads 1.02 g), no speed above 0.5 m/s
REST_MAX_RATE = 3.0 * DEG
REST_NORM_TOL_G = 0.02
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


def to_down(x: Any, y: Any, z: Any, *, o: Arith = F64) -> Quat:
    """The smallest rotation taking the direction (x, y, z) onto (0, 0, 1)."""
    n = o.sqrt(x * x + y * y + z * z)
    if not n > 0.0:
        return (o.one, o.zero, o.zero, o.zero)
    x, y, z = x / n, y / n, z / n
    w2 = 0.5 * (1.0 + z)
    if w2 < 1e-12:  # pointing straight up: any horizontal axis
        return (o.zero, o.one, o.zero, o.zero)
    w = o.sqrt(w2)
    return (w, 0.5 * y / w, -0.5 * x / w, o.zero)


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


class _Butter2:
    """Second-order Butterworth low-pass with cut-off sqrt(2) / (2 pi tau) (VQF's choice), per axis, transposed
    direct form II; started at steady state on its first input."""

    def __init__(self, tau_s: float, o: Arith = F64) -> None:
        self.tau = tau_s
        self.dt = -1.0
        self._o = o
        self.s: list[list[Any]] | None = None

    def _coefficients(self, dt: float) -> None:
        """The coefficients (computed in double, then held in the filter's precision: constants of a rate)."""
        dt = float(dt)
        fc = math.sqrt(2.0) / (2.0 * math.pi * self.tau)
        c = math.tan(math.pi * fc * dt)
        d = c * c + math.sqrt(2.0) * c + 1.0
        b0 = c * c / d
        f = self._o.f
        self.b = (f(b0), f(2 * b0), f(b0))
        self.a = (f(2 * (c * c - 1.0) / d), f((1.0 - math.sqrt(2.0) * c + c * c) / d))
        self.dt = dt

    def __call__(self, x: tuple[Any, Any, Any], dt: float) -> tuple[Any, Any, Any]:
        if abs(dt - self.dt) > 1e-3 * max(dt, 1e-9):
            self._coefficients(dt)
        b0, b1, b2 = self.b
        a1, a2 = self.a
        x0, x1, x2 = x
        if self.s is None:
            self.s = [[v * (1.0 - b0), v * (b2 - a2)] for v in x]
        s0, s1, s2 = self.s
        y0 = b0 * x0 + s0[0]
        s0[0] = b1 * x0 - a1 * y0 + s0[1]
        s0[1] = b2 * x0 - a2 * y0
        y1 = b0 * x1 + s1[0]
        s1[0] = b1 * x1 - a1 * y1 + s1[1]
        s1[1] = b2 * x1 - a2 * y1
        y2 = b0 * x2 + s2[0]
        s2[0] = b1 * x2 - a1 * y2 + s2[1]
        s2[1] = b2 * x2 - a2 * y2
        return y0, y1, y2


class Ahrs(Filter):
    name = "ahrs"
    code = 4

    def __new__(cls, *args: Any, **kwargs: Any) -> "Ahrs":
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
        if self.field is not None:
            n, e, d = (float(v) for v in self.field)
            self._field_norm = o.f(math.sqrt(n * n + e * e + d * d))
            self._field_dip = o.f(math.atan2(d, math.hypot(n, e)))
            self._field_az = o.f(math.atan2(e, n))
        self.reset()

    def reset(self, attitude: Attitude | None = None) -> None:
        o = self._o
        self.q_gyr: Quat = (o.one, o.zero, o.zero, o.zero)
        self.q_acc: Quat = (o.one, o.zero, o.zero, o.zero)
        self.delta = o.zero
        self.heading_known = False
        self.bias = [o.zero, o.zero, o.zero]
        self._lp = _Butter2(self.tau_acc, o)
        self._rest_lp_g: list[Any] | None = None
        self._rest_lp_a: list[Any] | None = None
        self._rest_t = o.zero
        self.at_rest = False
        self.speed_ms: Any = None
        self._speed_t: float | None = None
        self._speed_source: str | None = None
        self.accel_long = o.zero
        self.mag_disturbed = 0
        self._started = False
        self._start = attitude
        self._predicted = False
        self._mag_work: tuple[tuple[str, int], ...] = ()

    # --- the filter ----------------------------------------------------------------------------------------------
    def step(self, sample: ImuSample, dt: float) -> Attitude:
        self.advance(sample, dt)
        return self.attitude()

    def advance(self, sample: ImuSample, dt: float) -> None:
        """The step without its output (an EKF's backup: the angles are needed only in a fallback)."""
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
        self._rest(gx, gy, gz, fx, fy, fz, dt)
        bias = self.bias
        wx, wy, wz = gx - bias[0], gy - bias[1], gz - bias[2]
        ux, uy, uz = -fx, -fy, -fz
        if self.speed_ms:  # the linear acceleration of the ride, dv/dt x + omega x (v, 0, 0), in g
            v = self.speed_ms / G0
            ux += self.accel_long / G0
            uy += wz * v
            uz -= wy * v
        if not self._started:
            self._started = True
            self.q_acc = to_down(ux, uy, uz, o=o)
            if self._start is not None:
                self.q_acc = _from_euler(self._start.roll * DEG, self._start.pitch * DEG, 0.0, o=o)
                self.delta = o.f(self._start.yaw * DEG)
                self.heading_known = True
            self._lp((ux, uy, uz), dt)
        else:
            self._predicted = True
            # 1. strapdown: q_gyr = qnorm(q_gyr (x) dq) (qmul and qnorm written out: this runs every cycle, also
            # as an EKF's backup)
            sqrt = o.sqrt
            half = 0.5 * dt
            ang = sqrt(wx * wx + wy * wy + wz * wz) * half
            if ang > 1e-12:
                k = o.sin(ang) / (ang / half)
                bw, bx, by, bz = o.cos(ang), wx * k, wy * k, wz * k
            else:
                bw, bx, by, bz = o.one, wx * half, wy * half, wz * half
            aw, ax, ay, az = self.q_gyr
            qw = aw * bw - ax * bx - ay * by - az * bz
            qx = aw * bx + ax * bw + ay * bz - az * by
            qy = aw * by - ax * bz + ay * bw + az * bx
            qz = aw * bz + ax * by - ay * bx + az * bw
            n = sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
            if n > 0.0 and isfinite(n):
                qw, qx, qy, qz = qw / n, qx / n, qy / n, qz / n
            else:
                qw, qx, qy, qz = o.one, o.zero, o.zero, o.zero
            self.q_gyr = (qw, qx, qy, qz)
            # 2. inclination: the down direction low-passed in the gyro's frame (qrot(q_gyr, u)), brought onto the
            # down axis
            tx, ty, tz = 2 * (qy * uz - qz * uy), 2 * (qz * ux - qx * uz), 2 * (qx * uy - qy * ux)
            lx, ly, lz = self._lp((ux + qw * tx + qy * tz - qz * ty, uy + qw * ty + qz * tx - qx * tz,
                                   uz + qw * tz + qx * ty - qy * tx), dt)
            # q_acc = qnorm(to_down(e) (x) q_acc), e = qrot(q_acc, l), written out (to_down's z component is 0)
            bw, bx, by, bz = self.q_acc
            tx, ty, tz = 2 * (by * lz - bz * ly), 2 * (bz * lx - bx * lz), 2 * (bx * ly - by * lx)
            ex = lx + bw * tx + by * tz - bz * ty
            ey = ly + bw * ty + bz * tx - bx * tz
            ez = lz + bw * tz + bx * ty - by * tx
            n = sqrt(ex * ex + ey * ey + ez * ez)
            if n > 0.0:
                w2 = 0.5 * (1.0 + ez / n)
                if w2 >= 1e-12:
                    aw = sqrt(w2)
                    ax, ay = 0.5 * (ey / n) / aw, -0.5 * (ex / n) / aw
                    qw = aw * bw - ax * bx - ay * by
                    qx = aw * bx + ax * bw + ay * bz
                    qy = aw * by - ax * bz + ay * bw
                    qz = aw * bz + ax * by - ay * bx
                else:  # pointing straight up: to_down's half turn about x
                    qw, qx, qy, qz = -bx, bw, -bz, by
                n = sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
                if n > 0.0 and isfinite(n):
                    self.q_acc = (qw / n, qx / n, qy / n, qz / n)
                else:
                    self.q_acc = (o.one, o.zero, o.zero, o.zero)
        # 4. heading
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

    def _rest(self, gx: Any, gy: Any, gz: Any, fx: Any, fy: Any, fz: Any, dt: Any) -> None:
        """Rest detection and, at rest, the gyro bias."""
        o = self._o
        k = min(o.one, dt / 1.0)
        if self._rest_lp_g is None or self._rest_lp_a is None:
            self._rest_lp_g, self._rest_lp_a = [gx, gy, gz], [fx, fy, fz]
            return
        lg, la = self._rest_lp_g, self._rest_lp_a
        lg[0] += k * (gx - lg[0])
        lg[1] += k * (gy - lg[1])
        lg[2] += k * (gz - lg[2])
        la[0] += k * (fx - la[0])
        la[1] += k * (fy - la[1])
        la[2] += k * (fz - la[2])
        sqrt = o.sqrt
        d0, d1, d2 = gx - lg[0], gy - lg[1], gz - lg[2]
        dg = sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        d0, d1, d2 = fx - la[0], fy - la[1], fz - la[2]
        da = sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        # a steady corner is steady too: its rates and specific force hold for seconds. What tells a rest from it:
        # the rates within the gyro's offset (BMI160: +-3 deg/s), a specific force of 1 g (a balanced turn at phi
        # reads 1/cos phi), and no speed when one is known
        norm = sqrt(fx * fx + fy * fy + fz * fz)
        still = (dg < 2.0 * DEG and da < 0.05 and sqrt(gx * gx + gy * gy + gz * gz) < REST_MAX_RATE
                 and abs(norm - 1.0) < REST_NORM_TOL_G and not (self.speed_ms or 0.0) > REST_MAX_SPEED)
        self._rest_t = self._rest_t + dt if still else o.zero
        self.at_rest = bool(self._rest_t >= self.rest_s)
        if self.at_rest:
            b = self.bias
            b[0] += k * (lg[0] - b[0])
            b[1] += k * (lg[1] - b[1])
            b[2] += k * (lg[2] - b[2])

    def _mag(self, m: object, dt: Any) -> None:
        """Section 4, the heading: :func:`vimu.firmware_sim.equations.ahrs_heading` in this filter's precision."""
        o = self._o
        mx, my, mz = o.vec(m)
        outcome, delta = equations.of(o).ahrs_heading(*self.q_acc, *self.q_gyr, mx, my, mz, dt, self.delta,
                                                      self.heading_known, self._field_norm, self._field_dip,
                                                      self._field_az, self.tau_mag)
        if outcome == 1:
            self.mag_disturbed += 1
            self._mag_work = (("mag", 0),)
        elif outcome == 2:
            self._mag_work = (("mag", 1),)
            self.delta, self.heading_known = delta, True

    # --- outputs ---------------------------------------------------------------------------------------------
    def quaternion(self) -> Quat:
        o = self._o
        half = 0.5 * self.delta
        return qnorm(qmul((o.cos(half), o.zero, o.zero, o.sin(half)), qmul(self.q_acc, self.q_gyr)), o=o)

    def attitude(self) -> Attitude:
        if not self._started:
            return Attitude(0.0, 0.0, 0.0, valid=False)
        roll, pitch, yaw = euler(self.quaternion(), o=self._o)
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
        _, _, yaw = euler(self.quaternion(), o=o)
        self.delta = o.remainder(self.delta + yaw_deg * DEG - yaw, TWO_PI)

    def use_kernels(self, k: Any) -> None:
        """Become a :class:`CompiledAhrs` (float64 only), the state moved into its array: the kernels compiled in
        the background while this one ran (the same equations, bit for bit: the run goes on as if compiled from
        its start)."""
        if type(self) is not Ahrs or self.dtype is not np.float64:
            return
        d = self.__dict__
        moved = {name: d.pop(name) for name in ("q_gyr", "q_acc", "delta", "heading_known", "bias", "_rest_t",
                                                 "at_rest", "_started")}
        lp, rest_g, rest_a = d.pop("_lp"), d.pop("_rest_lp_g"), d.pop("_rest_lp_a")
        self.__class__ = CompiledAhrs
        compiled = cast(CompiledAhrs, self)
        compiled._new_state(k)
        for name, value in moved.items():
            setattr(self, name, value)
        st = compiled._st
        st[kernels.LP_DT] = lp.dt
        if lp.dt != -1.0:
            st[kernels.LP_B:kernels.LP_B + 3] = lp.b
            st[kernels.LP_A:kernels.LP_A + 2] = lp.a
        if lp.s is not None:
            st[kernels.LP_S:kernels.LP_S + 6] = [v for axis in lp.s for v in axis]
            st[kernels.LP_PRIMED] = 1.0
        if rest_g is not None and rest_a is not None:
            st[kernels.REST_G:kernels.REST_G + 3] = rest_g
            st[kernels.REST_A:kernels.REST_A + 3] = rest_a
            st[kernels.REST_PRIMED] = 1.0


class _Slot:
    """A scalar of CompiledAhrs' state array as an attribute (``kind``: float or bool)."""

    def __init__(self, index: int, kind: type = float) -> None:
        self.index, self.kind = index, kind

    def __get__(self, obj: Any, owner: Any = None) -> Any:
        return self.kind(obj._st[self.index])

    def __set__(self, obj: Any, value: Any) -> None:
        obj._st[self.index] = float(value)


class _Slots:
    """``size`` consecutive scalars of the state array as a tuple (``kind`` list: a list)."""

    def __init__(self, index: int, size: int, kind: type = tuple) -> None:
        self.index, self.size, self.kind = index, size, kind

    def __get__(self, obj: Any, owner: Any = None) -> Any:
        return self.kind(obj._st[self.index:self.index + self.size].tolist())

    def __set__(self, obj: Any, value: Any) -> None:
        obj._st[self.index:self.index + self.size] = [float(v) for v in value]


class CompiledAhrs(Ahrs):
    """:class:`Ahrs` in float64 with its step compiled (:mod:`vimu.firmware_sim.kernels`, ``ahrs_advance``,
    ``ahrs_mag``, ``ahrs_euler``: the same equations, sections 1-5 above). ``Ahrs(...)`` is one when the kernels are
    there. The state lives in one array (its layout in :mod:`~vimu.firmware_sim.kernels`); the attributes of
    :class:`Ahrs` read and write it."""

    q_gyr = _Slots(kernels.Q_GYR, 4)
    q_acc = _Slots(kernels.Q_ACC, 4)
    delta = _Slot(kernels.DELTA)
    heading_known = _Slot(kernels.HEADING_KNOWN, bool)
    bias = _Slots(kernels.BIAS, 3, list)
    _rest_t = _Slot(kernels.REST_T)
    at_rest = _Slot(kernels.AT_REST, bool)
    _started = _Slot(kernels.STARTED, bool)

    def reset(self, attitude: Attitude | None = None) -> None:
        self._new_state(self._k if "_k" in self.__dict__ else kernels.load())
        super().reset(attitude)

    def _new_state(self, k: Any) -> None:
        assert k is not None
        self._st = np.zeros(kernels.AHRS_STATE)
        self._st[kernels.LP_DT] = -1.0
        self._prm = np.array([self.rest_s, self.tau_acc, REST_MAX_RATE, REST_NORM_TOL_G, REST_MAX_SPEED], dtype=float)
        self._k = k

    def advance(self, sample: ImuSample, dt: float) -> None:
        self._predicted = False
        self._mag_work = ()
        fx, fy, fz = sample.accel_g.tolist() if isinstance(sample.accel_g, np.ndarray) else map(float, sample.accel_g)
        gx, gy, gz = sample.gyro_dps.tolist() if isinstance(sample.gyro_dps, np.ndarray) else map(float, sample.gyro_dps)
        gx, gy, gz = gx * DEG, gy * DEG, gz * DEG
        isfinite = math.isfinite
        if not (isfinite(fx) and isfinite(fy) and isfinite(fz) and isfinite(gx) and isfinite(gy) and isfinite(gz)
                and dt > 0.0 and isfinite(dt)):
            return  # nothing usable this cycle: hold
        dt = min(float(dt), 1.0)
        self._update_speed(sample)
        first = not self._st[kernels.STARTED]
        speed = self.speed_ms
        self._predicted = self._k.ahrs_advance(self._st, fx, fy, fz, gx, gy, gz, dt,
                                               math.nan if speed is None else float(speed), float(self.accel_long),
                                               self._prm)
        if first and self._start is not None:
            self.q_acc = _from_euler(self._start.roll * DEG, self._start.pitch * DEG, 0.0)
            self.delta = self._start.yaw * DEG
            self.heading_known = True
        if self.use_mag and sample.mag_ut is not None:
            m = sample.mag_ut
            mx, my, mz = m.tolist() if isinstance(m, np.ndarray) else map(float, m)  # type: ignore[attr-defined]
            took = self._k.ahrs_mag(self._st, mx, my, mz, dt, float(self._field_norm), float(self._field_dip),
                                    float(self._field_az), float(self.tau_mag))
            if took == 1:
                self.mag_disturbed += 1
                self._mag_work = (("mag", 0),)
            elif took == 2:
                self._mag_work = (("mag", 1),)

    def attitude(self) -> Attitude:
        if not self._st[kernels.STARTED]:
            return Attitude(0.0, 0.0, 0.0, valid=False)
        roll, pitch, yaw = self._k.ahrs_euler(self._st)
        return Attitude(roll * RAD, pitch * RAD, yaw * RAD, valid=True)


def _from_euler(phi: float, theta: float, psi: float, *, o: Arith = F64) -> Quat:
    cr, sr = math.cos(phi / 2), math.sin(phi / 2)
    cp, sp = math.cos(theta / 2), math.sin(theta / 2)
    cy, sy = math.cos(psi / 2), math.sin(psi / 2)
    f = o.f
    return (f(cr * cp * cy + sr * sp * sy), f(sr * cp * cy - cr * sp * sy), f(cr * sp * cy + sr * cp * sy),
            f(cr * cp * sy - sr * sp * cy))
