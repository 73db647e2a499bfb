r"""The Extended Kalman Filter of the thesis (sections 2.3, 3.2.2), shared by ``ekf-gps``, ``ekf-mag`` and
``ekf-gps-mag``: the model, its analytic Jacobians, the prediction and the two measurement updates.

State (eq. 2.6), optionally extended by gyro and accelerometer bias states (beyond the thesis):

    x = [v_N, v_E, v_D, phi, theta, psi (, b_gx, b_gy, b_gz) (, b_ax, b_ay, b_az)]

Inputs: the specific force ``f`` (m/s^2, body) and the body rates ``omega`` (rad/s), eq. 2.5.

Continuous model (eq. 2.6, with the biases as random walks):

    v_dot     = R(Theta)^T (f - b_a) + g,        g = [0, 0, g0]
    Theta_dot = M(Theta) (omega - b_g)                                              (eq. 2.2)

Discretised by forward Euler at the loop rate (eq. 3.4): ``x_k = x_{k-1} + dt f(x_{k-1}, u_k)``, with the
Jacobian (eqs. 2.20, 3.13 in discrete form)

    A_k = I + dt F,   F = [[0, dC/dTheta f_c, 0, -C], [0, d(M omega_c)/dTheta, -M, 0], [0 ...], [0 ...]]

where ``C = R(Theta)^T`` (body -> NED), ``f_c = f - b_a`` and ``omega_c = omega - b_g``. Prediction (eq. 3.7):
``P_k^- = A_k P_{k-1} A_k^T + Q_k``.

Measurements (eq. 2.3): GPS velocity ``y_1 = v + nu`` (H = [I 0]) and the magnetometer ``y_2 = R(Theta) m + nu``
with ``m`` the Earth field (NED, uT) and ``H = [0, d(R m)/dTheta, 0]`` (eq. 2.28's discrete form). Update
(eqs. 3.8-3.12): ``y~ = y - h(x^-)``, ``S = C P C^T + R``, ``K = P C^T S^-1``, ``x = x^- + K y~``,
``P = (I - K C) P^-`` (then symmetrised). Each update is gated: an innovation whose Mahalanobis distance
``y~^T S^-1 y~`` exceeds the 99.9 % chi-square bound (16.27 for three degrees of freedom) is rejected, and so is a
magnetometer sample whose magnitude is off the reference by more than 20 %. After a second of consecutive
rejections the filter, not the sensor, is off: the measurement is then taken with its noise inflated so that the
innovation sits on the gate (no lock-out, no jump). Without a velocity measurement for long (``ekf-mag``, a long GPS
outage) a velocity variance past (100 m/s)^2 forgets the velocity (:data:`VELOCITY_VARIANCE_MAX`).

Noise (how Q and R follow from the sensor figures): a white accelerometer noise of sigma_a (m/s^2 per sample)
enters the velocity as ``dt C w_a``, so ``Q_vv = dt^2 sigma_a^2 C C^T = (dt sigma_a)^2 I``; a gyro noise sigma_g
(rad/s per sample) enters the angles as ``dt M w_g``, so ``Q_TT = dt^2 sigma_g^2 M M^T``; quantisation adds
``LSB^2 / 12`` to each variance. The bias states walk with ``sigma_b sqrt(dt)`` per step. ``R_gps = sigma_v^2 I``,
``R_mag = (sigma_m^2 + LSB^2/12) I``. Every sigma is a configuration parameter (``ekf-*-noise``).
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from vimu.firmware_sim import equations, kernels
from vimu.firmware_sim.filters.arith import F64, Arith, arith
from vimu.firmware_sim.filters.base import Attitude, Filter, ImuSample, Work
from vimu.firmware_sim.filters.complementary import accel_angles
from vimu.firmware_sim.units import DEG, G0, RAD, wrap_deg

CHI2_3_999 = 16.27
MAG_MAGNITUDE_TOLERANCE = 0.20
#: after this long of consecutive rejections a measurement is taken de-weighted instead of rejected
REJECT_STREAK_S = 1.0
#: the yaw a moving bike starts from and is aided with: its GPS course (no sideslip to speak of)
COURSE_SIGMA = 2.0 * DEG
COURSE_MIN_SPEED = 5.0
CHI2_1_999 = 10.83
HALF_PI = 0.5 * math.pi
#: a motorbike's velocity is within +-100 m/s: a velocity variance beyond this says nothing more. Only an EKF
#: without a velocity measurement gets there (the thesis' ekf-mag after about 20 min: with nothing to observe them,
#: the velocities integrate the accelerometer-bias walk and their variance grows like t^3, 5e8 (m/s)^2 after 12 h,
#: where float32 (7 digits) can no longer hold the small variances beside it and P stops being positive definite),
#: or ekf-gps after a GPS outage of as long. The velocity is then forgotten: its rows and columns of P zeroed (no
#: correlation left) and its variances set to VELOCITY_VARIANCE_RESET. The attitude and the gyro bias never read
#: the velocity block unless a velocity is measured (A's attitude rows have no velocity columns, the magnetometer's
#: H neither), so ekf-mag's angles do not change.
VELOCITY_VARIANCE_MAX = 100.0 ** 2
VELOCITY_VARIANCE_RESET = 50.0 ** 2
#: ... checked once every this many predictions (a second at 100 Hz)
VELOCITY_CHECK_EVERY = 100


# --- the model (module functions: the filters, the tests and the observability tool share them) -----------------
def body_to_ned(phi: Any, theta: Any, psi: Any, *, o: Arith = F64) -> np.ndarray:
    """C = R(Theta)^T of eq. 2.4 (in the precision of ``o``)."""
    cos, sin = o.cos, o.sin
    cf, sf, ct, st, cp, sp = cos(phi), sin(phi), cos(theta), sin(theta), cos(psi), sin(psi)
    return np.array([
        [ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp],
        [ct * sp, sf * st * sp + cf * cp, cf * st * sp - sf * cp],
        [-st, sf * ct, cf * ct],
    ], dtype=o.dtype)


def dC_times(phi: float, theta: float, psi: float, f: np.ndarray) -> np.ndarray:
    """[dC/dphi f, dC/dtheta f, dC/dpsi f] as a 3x3 matrix (columns), the velocity row of F."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    fx, fy, fz = f
    d_phi = ((cf * st * cp + sf * sp) * fy + (-sf * st * cp + cf * sp) * fz,
             (cf * st * sp - sf * cp) * fy + (-sf * st * sp - cf * cp) * fz,
             cf * ct * fy - sf * ct * fz)
    d_theta = (-st * cp * fx + sf * ct * cp * fy + cf * ct * cp * fz,
               -st * sp * fx + sf * ct * sp * fy + cf * ct * sp * fz,
               -ct * fx - sf * st * fy - cf * st * fz)
    d_psi = (-ct * sp * fx + (-sf * st * sp - cf * cp) * fy + (-cf * st * sp + sf * cp) * fz,
             ct * cp * fx + (sf * st * cp - cf * sp) * fy + (cf * st * cp + sf * sp) * fz,
             0.0)
    return np.array([d_phi, d_theta, d_psi]).T


def euler_rates(phi: float, theta: float, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(M(Theta), M omega, d(M omega)/d[phi, theta, psi]) of eq. 2.2."""
    cf, sf, ct, st = math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta)
    tt, sec = st / ct, 1.0 / ct
    p, q, r = w
    m = np.array([[1.0, sf * tt, cf * tt], [0.0, cf, -sf], [0.0, sf * sec, cf * sec]])
    a = q * sf + r * cf
    b = q * cf - r * sf
    rates = np.array([p + a * tt, b, a * sec])
    d = np.array([
        [b * tt, a * sec * sec, 0.0],
        [-a, 0.0, 0.0],
        [b * sec, a * sec * tt, 0.0],
    ])
    return m, rates, d


def mag_model(phi: Any, theta: Any, psi: Any, m_ned: np.ndarray | tuple[Any, Any, Any], *, o: Arith = F64
              ) -> tuple[np.ndarray, np.ndarray]:
    """(h = R(Theta) m, dh/d[phi, theta, psi]) of eq. 2.3, R of eq. 2.4 (in the precision of ``o``)."""
    h, dh = _mag_model(phi, theta, psi, o.vec(m_ned) if isinstance(m_ned, np.ndarray) else m_ned, o)
    return np.array(h, dtype=o.dtype), np.array(dh, dtype=o.dtype)


def _mag_model(phi: Any, theta: Any, psi: Any, m_ned: Any, o: Arith
               ) -> tuple[tuple[Any, Any, Any], tuple[tuple[Any, Any, Any], ...]]:
    """:func:`mag_model` on scalars: h and the rows of dh (:func:`vimu.firmware_sim.equations.mag_model`)."""
    h0, h1, h2, *dh = equations.of(o).mag_model(phi, theta, psi, *m_ned)
    return (h0, h1, h2), (tuple(dh[0:3]), tuple(dh[3:6]), tuple(dh[6:9]))


def world_rotation(phi: float, theta: float, psi: float) -> np.ndarray:
    """E(Theta): the small world-frame (NED) rotation of a change of the ZYX Euler angles, ``delta = E dTheta``
    (columns: the roll axis R_z R_y e_x, the pitch axis R_z e_y, the yaw axis e_z). Invertible away from pitch
    +-90 deg; the attitude error in these coordinates is what the observability analysis reports."""
    ct, st, cp, sp = math.cos(theta), math.sin(theta), math.cos(psi), math.sin(psi)
    return np.array([[ct * cp, -sp, 0.0], [ct * sp, cp, 0.0], [-st, 0.0, 1.0]])


def inclination_variance(p_att: np.ndarray, theta: float) -> float:
    """Variance (rad^2) of the inclination, the angle between the true and the estimated vertical in body axes,
    from the Euler block of P: the body-axes down vector (-sin theta, sin phi cos theta, cos phi cos theta) moves
    by cos(theta) per radian of roll and by 1 per radian of pitch, in orthogonal directions, and not with yaw, so
    ``var = cos^2(theta) P_phiphi + P_thetatheta``. Heading-independent (unlike the roll variance, which a single
    unobservable direction fixed in the world shares out between roll and pitch as the heading turns)."""
    ct = math.cos(theta)
    return float(ct * ct * p_att[0, 0] + p_att[1, 1])


def field_null_axis(m_ned: np.ndarray) -> np.ndarray:
    """The attitude direction a magnetometer cannot see (thesis 2.4): a rotation about the field itself leaves
    ``R(Theta) m`` unchanged, for any trajectory and gyro (``R' = Exp(a m) R`` obeys the same kinematics). The unit
    rotation axis (NED), sign chosen with a positive down component."""
    m = np.asarray(m_ned, dtype=float)
    u = m / float(np.linalg.norm(m))
    return u if u[2] >= 0.0 else -u


#: an unobservable attitude axis whose horizontal part is below this (tilts the vertical by less than a tenth of
#: the angle about it) still leaves the inclination observable: only a vertical field (the magnetic poles) does
INCLINATION_SHARE_MIN = 0.1


def transition(x: np.ndarray, f: np.ndarray, w: np.ndarray, dt: float, n_bg: int, n_ba: int
               ) -> tuple[np.ndarray, np.ndarray]:
    """One forward-Euler step (eq. 3.4) and its Jacobian A_k (eq. 3.13) for a state of 6 + n_bg + n_ba."""
    n = 6 + n_bg + n_ba
    phi, theta, psi = float(x[3]), float(x[4]), float(x[5])
    w_c = w - x[6:9] if n_bg else w
    f_c = f - x[6 + n_bg:9 + n_bg] if n_ba else f
    c = body_to_ned(phi, theta, psi)
    m, rates, d_rates = euler_rates(phi, theta, w_c)
    x_new = x.copy()
    x_new[0:3] = x[0:3] + dt * (c @ f_c + np.array([0.0, 0.0, G0]))
    x_new[3:6] = x[3:6] + dt * rates
    a = np.eye(n)
    a[0:3, 3:6] += dt * dC_times(phi, theta, psi, f_c)
    a[3:6, 3:6] += dt * d_rates
    if n_bg:
        a[3:6, 6:9] = -dt * m
    if n_ba:
        a[0:3, 6 + n_bg:9 + n_bg] = -dt * c
    return x_new, a


def _f64(v: Any) -> np.ndarray:
    """``v`` as a contiguous, writeable float64 array (no copy when it is one): what the compiled kernels take
    (:func:`vimu.firmware_sim.kernels.as_f64`)."""
    return kernels.as_f64(v)


#: a start above this speed (m/s) levels on the accelerometer less the centripetal acceleration (eq. 2.1's omega x v)
INIT_COMPENSATION_MIN_SPEED = 3.0
#: the EKF levels on a sample whose (compensated) specific force is within this of 1 g, or after INIT_WAIT_MAX_S (s)
INIT_ACCEL_TOLERANCE_G = 0.1
INIT_WAIT_MAX_S = 3.0
INIT_STEADY_S = 0.4
INIT_STEADY_MS = 0.4

@dataclass
class EkfNoise:
    """Standard deviations, per sample at the loop rate (see the module docstring)."""

    accel_ms2: float = 0.001 * G0 * 2.0  # sensor white noise x2 for the unmodelled (low-pass, quantisation)
    gyro_rads: float = 0.05 * DEG * 2.0
    gps_ms: float = 0.1
    mag_ut: float = 0.3
    gyro_bias_rw: float = 0.002 * DEG  # rad/s per sqrt(s)
    accel_bias_rw: float = 0.0005 * G0  # m/s^2 per sqrt(s)
    init_gyro_bias: float = 0.2 * DEG
    init_accel_bias: float = 0.01 * G0


class Ekf(Filter):
    """The EKF core; a subclass says which updates it uses (``use_gps``, ``use_mag``). ``dtype``: the precision
    of the state, the covariance and every operation of the step (``np.float64``, or ``np.float32`` as on the
    MCU; :mod:`vimu.firmware_sim.filters.arith`)."""

    use_gps = False
    use_mag = False
    course_aiding = True
    #: the covariance update: (I - K H) P^-, symmetrised (not the Joseph form)
    joseph = False

    def __init__(self, noise: EkfNoise | None = None, mag_field_ned: np.ndarray | None = None,
                 gyro_bias: bool = True, accel_bias: bool = True, dtype: Any = np.float64) -> None:
        self._o = o = arith(dtype)
        self.dtype = o.dtype
        self.noise = noise if noise is not None else EkfNoise()
        self.m_ref = np.array(mag_field_ned if mag_field_ned is not None else (23.8, 1.5, 40.5), dtype=o.dtype)
        self._m_ref_s = tuple(o.vec(self.m_ref))
        self._m_ref_norm = o.f(np.linalg.norm(self.m_ref))
        self._field_axis = field_null_axis(self.m_ref)  # what the magnetometer cannot see: fixed with the field
        self._field_horizontal = math.hypot(float(self._field_axis[0]), float(self._field_axis[1]))
        self.n_bg = 3 if gyro_bias else 0
        self.n_ba = 3 if accel_bias else 0
        self.n = 6 + self.n_bg + self.n_ba
        self._w_pred = False
        self._w_up: tuple[tuple[str, int], ...] = ()
        self._w_gated: tuple[tuple[str, int], ...] = ()
        self._layout()
        #: the compiled step (:mod:`vimu.firmware_sim.kernels`; float64 only), or None: the numpy code below
        self._k = kernels.load() if self.dtype is np.float64 else None
        nz = self.noise
        #: kernels.ekf_step's parameters and its in/out flags
        self._prm = np.array([nz.accel_ms2, nz.gyro_rads, self.n_bg, self.n_ba, nz.gps_ms ** 2,
                              nz.mag_ut ** 2 + 0.042 ** 2 / 12, COURSE_SIGMA ** 2, nz.gps_ms, float(self._m_ref_norm),
                              MAG_MAGNITUDE_TOLERANCE, COURSE_MIN_SPEED, VELOCITY_VARIANCE_RESET,
                              *self._q_bias_rate_list], dtype=np.float64)
        self._io = np.zeros(13)
        self._none3 = np.zeros(3)
        self._ws = kernels.workspace(self.n)
        self.reset()

    def use_kernels(self, k: Any) -> None:
        """The compiled step from the next one on (float64; x, P and the counters are the same on both paths)."""
        if self._k is None and self.dtype is np.float64:
            self._k = k

    # --- life cycle ------------------------------------------------------------------------------------------
    def reset(self, attitude: Attitude | None = None) -> None:
        self.x = np.zeros(self.n, dtype=self.dtype)
        self.P = np.eye(self.n, dtype=self.dtype)
        self.initialised = False
        self._start = attitude
        self._init_wait_since: float | None = None
        self._init_speeds: deque[tuple[float, float]] = deque()
        self._in_motion = False
        self.yaw_known = False
        self.last_correction_t: float | None = None
        #: the last accepted correction of each kind ("gps", "mag"): which directions the EKF can currently see
        self.last_update_t: dict[str, float] = {}
        self.t = 0.0
        self.rejected = {"gps": 0, "mag": 0}
        self.accepted = {"gps": 0, "mag": 0}
        #: updates skipped because the innovation covariance was singular or the innovation not finite
        self.skipped: dict[str, int] = {}
        #: the state went non-finite and the filter started again (counted; survives the reset)
        self.resets = getattr(self, "resets", 0)
        self._streak = {"gps": 0, "mag": 0}
        self._period_s = {"gps": 0.1, "mag": 0.01}
        #: times the velocity was forgotten (its variance past VELOCITY_VARIANCE_MAX)
        self.velocity_resets = getattr(self, "velocity_resets", 0)
        self._check_in = VELOCITY_CHECK_EVERY

    def _initialise(self, s: ImuSample) -> None:
        o = self._o
        nz = self.noise
        ax, ay, az = o.vec(s.accel_g)
        # a start in motion (:meth:`start_in_motion`: the node's restart after a sensor fault): in a turn the
        # accelerometer reads the centripetal acceleration omega x v besides gravity, and levelling on it would read
        # the lean as upright; with the speed known (the wheel, else the fix) take it out first, v along body x
        speed = s.speed_ms if s.speed_ms is not None else (
            math.hypot(float(s.gps_vel[0]), float(s.gps_vel[1])) if s.gps_vel is not None else 0.0)
        if self._in_motion and speed > INIT_COMPENSATION_MIN_SPEED:
            _gx, gy, gz = (float(v) * DEG for v in s.gyro_dps)
            ay, az = ay - o.f(gz * speed / G0), az + o.f(gy * speed / G0)
        # braking or accelerating, the accelerometer reads more than gravity (0.85 g of braking levels to a 40 deg
        # pitch, and the magnetometer's heading with it off by 90): wait for a sample that reads about 1 g and,
        # once waiting, for a speed that has stayed within INIT_STEADY_MS for INIT_STEADY_S (the norm alone misses
        # the end of a braking: 0.27 g along x is 1.035 g in all); at most INIT_WAIT_MAX_S (a board whose
        # accelerometer is off by more would never start)
        norm = math.sqrt(float(ax) ** 2 + float(ay) ** 2 + float(az) ** 2)
        if self._start is None and self._in_motion:
            waiting = self._init_wait_since is not None
            steady = abs(norm - 1.0) <= INIT_ACCEL_TOLERANCE_G
            if s.speed_ms is not None or s.gps_vel is not None:
                self._init_speeds.append((s.t, speed))
                while self._init_speeds and s.t - self._init_speeds[0][0] > INIT_STEADY_S:
                    self._init_speeds.popleft()
                if waiting:
                    span = s.t - self._init_speeds[0][0]
                    seen = [v for _, v in self._init_speeds]
                    steady = steady and span >= 0.75 * INIT_STEADY_S and max(seen) - min(seen) <= INIT_STEADY_MS
            if not steady:
                if self._init_wait_since is None:
                    self._init_wait_since = s.t
                if s.t - self._init_wait_since < INIT_WAIT_MAX_S:
                    return
        phi, theta = accel_angles(ax, ay, az, o=o)
        psi, yaw_sigma = o.zero, math.pi
        if self._start is not None:
            phi, theta, psi = (o.f(self._start.roll * DEG), o.f(self._start.pitch * DEG),
                               o.f(self._start.yaw * DEG))
        if self.use_mag and s.mag_ut is not None:
            psi, yaw_sigma = self.mag_heading(s.mag_ut, phi, theta), 10 * DEG
            self.yaw_known = True
        v = np.zeros(3, dtype=self.dtype)
        v_sigma = 5.0
        if s.gps_vel is not None:
            v, v_sigma = o.array(s.gps_vel), nz.gps_ms * 3
            vn, ve, _ = o.vec(v)
            if not self.use_mag and o.hypot(vn, ve) > 3.0:  # a moving bike points where it goes
                psi, yaw_sigma = o.atan2(ve, vn), COURSE_SIGMA
                self.yaw_known = True
        self.x[0:3] = v
        self.x[3:6] = (phi, theta, psi)
        diag = [v_sigma ** 2] * 3 + [(5 * DEG) ** 2, (5 * DEG) ** 2, yaw_sigma ** 2]
        diag += [nz.init_gyro_bias ** 2] * self.n_bg + [nz.init_accel_bias ** 2] * self.n_ba
        self.P = np.diag(np.array(diag, dtype=self.dtype))
        self.initialised = True
        self._init_wait_since = None
        self.last_correction_t = s.t

    def start_in_motion(self) -> None:
        """The next start is in motion (the node's restart after its gyro's rates were wrong): the levelling takes
        the centripetal acceleration out and waits for a steady speed and about 1 g (the start at power-up, at
        rest, levels on the first sample, as the thesis' and the batch EKF's do)."""
        self._in_motion = not self.initialised

    def mag_heading(self, m: np.ndarray, phi: Any, theta: Any) -> Any:
        """Tilt-compensated heading: the yaw that makes R(Theta) m_ref point along the measured field."""
        o = self._o
        c = body_to_ned(phi, theta, o.zero, o=o)  # level the measurement
        h = o.vec(c @ o.array(m))
        mn, me, _ = self._m_ref_s
        return o.atan2(me, mn) - o.atan2(h[1], h[0])

    # --- the filter ------------------------------------------------------------------------------------------
    def step(self, sample: ImuSample, dt: float) -> Attitude:
        self.advance(sample, dt)
        return self.attitude()

    def advance(self, sample: ImuSample, dt: float) -> None:
        """The step without its output (:meth:`attitude`; the supervisor asks for it only when it outputs it)."""
        self.t = sample.t
        self._w_pred = False
        self._w_up = ()
        self._w_gated = ()
        if not self.initialised:
            # start when the aiding sensors have spoken: the first GPS fix (velocity, course) and magnetometer
            # sample (heading); until then the supervisor outputs the CF
            if (self.use_gps and sample.gps_vel is None) or (self.use_mag and sample.mag_ut is None):
                return
            self._initialise(sample)
            return
        if self._k is not None:
            self._advance_compiled(sample, dt)
            return
        o = self._o
        self.predict(sample, dt)
        self._w_pred = True
        if self.use_gps and sample.gps_vel is not None:
            v = o.array(sample.gps_vel)
            if not self.yaw_known:
                vn, ve, _ = o.vec(v)
                if o.hypot(vn, ve) > 3.0:
                    self.x[5] = o.atan2(ve, vn)
                    self.P[5, :] = 0.0
                    self.P[:, 5] = 0.0
                    self.P[5, 5] = COURSE_SIGMA ** 2
                    self.yaw_known = True
            self.update_velocity(v)
            if self.course_aiding:
                self.update_course(v)
        if self.use_mag and sample.mag_ut is not None:
            self.update_mag(o.array(sample.mag_ut))
        # one sum sees any nan or inf of x and P (a sum that overflows is as lost)
        if not (self._k.finite(self.x, self.P) if self._k is not None else math.isfinite(self.x.sum() + self.P.sum())):
            # a non-finite state cannot recover by itself: start again from the next sample (the supervisor
            # outputs its backup meanwhile), counted in ``resets``
            self.resets += 1
            self.reset()

    def _advance_compiled(self, sample: ImuSample, dt: float) -> None:
        """:meth:`advance`'s step in one compiled call (kernels.ekf_step: the same equations, the same order),
        its outcomes counted here as the numpy path counts them."""
        io = self._io
        assert self._k is not None
        gps, mag = sample.gps_vel, sample.mag_ut
        has_gps = self.use_gps and gps is not None
        has_mag = self.use_mag and mag is not None
        self._check_in -= 1
        due = not self._check_in
        if due:
            self._check_in = VELOCITY_CHECK_EVERY
        io[0:7] = (has_gps, has_mag, self.yaw_known, has_gps and self._deweight_allowed("gps"),
                   has_mag and self._deweight_allowed("mag"), self.course_aiding,
                   VELOCITY_VARIANCE_MAX if due else math.inf)
        self.x, self.P = _f64(self.x), _f64(self.P)
        self._k.ekf_step(self.x, self.P, self._A, _f64(sample.accel_g), _f64(sample.gyro_dps), float(dt), self._prm,
                         _f64(gps) if has_gps else self._none3, _f64(mag) if has_mag else self._none3, self.m_ref, io,
                         CHI2_3_999, CHI2_1_999, self._ws)
        self._w_pred = True
        if io[7]:
            self.velocity_resets += 1
        if has_gps:
            if io[8]:
                self.yaw_known = True
            self._outcome("gps", int(io[9]))
            course = io[10]
            if course == kernels.ACCEPTED:
                self._w_up += (("course", 1),)
            elif course == kernels.REJECTED:
                self.rejected["course"] = self.rejected.get("course", 0) + 1
                self._w_gated += (("course", 1),)
        if has_mag:
            self._outcome("mag", int(io[11]))
        if not io[12]:
            self.resets += 1
            self.reset()

    def work(self) -> Work:
        """The last step: the prediction (n x n), and the updates that ran or stopped at the gate."""
        return Work(self.name, self.n, self._w_pred, self._w_up, self._w_gated, self.joseph, self._o.name)

    def _layout(self) -> None:
        """A = I + dt F (its entries that are not always the identity's written by each prediction), Q, and the
        bias states' random-walk rates."""
        n = self.n
        self._A = np.eye(n, dtype=self.dtype)
        self._AT = self._A.T  # a view
        self._Q = np.zeros((n, n), dtype=self.dtype)
        nz = self.noise
        self._q_bias_rate_list = [nz.gyro_bias_rw ** 2] * self.n_bg + [nz.accel_bias_rw ** 2] * self.n_ba
        self._q_bias_rates = np.array(self._q_bias_rate_list, dtype=np.float64)

    def predict(self, s: ImuSample, dt: float) -> None:
        """Eq. 3.7: x^- = x + dt f(x, u), P^- = A P A^T + Q: x, A and Q from
        :func:`vimu.firmware_sim.equations.ekf_transition` (the one source of the model's equations, in this
        filter's precision), then the product; or the compiled kernel, in place (:mod:`vimu.firmware_sim.kernels`)."""
        k = self._k
        if k is not None:
            self.x, self.P = _f64(self.x), _f64(self.P)
            nz = self.noise
            k.ekf_predict(self.x, self.P, self._A, _f64(s.accel_g), _f64(s.gyro_dps), float(dt), nz.accel_ms2,
                          nz.gyro_rads, self._q_bias_rates, self.n_bg, self.n_ba, self._ws)
            self._velocity_check()
            return
        o = self._o
        nz = self.noise
        xl = o.vec(self.x)
        equations.of(o).ekf_transition(xl, self._A, self._Q, o.vec(s.accel_g), o.vec(s.gyro_dps), o.f(dt),
                                       nz.accel_ms2, nz.gyro_rads, self._q_bias_rate_list, self.n_bg, self.n_ba)
        self.x = o.pack(xl)
        pm = self._A.dot(self.P).dot(self._AT)
        pm += self._Q
        self.P = pm
        if abs(xl[4]) > HALF_PI:
            self._canonical()
        self._velocity_check()

    def _velocity_check(self) -> None:
        """Every VELOCITY_CHECK_EVERY predictions: a velocity variance past VELOCITY_VARIANCE_MAX forgets it."""
        self._check_in -= 1
        if not self._check_in:
            self._check_in = VELOCITY_CHECK_EVERY
            pm = self.P
            if pm[0, 0] > VELOCITY_VARIANCE_MAX or pm[1, 1] > VELOCITY_VARIANCE_MAX or pm[2, 2] > VELOCITY_VARIANCE_MAX:
                self.forget_velocity()

    def forget_velocity(self) -> None:
        """The velocity's rows and columns of P zeroed, its variances VELOCITY_VARIANCE_RESET (see
        VELOCITY_VARIANCE_MAX): P stays positive definite (a principal block of it beside a diagonal one)."""
        p = self.P
        p[0:3, :] = 0.0
        p[:, 0:3] = 0.0
        p[0, 0] = p[1, 1] = p[2, 2] = VELOCITY_VARIANCE_RESET
        self.velocity_resets += 1

    def _canonical(self) -> None:
        """Keep the Euler angles canonical (:func:`vimu.firmware_sim.equations.canonical`): roll and yaw in
        [-pi, pi], pitch in [-pi/2, pi/2], the covariance's pitch row and column following."""
        equations.of(self._o).canonical(self.x, self.P)

    def _update(self, y0: Any, y1: Any, y2: Any, ph: np.ndarray, hph: list[Any], r: float, kind: str) -> bool:
        """Update (eqs. 3.8-3.12) with the innovation ``y~ = (y0, y1, y2)``, ``ph = P H^T`` (n x 3) and ``hph =
        H P H^T`` (its 9 entries row by row): S, its inverse, the gate and the de-weighting from the one source
        (:func:`vimu.firmware_sim.equations.gate3`, in this filter's precision), then K = P H^T S^-1,
        x = x^- + K y~, P = (I - K H) P^- (= P^- - K (P H^T)^T), symmetrised; counted as the compiled update."""
        outcome, _, a, b, c, d, e, f, g, h, i = equations.of(self._o).gate3(
            *hph, y0, y1, y2, r, CHI2_3_999, self._deweight_allowed(kind))
        if not self._outcome(kind, outcome):
            return False
        # K = P H^T S^-1 and K y~ = P H^T (S^-1 y~) in one product: P H^T [S^-1 | S^-1 y~]
        kk = ph.dot(self._o.pack([a, b, c, a * y0 + b * y1 + c * y2, d, e, f, d * y0 + e * y1 + f * y2,
                                  g, h, i, g * y0 + h * y1 + i * y2]).reshape(3, 4))
        self.x = self.x + kk[:, 3]
        p = self.P - kk[:, 0:3].dot(ph.T)
        p = p + p.T  # symmetrised: 0.5 (P + P^T) (a new array: p += p.T would copy p.T first)
        p *= 0.5
        self.P = p
        self._canonical()
        return True

    def _outcome(self, kind: str, outcome: int) -> bool:
        """A compiled update's outcome (:mod:`vimu.firmware_sim.kernels`) counted as :meth:`_update` counts."""
        if outcome == kernels.ACCEPTED or outcome == kernels.DEWEIGHTED:
            if outcome == kernels.DEWEIGHTED:
                self.rejected[kind] += 1
            self._streak[kind] = 0
            self.accepted[kind] += 1
            self.last_correction_t = self.t
            self.last_update_t[kind] = self.t
            self._w_up += ((kind, 3),)
            return True
        if outcome == kernels.REJECTED or outcome == kernels.DEWEIGHT_SKIPPED:
            self.rejected[kind] += 1
            self._streak[kind] += 1
        if outcome == kernels.SKIPPED or outcome == kernels.DEWEIGHT_SKIPPED:
            self.skipped[kind] = self.skipped.get(kind, 0) + 1
        if outcome == kernels.MAGNITUDE:
            self.rejected[kind] += 1
            self._w_gated += ((kind, 0),)
        else:
            self._w_gated += ((kind, 3),)
        return False

    def _deweight_allowed(self, kind: str) -> bool:
        """Whether a rejection now would complete REJECT_STREAK_S of them (the measurement is then de-weighted)."""
        return (self._streak[kind] + 1) * self._period_s[kind] >= REJECT_STREAK_S

    def speed_aided(self) -> bool:
        """A GPS velocity accepted in the last second: the velocity states carry the ride's accelerations."""
        last = self.last_update_t.get("gps")
        return self.use_gps and last is not None and self.t - last <= 1.0

    def update_velocity(self, v: np.ndarray) -> bool:
        """GPS velocity update, H = [I 0] (eqs. 3.8-3.12)."""
        k = self._k
        if k is not None:
            outcome, _ = k.ekf_update_velocity(self.x, self.P, _f64(v), self.noise.gps_ms ** 2, CHI2_3_999,
                                               self._deweight_allowed("gps"), self._ws)
            return self._outcome("gps", outcome)
        o = self._o
        vn, ve, vd = o.vec(v)
        xn, xe, xd = o.vec(self.x[0:3])
        p = self.P
        return self._update(vn - xn, ve - xe, vd - xd, p[:, 0:3], o.vec(p[0:3, 0:3]), self.noise.gps_ms ** 2, "gps")

    def update_course(self, v: np.ndarray) -> bool:
        """Beyond the thesis: a motorbike goes where it points (its sideslip is a degree or two), so above
        ``COURSE_MIN_SPEED`` the GPS course is a measurement of the yaw, H = [0 0 0 0 0 1 0 ...], with variance
        ``COURSE_SIGMA^2 + (sigma_v / speed)^2``. It resolves the roll-yaw ambiguity of an accelerating straight."""
        o = self._o
        vn, ve, _ = o.vec(v)
        k = self._k
        if k is not None:
            outcome = k.ekf_update_course(self.x, self.P, vn, ve, COURSE_SIGMA ** 2, self.noise.gps_ms,
                                          COURSE_MIN_SPEED, CHI2_1_999, self._ws)
            return self._course_outcome(outcome)
        p = self.P
        outcome, y, s_ = equations.of(o).course_gate(vn, ve, o.f(self.x[5]), o.f(p[5, 5]), COURSE_SIGMA ** 2,
                                                     self.noise.gps_ms, COURSE_MIN_SPEED, CHI2_1_999)
        if not self._course_outcome(outcome):
            return False
        ph = p[:, 5].copy()
        kg = ph / s_
        self.x = self.x + kg * y
        p = p - np.outer(kg, ph)
        p = p + p.T  # symmetrised: 0.5 (P + P^T)
        p *= 0.5
        self.P = p
        self._canonical()
        return True

    def _course_outcome(self, outcome: int) -> bool:
        """A course update's outcome (equations.course_gate's) counted; whether it is taken."""
        if outcome == kernels.ACCEPTED:
            self._w_up += (("course", 1),)
            return True
        if outcome == kernels.REJECTED:
            self.rejected["course"] = self.rejected.get("course", 0) + 1
            self._w_gated += (("course", 1),)
        return False

    def update_mag(self, m: np.ndarray) -> bool:
        """Magnetometer update, h = R(Theta) m_ref; skipped when |m| is off |m_ref| by more than 20 %."""
        k = self._k
        if k is not None:
            outcome, _ = k.ekf_update_mag(self.x, self.P, _f64(m), self.m_ref, self.noise.mag_ut ** 2 + 0.042 ** 2 / 12,
                                          CHI2_3_999, self._deweight_allowed("mag"), float(self._m_ref_norm),
                                          MAG_MAGNITUDE_TOLERANCE, self._ws)
            return self._outcome("mag", outcome)
        o = self._o
        ref = self._m_ref_norm
        mx, my, mz = o.vec(m)
        if abs(o.sqrt(mx * mx + my * my + mz * mz) - ref) > MAG_MAGNITUDE_TOLERANCE * ref:
            self.rejected["mag"] += 1
            self._w_gated += (("mag", 0),)
            return False
        phi, theta, psi = o.vec(self.x[3:6])
        (h0, h1, h2), dh = _mag_model(phi, theta, psi, self._m_ref_s, o)
        r = self.noise.mag_ut ** 2 + 0.042 ** 2 / 12
        dh_a = o.pack([*dh[0], *dh[1], *dh[2]]).reshape(3, 3)  # H = [0 dh 0]
        ph = self.P[:, 3:6].dot(dh_a.T)
        return self._update(mx - h0, my - h1, mz - h2, ph, o.vec(dh_a.dot(ph[3:6])), r, "mag")

    # --- outputs ---------------------------------------------------------------------------------------------
    def attitude(self) -> Attitude:
        phi, theta, psi = self._o.vec(self.x[3:6])
        return Attitude(wrap_deg(float(phi * RAD)), float(theta * RAD), wrap_deg(float(psi * RAD)),
                        valid=self.initialised)

    def roll_variance_deg2(self) -> float:
        return float(self.P[3, 3]) * RAD * RAD

    def inclination_variance_deg2(self) -> float:
        """:func:`inclination_variance` of the current P, deg^2."""
        return inclination_variance(self.P[3:6, 3:6], float(self.x[4])) * RAD * RAD

    def unobservable_attitude_axis(self, t: float, window_s: float) -> np.ndarray | None:
        """The attitude direction the corrections accepted in the last ``window_s`` cannot reveal, as a unit
        rotation axis (NED); None when every direction is seen; ``nan`` x3 when no correction came at all.

        The structure of the measurements (thesis 2.4; ``vimu.analysis.observability`` computes the same
        numerically from the model, eqs. 2.6 and 2.3): a velocity measurement reaches the attitude through the
        accelerometer (the ``dC/dTheta f`` block of eq. 2.20), which reveals every rotation but the one about the
        specific force, i.e. the vertical (the yaw) while the vehicle does not accelerate horizontally; the
        magnetometer reveals every rotation but the one about the field (:func:`field_null_axis`); both together
        all three. Without a velocity measurement (the thesis' ``ekf-mag``) the velocities are unobservable, the
        accelerometer never corrects the attitude, and the rotation about the field, which tilts the vertical by
        ``|m_h| / |m|`` of its angle (0.5 at Bologna, 0.36 on the BROAD trials), is never corrected: the
        inclination then comes from nothing but the prior and the gyro."""
        seen = {k for k, tk in self.last_update_t.items() if t - tk <= window_s}
        if "gps" in seen and "mag" in seen:
            return None
        if "gps" in seen:
            return np.array([0.0, 0.0, 1.0])
        if "mag" in seen:
            return self._field_axis.copy()
        return np.full(3, math.nan)

    def inclination_observable(self, t: float, window_s: float) -> bool:
        """Whether the recent corrections can reveal the vertical (see :meth:`unobservable_attitude_axis`): its
        unobservable axis, if any, is (near) vertical, so that a rotation about it does not tilt the vertical."""
        # :meth:`unobservable_attitude_axis` without its arrays (this runs every step): a recent velocity update
        # leaves at most the vertical unseen, a magnetometer update alone the field's axis, none everything
        lu = self.last_update_t
        tg = lu.get("gps")
        if tg is not None and t - tg <= window_s:
            return True
        tm = lu.get("mag")
        return tm is not None and t - tm <= window_s and self._field_horizontal < INCLINATION_SHARE_MIN
