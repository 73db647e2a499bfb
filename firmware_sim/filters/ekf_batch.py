"""The EKF of :mod:`vimu.firmware_sim.filters.ekf`, vectorised over N independent filters (Monte Carlo studies).

The same equations, in the same order (prediction eq. 3.7 with A_k of eq. 3.13; GPS velocity, GPS course and
magnetometer updates eqs. 3.8-3.12 with their gates and the de-weighting after a rejection streak), on arrays with a
leading axis of N: ``x`` (N, n), ``P`` (N, n, n). A test runs it beside the scalar filter on the same inputs and
finds the same states. With the compiled kernels (:mod:`vimu.firmware_sim.kernels`) a step is the scalar filter's
compiled step (``ekf_step``) run on each of the N filters in one call (``ekf_batch_step``), the counting here.
"""
from __future__ import annotations

import math

import numpy as np

from vimu.firmware_sim import equations, kernels
from vimu.firmware_sim.filters import ekf as _ekf
from vimu.firmware_sim.filters.ekf import (CHI2_1_999, CHI2_3_999, COURSE_MIN_SPEED, COURSE_SIGMA,
                                           MAG_MAGNITUDE_TOLERANCE, REJECT_STREAK_S, EkfNoise)
from vimu.firmware_sim.units import DEG

TWO_PI = 2 * np.pi


def _wrap(a: np.ndarray) -> np.ndarray:
    """As math.remainder(a, 2 pi): to [-pi, pi]."""
    return a - TWO_PI * np.round(a / TWO_PI)


def _sym(p: np.ndarray) -> np.ndarray:
    """0.5 (P + P^T) of (N, n, n), bit for bit: the transpose copied contiguous first (an add across a transposed view
    runs strided and costs more than the copy)."""
    out = np.ascontiguousarray(p.transpose(0, 2, 1))
    out += p
    out *= 0.5
    return out


class BatchEkf:
    """N independent EKFs stepped at once (Monte Carlo studies): the scalar filter's equations
    (:mod:`~vimu.firmware_sim.equations`) on rows of N."""
    def __init__(self, n_filters: int, noise: EkfNoise | None = None, use_gps: bool = True, use_mag: bool = False,
                 gyro_bias: bool = True, accel_bias: bool = True, mag_field_ned: np.ndarray | None = None,
                 course_aiding: bool = True) -> None:
        self.N = n_filters
        self.noise = noise if noise is not None else EkfNoise()
        self.use_gps, self.use_mag, self.course_aiding = use_gps, use_mag, course_aiding
        self.n_bg = 3 if gyro_bias else 0
        self.n_ba = 3 if accel_bias else 0
        self.n = 6 + self.n_bg + self.n_ba
        self.m_ref = np.array(mag_field_ned if mag_field_ned is not None else (23.8, 1.5, 40.5), dtype=float)
        self._layout()
        self.x = np.zeros((self.N, self.n))
        self.P = np.tile(np.eye(self.n), (self.N, 1, 1))
        self.initialised = False
        self.streak = {"gps": np.zeros(self.N, dtype=int), "mag": np.zeros(self.N, dtype=int)}
        self.period_s = {"gps": 0.1, "mag": 0.01}
        self.rejected = {"gps": 0, "mag": 0, "course": 0}
        #: the compiled step (:mod:`vimu.firmware_sim.kernels`), or None: the numpy code below
        self._k = kernels.load()
        nz = self.noise
        self._prm = np.array([nz.accel_ms2, nz.gyro_rads, self.n_bg, self.n_ba, nz.gps_ms ** 2,
                              nz.mag_ut ** 2 + 0.042 ** 2 / 12, COURSE_SIGMA ** 2, nz.gps_ms,
                              float(np.linalg.norm(self.m_ref)), MAG_MAGNITUDE_TOLERANCE, COURSE_MIN_SPEED,
                              _ekf.VELOCITY_VARIANCE_RESET, *self._q_bias.tolist()])
        self._io = np.zeros((self.N, 13))
        self._a_scratch = np.eye(self.n)
        self._none = np.zeros((self.N, 3))
        self._ws = kernels.workspace(self.n)

    # --- initialisation (as Ekf._initialise) -----------------------------------------------------------------
    def initialise(self, accel_g: np.ndarray, gps_vel: np.ndarray | None = None, mag_ut: np.ndarray | None = None
                   ) -> None:
        nz = self.noise
        ax, ay, az = accel_g[:, 0], accel_g[:, 1], accel_g[:, 2]
        phi = np.arctan2(-ay, -az)
        theta = np.arctan2(ax, -(ay * np.sin(phi) + az * np.cos(phi)))
        psi = np.zeros(self.N)
        yaw_var = np.full(self.N, np.pi ** 2)
        self.yaw_known = np.zeros(self.N, dtype=bool)
        if self.use_mag and mag_ut is not None:
            psi = self._mag_heading(mag_ut, phi, theta)
            yaw_var[:] = (10 * DEG) ** 2
            self.yaw_known[:] = True
        v = np.zeros((self.N, 3))
        v_var = np.full(self.N, 25.0)
        if gps_vel is not None:
            v = gps_vel.copy()
            v_var[:] = (nz.gps_ms * 3) ** 2
            if not self.use_mag:
                moving = np.hypot(v[:, 0], v[:, 1]) > 3.0
                psi = np.where(moving, np.arctan2(v[:, 1], v[:, 0]), psi)
                yaw_var = np.where(moving, COURSE_SIGMA ** 2, yaw_var)
                self.yaw_known |= moving
        self.x[:, 0:3] = v
        self.x[:, 3], self.x[:, 4], self.x[:, 5] = phi, theta, psi
        diag = np.zeros((self.N, self.n))
        diag[:, 0:3] = v_var[:, None]
        diag[:, 3:5] = (5 * DEG) ** 2
        diag[:, 5] = yaw_var
        diag[:, 6:6 + self.n_bg] = nz.init_gyro_bias ** 2
        diag[:, 6 + self.n_bg:] = nz.init_accel_bias ** 2
        self.P = np.einsum("ni,ij->nij", diag, np.eye(self.n))
        self.initialised = True

    def _mag_heading(self, m: np.ndarray, phi: np.ndarray, theta: np.ndarray) -> np.ndarray:
        cf, sf, ct, st = np.cos(phi), np.sin(phi), np.cos(theta), np.sin(theta)
        mx, my, mz = m[:, 0], m[:, 1], m[:, 2]
        hn = ct * mx + sf * st * my + cf * st * mz
        he = cf * my - sf * mz
        return np.arctan2(self.m_ref[1], self.m_ref[0]) - np.arctan2(he, hn)

    # --- the filter ------------------------------------------------------------------------------------------
    def step(self, accel_g: np.ndarray, gyro_dps: np.ndarray, dt: float, gps_vel: np.ndarray | None = None,
             mag_ut: np.ndarray | None = None) -> None:
        if not self.initialised:
            if (self.use_gps and gps_vel is None) or (self.use_mag and mag_ut is None):
                return  # as Ekf.step: start with the first aiding
            self.initialise(accel_g, gps_vel, mag_ut)
            return
        if self._k is not None:
            self._step_compiled(accel_g, gyro_dps, dt, gps_vel, mag_ut)
            return
        self.predict(accel_g, gyro_dps, dt)
        if self.use_gps and gps_vel is not None:
            start = ~self.yaw_known & (np.hypot(gps_vel[:, 0], gps_vel[:, 1]) > 3.0)
            if start.any():  # as Ekf.step: a moving bike's yaw starts from its course
                self.x[start, 5] = np.arctan2(gps_vel[start, 1], gps_vel[start, 0])
                self.P[start, 5, :] = 0.0
                self.P[start, :, 5] = 0.0
                self.P[start, 5, 5] = COURSE_SIGMA ** 2
                self.yaw_known |= start
            self.update_velocity(gps_vel)
            if self.course_aiding:
                self.update_course(gps_vel)
        if self.use_mag and mag_ut is not None:
            self.update_mag(mag_ut)

    def _step_compiled(self, accel_g: np.ndarray, gyro_dps: np.ndarray, dt: float, gps_vel: np.ndarray | None,
                       mag_ut: np.ndarray | None) -> None:
        """:meth:`step` through kernels.ekf_batch_step, its outcomes counted as :meth:`_update3` counts them."""
        io = self._io
        assert self._k is not None
        has_gps = self.use_gps and gps_vel is not None
        has_mag = self.use_mag and mag_ut is not None
        io[:, 0], io[:, 1], io[:, 2] = has_gps, has_mag, self.yaw_known
        io[:, 5], io[:, 6] = self.course_aiding, math.inf
        io[:, 3] = has_gps and ((self.streak["gps"] + 1) * self.period_s["gps"] >= REJECT_STREAK_S)
        io[:, 4] = has_mag and ((self.streak["mag"] + 1) * self.period_s["mag"] >= REJECT_STREAK_S)
        f64 = kernels.as_f64
        self.x, self.P = f64(self.x), f64(self.P)
        self._k.ekf_batch_step(self.x, self.P, self._a_scratch, f64(accel_g), f64(gyro_dps), float(dt), self._prm,
                               f64(gps_vel) if has_gps else self._none, f64(mag_ut) if has_mag else self._none,
                               self.m_ref, io, _ekf.CHI2_3_999, _ekf.CHI2_1_999, self._ws)
        if has_gps:
            self.yaw_known |= io[:, 8] != 0.0
            self._count("gps", io[:, 9])
            self.rejected["course"] += int(np.count_nonzero(io[:, 10] == kernels.REJECTED))
        if has_mag:
            self._count("mag", io[:, 11])
            self.rejected["mag"] += int(np.count_nonzero(io[:, 11] == kernels.MAGNITUDE))

    def _count(self, kind: str, outcome: np.ndarray) -> None:
        """The rejections and the streaks of one update's outcomes (kernels' codes) over the N filters."""
        over = (outcome == kernels.REJECTED) | (outcome == kernels.DEWEIGHTED) | (outcome == kernels.DEWEIGHT_SKIPPED)
        taken = (outcome == kernels.ACCEPTED) | (outcome == kernels.DEWEIGHTED)
        self.rejected[kind] += int(np.count_nonzero(over))
        streak = self.streak[kind]
        self.streak[kind] = np.where(taken, 0, np.where(over, streak + 1, streak))

    def _layout(self) -> None:
        """A's first six rows and Q, per filter along a last axis of N (what ekf_transition writes on rows of N;
        A's entries it does not write keep the identity's), and the bias states' random-walk rates."""
        n, N = self.n, self.N
        self._a_rows = np.repeat(np.eye(n)[:6, :, None], N, axis=2)
        self._q_rows = np.zeros((n, n, N))
        nz = self.noise
        self._q_bias = np.array([nz.gyro_bias_rw ** 2] * self.n_bg + [nz.accel_bias_rw ** 2] * self.n_ba)

    def predict(self, accel_g: np.ndarray, gyro_dps: np.ndarray, dt: float) -> None:
        """The scalar filter's prediction (eq. 3.7): x^-, A's entries and Q from the one source of the model,
        :func:`vimu.firmware_sim.equations.ekf_transition`, run on rows of N (``x.T``: ``x[3]`` the N rolls), then
        the product. A = I + dt F differs from the identity only in its first six rows A_S (velocity and angles):
        A P A^T = [[A_S P A_S^T, A_S P_R], [P_R^T A_S^T, P_RR]] (R: the bias states), two products of (6, n) rows
        instead of two dense (n, n) ones, P_RR left in place."""
        n = self.n
        xt = np.ascontiguousarray(self.x.T)
        q = self._q_rows
        equations.UFUNC.ekf_transition(xt, self._a_rows, q, accel_g.T, gyro_dps.T, dt, self.noise.accel_ms2,
                                       self.noise.gyro_rads, self._q_bias.tolist(), self.n_bg, self.n_ba)
        a = np.ascontiguousarray(self._a_rows.transpose(2, 0, 1))  # (N, 6, n)
        p = self.P
        ap = np.matmul(a, p)  # (N, 6, n): A_S P
        pss = np.matmul(ap, a.transpose(0, 2, 1))
        if n > 6:
            p[:, 6:, :6] = ap[:, :, 6:].transpose(0, 2, 1)
        pss += q[:6, :6].transpose(2, 0, 1)
        ap[:, :, :6] = pss
        p[:, :6, :] = ap  # the first six rows of each matrix: one contiguous run each
        for i in range(6, n):
            p[:, i, i] += q[i, i]
        self.x = np.ascontiguousarray(xt.T)
        self.P = p

    def _update3(self, y: np.ndarray, h: np.ndarray | None, cols: slice, r: float, kind: str,
                 valid: np.ndarray | None = None) -> None:
        """Eqs. 3.8-3.12 on the N filters: S, its inverse, the gate and the de-weighting from the scalar filter's
        one source (:func:`vimu.firmware_sim.equations.gate3` on rows of N), counted as the compiled step counts;
        then K = P H^T S^-1, x += K y~, P -= K (P H^T)^T, symmetrised, on the filters that took it."""
        p = self.P
        # contiguous operands throughout: numpy's stacked matmul on strided views takes a slow path
        ph = np.ascontiguousarray(p[:, :, cols]) if h is None else \
            np.matmul(np.ascontiguousarray(p[:, :, cols]), np.ascontiguousarray(h.transpose(0, 2, 1)))
        hph = ph[:, cols, :] if h is None else np.matmul(h, ph[:, cols, :])
        allow = (self.streak[kind] + 1) * self.period_s[kind] >= REJECT_STREAK_S
        outcome, _, *s_inv = equations.UFUNC.gate3(*hph.reshape(self.N, 9).T, *y.T, r, CHI2_3_999, allow)
        if valid is not None:
            outcome = np.where(valid, outcome, kernels.MAGNITUDE)
        self._count(kind, outcome)
        taken = (outcome == kernels.ACCEPTED) | (outcome == kernels.DEWEIGHTED)
        k = np.matmul(ph, np.stack(s_inv, axis=1).reshape(self.N, 3, 3))
        ky = np.matmul(k, y[:, :, None])[:, :, 0]
        x = self.x + np.where(taken[:, None], ky, 0.0)
        x[:, 3] = _wrap(x[:, 3])
        x[:, 5] = _wrap(x[:, 5])
        self.x = x
        kph = np.matmul(k, np.ascontiguousarray(ph.transpose(0, 2, 1)))
        if not taken.all():
            kph[~taken] = 0.0
        self.P = _sym(p - kph)

    def update_velocity(self, v: np.ndarray) -> None:
        self._update3(v - self.x[:, 0:3], None, slice(0, 3), self.noise.gps_ms ** 2, "gps")

    def update_course(self, v: np.ndarray) -> None:
        """The course update (:func:`vimu.firmware_sim.equations.course_gate` on rows of N), H = e_psi."""
        outcome, y, s = equations.UFUNC.course_gate(v[:, 0], v[:, 1], self.x[:, 5], self.P[:, 5, 5], COURSE_SIGMA ** 2,
                                                    self.noise.gps_ms, COURSE_MIN_SPEED, CHI2_1_999)
        self.rejected["course"] += int(np.count_nonzero(outcome == kernels.REJECTED))
        accept = outcome == kernels.ACCEPTED
        ph = self.P[:, :, 5].copy()
        k = ph / s[:, None]
        x = self.x + np.where(accept, y, 0.0)[:, None] * k
        x[:, 3] = _wrap(x[:, 3])
        x[:, 5] = _wrap(x[:, 5])
        self.x = x
        kph = k[:, :, None] * ph[:, None, :]
        if not accept.all():
            kph[~accept] = 0.0
        self.P = _sym(self.P - kph)

    def update_mag(self, m: np.ndarray) -> None:
        ref = float(np.linalg.norm(self.m_ref))
        valid = np.abs(np.linalg.norm(m, axis=1) - ref) <= MAG_MAGNITUDE_TOLERANCE * ref
        self.rejected["mag"] += int(np.sum(~valid))
        x = self.x
        h0, h1, h2, *rows = equations.UFUNC.mag_model(x[:, 3], x[:, 4], x[:, 5], *self.m_ref.tolist())  # eq. 2.3
        h = np.stack((h0, h1, h2), axis=1)
        dh = np.stack(rows, axis=1).reshape(self.N, 3, 3)
        r = self.noise.mag_ut ** 2 + 0.042 ** 2 / 12
        self._update3(m - h, dh, slice(3, 6), r, "mag", valid)

    def angles_deg(self) -> np.ndarray:
        return np.degrees(self.x[:, 3:6])
