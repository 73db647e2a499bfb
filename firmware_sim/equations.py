r"""The filters' and sensors' equations, each written once: plain functions on numpy arrays and scalars, in the
subset of Python that numba compiles. One source, three bindings of the same code (:func:`bind`):

* compiled (float64): :mod:`vimu.firmware_sim._jit` hands every function here to ``numba.njit``
  (:mod:`vimu.firmware_sim.kernels` loads them; their cache is keyed by this file's hash);
* :data:`F64`, uncompiled float64 (``VIMU_JIT=0``, no numba): the same functions on Python floats and ``math``;
* :data:`UFUNC`, uncompiled with numpy's ufuncs: float32 scalars (the MCU's single precision,
  :mod:`vimu.firmware_sim.filters.arith`: every operation rounds to float32 under NEP 50) and rows of N filters
  (:class:`~vimu.firmware_sim.filters.ekf_batch.BatchEkf` passes ``x.T``, so that ``x[3]`` is the N rolls).

A binding replaces the module's elementary functions (``cos``, ``sqrt``, ``remainder``, ...) in the functions'
globals; nothing else differs, so a change here is one edit for every path. Every path runs the model, the
magnetometer model, the update's gate (:func:`gate3`, :func:`course_gate`: branch-free, so rows of N too) and the
whole ahrs step (on a list of scalars uncompiled, an array compiled). What stays per path is the covariance products
of the EKF (A P A^T, K = P H^T S^-1, P - K (P H^T)^T): compiled as loops over A's and H's nonzero entries; the numpy
paths as ``dot``/``matmul`` (the same matrix expression: run uncompiled, the loops would be Python loops over n^2
entries each update, and numba's ``@`` takes neither a stack of N nor float32 scalars). A test keeps the paths within
1e-9 deg on the ride.
"""
from __future__ import annotations

import math
from math import asin, atan2, copysign, cos, hypot, isfinite, nan, pi, sin, sqrt
from types import FunctionType, SimpleNamespace
from typing import Any

import numpy as np
from numpy import rint

from vimu.firmware_sim.kernel_state import (ACCEPTED, AT_REST, B_DRIFT, B_DRIFTING, B_FS, B_LPA, B_LPG, B_NOISY, B_OFF,
                                            B_PRIMED, B_SENS, B_SIGMA, B_Z, BIAS, DELTA, DEWEIGHT_SKIPPED, DEWEIGHTED,
                                            HEADING_KNOWN, LP_A, LP_B, LP_DT, LP_PRIMED, LP_S, MAGNITUDE, Q_ACC, Q_GYR,
                                            REJECTED, REST_A, REST_G, REST_PRIMED, REST_T, SKIPPED, STARTED)
from vimu.firmware_sim.units import DEG as _DEG
from vimu.firmware_sim.units import G0 as _G0
from vimu.firmware_sim.units import RAD as _RAD

_PI = pi
_TWO_PI = 2.0 * pi
_HALF_PI = 0.5 * pi
#: the ahrs' rest bias is the mean of the rest's gyro over this long at most (the noise averaged, a drift followed)
_REST_MEMORY_S = 20.0



def remainder(x: float, y: float) -> float:
    """IEEE remainder (remainder): x - y rint(x / y), to [-y/2, y/2]."""
    return x - y * rint(x / y)


def canonical(x: Any, p: Any) -> None:
    """Ekf._canonical: roll and yaw in [-pi, pi], pitch in [-pi/2, pi/2] ((phi + pi, pi - theta, psi + pi) is
    the same attitude; the covariance's pitch row and column change sign)."""
    phi, theta, psi = x[3], x[4], x[5]
    if abs(theta) <= _HALF_PI and abs(phi) <= _PI and abs(psi) <= _PI:
        return
    theta = remainder(theta, _TWO_PI)
    x[4] = theta
    if abs(theta) > _HALF_PI:
        x[3] = remainder(phi + _PI, _TWO_PI)
        x[4] = copysign(_PI, theta) - theta
        x[5] = remainder(psi + _PI, _TWO_PI)
        n = x.shape[0]
        for j in range(n):
            p[4, j] = -p[4, j]
        for i in range(n):
            p[i, 4] = -p[i, 4]
    else:
        x[3] = remainder(phi, _TWO_PI)
        x[5] = remainder(psi, _TWO_PI)


def ekf_transition(x: Any, a: Any, q: Any, accel_g: Any, gyro_dps: Any, dt: Any, sigma_a: float, sigma_g: float,
                   q_bias: Any, n_bg: int, n_ba: int) -> None:
    r"""The EKF's model discretised (eqs. 2.2, 2.4-2.6, 3.4, 3.13), in place: ``x^- = x + dt f(x, u)``,
    ``A = I + dt F`` (the entries that are not always the identity's written into ``a``; the others keep theirs),
    and ``Q`` (its nonzero entries written into ``q``). With ``C = R(Theta)^T`` (body -> NED),
    ``f_c = f - b_a``, ``omega_c = omega - b_g``:

        v_dot     = C f_c + [0, 0, g0]                           (eq. 2.6)
        Theta_dot = M(Theta) omega_c                             (eq. 2.2)
        F = [[0, dC/dTheta f_c, 0, -C], [0, d(M omega_c)/dTheta, -M, 0], [0 ...], [0 ...]]      (eq. 3.13)
        Q = (dt sigma_a)^2 I on v,  dt^2 sigma_g^2 M M^T on Theta,  q_bias dt on the biases

    roll and yaw wrapped to [-pi, pi] (:func:`remainder`). ``q_bias``: the bias states' random-walk rates
    (variance per second). Every path runs this one function: compiled (:func:`ekf_predict`), float64 and float32
    scalars, and the batch filter on rows of N (``x[i]``, ``a[i, j]``, ``q[i, j]`` arrays of N)."""
    p_, q_, r_ = gyro_dps[0] * _DEG, gyro_dps[1] * _DEG, gyro_dps[2] * _DEG
    fx, fy, fz = accel_g[0] * _G0, accel_g[1] * _G0, accel_g[2] * _G0
    if n_bg:
        p_, q_, r_ = p_ - x[6], q_ - x[7], r_ - x[8]
    ia = 6 + n_bg
    if n_ba:
        fx, fy, fz = fx - x[ia], fy - x[ia + 1], fz - x[ia + 2]
    phi, theta, psi = x[3], x[4], x[5]
    cf, sf, ct, st = cos(phi), sin(phi), cos(theta), sin(theta)
    cp, sp = cos(psi), sin(psi)
    c11, c12, c13 = ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp
    c21, c22, c23 = ct * sp, sf * st * sp + cf * cp, cf * st * sp - sf * cp
    c31, c32, c33 = -st, sf * ct, cf * ct
    tt, sec = st / ct, 1.0 / ct
    a_ = q_ * sf + r_ * cf
    b_ = q_ * cf - r_ * sf
    cfn = c11 * fx + c12 * fy + c13 * fz
    cfe = c21 * fx + c22 * fy + c23 * fz
    u = sf * fy + cf * fz
    g_ = -st * fx + ct * u
    x[0] += dt * cfn
    x[1] += dt * cfe
    x[2] += dt * (c31 * fx + c32 * fy + c33 * fz + _G0)
    x[3] = remainder(phi + dt * (p_ + a_ * tt), _TWO_PI)
    x[4] = theta + dt * b_
    x[5] = remainder(psi + dt * a_ * sec, _TWO_PI)
    # A = I + dt F (eq. 3.13): dC/dTheta f, I + d(M omega)/dTheta, -M, -C
    a[0, 3] = dt * (c13 * fy - c12 * fz)
    a[0, 4] = dt * cp * g_
    a[0, 5] = -dt * cfe
    a[1, 3] = dt * (c23 * fy - c22 * fz)
    a[1, 4] = dt * sp * g_
    a[1, 5] = dt * cfn
    a[2, 3] = dt * (c33 * fy - c32 * fz)
    a[2, 4] = dt * (-ct * fx - st * u)
    a[3, 3] = 1.0 + dt * b_ * tt
    a[3, 4] = dt * a_ * sec * sec
    a[4, 3] = -dt * a_
    a[5, 3] = dt * b_ * sec
    a[5, 4] = dt * a_ * sec * tt
    m12, m13, m22, m23, m32, m33 = sf * tt, cf * tt, cf, -sf, sf * sec, cf * sec
    if n_bg:
        a[3, 6] = -dt
        a[3, 7] = -dt * m12
        a[3, 8] = -dt * m13
        a[4, 7] = -dt * m22
        a[4, 8] = -dt * m23
        a[5, 7] = -dt * m32
        a[5, 8] = -dt * m33
    if n_ba:
        a[0, ia], a[0, ia + 1], a[0, ia + 2] = -dt * c11, -dt * c12, -dt * c13
        a[1, ia], a[1, ia + 1], a[1, ia + 2] = -dt * c21, -dt * c22, -dt * c23
        a[2, ia], a[2, ia + 1], a[2, ia + 2] = -dt * c31, -dt * c32, -dt * c33
    # Q: (dt sigma_a)^2 I on the velocities, dt^2 sigma_g^2 M M^T on the angles, the bias walks
    qa = (dt * sigma_a) ** 2
    qg = (dt * sigma_g) ** 2
    q[0, 0] = qa
    q[1, 1] = qa
    q[2, 2] = qa
    q[3, 3] = qg * (1.0 + m12 * m12 + m13 * m13)
    q[4, 4] = qg * (m22 * m22 + m23 * m23)
    q[5, 5] = qg * (m32 * m32 + m33 * m33)
    q[3, 4] = qg * (m12 * m22 + m13 * m23)
    q[3, 5] = qg * (m12 * m32 + m13 * m33)
    q[4, 5] = qg * (m22 * m32 + m23 * m33)
    q[4, 3], q[5, 3], q[5, 4] = q[3, 4], q[3, 5], q[4, 5]
    for i in range(6, 6 + n_bg + n_ba):
        q[i, i] = q_bias[i - 6] * dt


def ekf_predict(x: Any, p: Any, a: Any, accel_g: Any, gyro_dps: Any, dt: float, sigma_a: float, sigma_g: float,
                q_bias: Any, n_bg: int, n_ba: int, ws: Any) -> float:
    """Eq. 3.7 compiled: :func:`ekf_transition`, then ``P^- = A P A^T + Q`` in place over A's nonzero entries
    (the numpy paths: the same product with ``dot``); ``ws`` the scratch space (kernels.workspace). Returns the
    new pitch."""
    n = x.shape[0]
    q = ws[19 * n + 36:19 * n + 36 + n * n].reshape((n, n))
    ekf_transition(x, a, q, accel_g, gyro_dps, dt, sigma_a, sigma_g, q_bias, n_bg, n_ba)
    ia = 6 + n_bg
    # A = I + dt F differs from the identity only in its first six rows (velocity and angles), A_S: with R the
    # rest (the bias states), A P A^T = [[A_S P A_S^T, (A_S P)_R], [., P_RR]]: T = A_S P (6 x n), then its 6 x 6
    # block T A_S^T, the bias columns T_R as they are, P_RR untouched (the lower triangle mirrored at the end)
    # A_S's nonzero entries are where A = I + dt F has them by construction: a velocity row i has its own
    # diagonal, the angle columns (dC/dTheta f) and the accelerometer-bias columns (-C); an angle row the angle
    # columns (I + d(M omega)/dTheta) and the gyro-bias columns (-M). T = A_S P over those columns (ascending,
    # the loop over j innermost: vectorised), then T A_S^T likewise
    t = ws[0:6 * n].reshape((6, n))
    for i in range(3):
        a0, a3, a4, a5 = a[i, i], a[i, 3], a[i, 4], a[i, 5]
        for j in range(n):
            t[i, j] = a0 * p[i, j] + a3 * p[3, j] + a4 * p[4, j] + a5 * p[5, j]
        if n_ba:
            b0, b1, b2 = a[i, ia], a[i, ia + 1], a[i, ia + 2]
            for j in range(n):
                t[i, j] = t[i, j] + b0 * p[ia, j] + b1 * p[ia + 1, j] + b2 * p[ia + 2, j]
    for i in range(3, 6):
        a3, a4, a5 = a[i, 3], a[i, 4], a[i, 5]
        for j in range(n):
            t[i, j] = a3 * p[3, j] + a4 * p[4, j] + a5 * p[5, j]
        if n_bg:
            b0, b1, b2 = a[i, 6], a[i, 7], a[i, 8]
            for j in range(n):
                t[i, j] = t[i, j] + b0 * p[6, j] + b1 * p[7, j] + b2 * p[8, j]
    for i in range(6):
        for j in range(i, 6):
            if j < 3:
                s = t[i, j] * a[j, j] + t[i, 3] * a[j, 3] + t[i, 4] * a[j, 4] + t[i, 5] * a[j, 5]
                if n_ba:
                    s = s + t[i, ia] * a[j, ia] + t[i, ia + 1] * a[j, ia + 1] + t[i, ia + 2] * a[j, ia + 2]
            else:
                s = t[i, 3] * a[j, 3] + t[i, 4] * a[j, 4] + t[i, 5] * a[j, 5]
                if n_bg:
                    s = s + t[i, 6] * a[j, 6] + t[i, 7] * a[j, 7] + t[i, 8] * a[j, 8]
            p[i, j] = s
        for j in range(6, n):
            p[i, j] = t[i, j]
    for i in range(6):
        for j in range(i, 6):
            p[i, j] += q[i, j]
    for i in range(6, n):
        p[i, i] += q[i, i]
    for i in range(6):
        for j in range(i + 1, n):
            p[j, i] = p[i, j]
    if abs(x[4]) > _HALF_PI:
        canonical(x, p)
    return x[4]


def num(v: float) -> Any:
    """A constant stored as state, in the binding's precision (``Arith.f``: a float32 ahrs' state stays float32)."""
    return v


def select(c: Any, a: Any, b: Any) -> Any:
    """``a`` where ``c``, else ``b`` (both evaluated): a branch the batch's rows take elementwise (``np.where``)."""
    return a if c else b


def inv3(a: Any, b: Any, c: Any, d: Any, e: Any, f: Any, g: Any, h: Any, i: Any) -> tuple[Any, ...]:
    """(ok, the nine entries of [[a, b, c], [d, e, f], [g, h, i]]^-1 row by row) by cofactors; ok False when it is
    singular, not finite, or (an innovation covariance must be positive definite) has a determinant or a
    diagonal entry <= 0 (the entries are then meaningless)."""
    co_a, co_b, co_c = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * co_a + b * co_b + c * co_c
    ok = isfinite(det) & (det > 1e-300) & (a > 0.0) & (e > 0.0) & (i > 0.0)
    k = 1.0 / select(ok, det, 1.0)
    return (ok, co_a * k, (c * h - b * i) * k, (b * f - c * e) * k,
            co_b * k, (a * i - c * g) * k, (c * d - a * f) * k,
            co_c * k, (b * g - a * h) * k, (a * e - b * d) * k)


def gate3(s00: Any, s01: Any, s02: Any, s10: Any, s11: Any, s12: Any, s20: Any, s21: Any, s22: Any, y0: Any,
          y1: Any, y2: Any, r: Any, gate: float, allow: Any) -> tuple[Any, ...]:
    r"""Eqs. 3.8-3.10's scalar part, for one 3-vector measurement with noise ``R = r I``: ``S = H P H^T + R``
    (``s..`` the entries of H P H^T), ``S^-1`` (:func:`inv3`), the Mahalanobis distance ``d2 = y~^T S^-1 y~``
    and the 99.9 % gate on it: beyond ``gate`` the measurement is REJECTED, or, when ``allow`` (a rejection streak
    of REJECT_STREAK_S), taken DEWEIGHTED with its noise inflated so that the innovation sits on the gate:
    ``S' = S + (d2 / gate - 1) r I``. SKIPPED: S singular or y~ not finite. Returns (outcome, d2, the nine entries
    of the S^-1 the gain takes, row by row). Branch-free (:func:`select`): the batch runs it on rows of N."""
    ok, i00, i01, i02, i10, i11, i12, i20, i21, i22 = inv3(s00 + r, s01, s02, s10, s11 + r, s12, s20, s21, s22 + r)
    d2 = (y0 * (i00 * y0 + i01 * y1 + i02 * y2) + y1 * (i10 * y0 + i11 * y1 + i12 * y2)
          + y2 * (i20 * y0 + i21 * y1 + i22 * y2))
    fin = ok & isfinite(d2) & (d2 >= 0.0)
    over = d2 > gate
    dw = fin & over & allow
    extra = select(dw, (d2 / gate - 1.0) * r, 0.0)
    ok2, j00, j01, j02, j10, j11, j12, j20, j21, j22 = inv3(s00 + r + extra, s01, s02, s10, s11 + r + extra, s12,
                                                            s20, s21, s22 + r + extra)
    outcome = select(fin, select(over, select(allow, select(ok2, DEWEIGHTED, DEWEIGHT_SKIPPED), REJECTED), ACCEPTED),
                     SKIPPED)
    return (outcome, d2, select(dw, j00, i00), select(dw, j01, i01), select(dw, j02, i02), select(dw, j10, i10),
            select(dw, j11, i11), select(dw, j12, i12), select(dw, j20, i20), select(dw, j21, i21),
            select(dw, j22, i22))


def course_gate(vn: Any, ve: Any, psi: Any, p_psi: Any, sigma2: float, sigma_v: float, min_speed: float,
                gate: float) -> tuple[Any, Any, Any]:
    """The GPS course as a yaw measurement (Ekf.update_course), its scalar part: below ``min_speed`` no course
    (-1); the innovation ``y~ = wrap(atan2(v_E, v_N) - psi)``, ``s = P_psipsi + sigma_c^2 + (sigma_v / speed)^2``
    (``sigma2`` = sigma_c^2), REJECTED when ``y~^2 / s`` exceeds ``gate`` (chi-square, one degree of freedom),
    else ACCEPTED. Returns (outcome, y~, s). Branch-free: the batch's rows too."""
    speed = hypot(vn, ve)
    moving = speed >= min_speed
    s = p_psi + (sigma2 + (sigma_v / select(moving, speed, 1.0)) ** 2)
    y = remainder(atan2(ve, vn) - psi, _TWO_PI)
    return select(moving, select(y * y / s > gate, REJECTED, ACCEPTED), -1), y, s


def update3(x: Any, p: Any, y: Any, ph: Any, hph: Any, r: float, gate: float, allow: bool, ws: Any
            ) -> tuple[int, float]:
    """Eqs. 3.8-3.12 compiled (Ekf._update) with the innovation ``y``, ``ph = P H^T`` (n x 3, not a view of P) and
    ``hph = H P H^T``: :func:`gate3`, then K = P H^T S^-1, x += K y, P -= K (P H^T)^T, symmetrised, in place
    (the numpy paths: the same products with ``dot``/``matmul``). Returns (outcome, y^T S^-1 y)."""
    y0, y1, y2 = y[0], y[1], y[2]
    outcome, d2, i00, i01, i02, i10, i11, i12, i20, i21, i22 = gate3(
        hph[0, 0], hph[0, 1], hph[0, 2], hph[1, 0], hph[1, 1], hph[1, 2], hph[2, 0], hph[2, 1], hph[2, 2],
        y0, y1, y2, r, gate, allow)
    if outcome != ACCEPTED and outcome != DEWEIGHTED:
        return outcome, d2
    n = x.shape[0]
    s_inv = ws[12 * n + 6:12 * n + 15].reshape((3, 3))
    s_inv[0, 0], s_inv[0, 1], s_inv[0, 2] = i00, i01, i02
    s_inv[1, 0], s_inv[1, 1], s_inv[1, 2] = i10, i11, i12
    s_inv[2, 0], s_inv[2, 1], s_inv[2, 2] = i20, i21, i22
    siy0 = s_inv[0, 0] * y0 + s_inv[0, 1] * y1 + s_inv[0, 2] * y2
    siy1 = s_inv[1, 0] * y0 + s_inv[1, 1] * y1 + s_inv[1, 2] * y2
    siy2 = s_inv[2, 0] * y0 + s_inv[2, 1] * y1 + s_inv[2, 2] * y2
    kg = ws[12 * n + 15:15 * n + 15].reshape((n, 3))
    for i in range(n):
        h0, h1, h2 = ph[i, 0], ph[i, 1], ph[i, 2]
        for j in range(3):
            kg[i, j] = h0 * s_inv[0, j] + h1 * s_inv[1, j] + h2 * s_inv[2, j]
        x[i] += h0 * siy0 + h1 * siy1 + h2 * siy2
    for i in range(n):
        for j in range(i, n):
            v_ij = p[i, j] - (kg[i, 0] * ph[j, 0] + kg[i, 1] * ph[j, 1] + kg[i, 2] * ph[j, 2])
            v_ji = p[j, i] - (kg[j, 0] * ph[i, 0] + kg[j, 1] * ph[i, 1] + kg[j, 2] * ph[i, 2])
            v = 0.5 * (v_ij + v_ji)
            p[i, j] = v
            p[j, i] = v
    canonical(x, p)
    return outcome, d2


def ekf_update_velocity(x: Any, p: Any, v: Any, r: float, gate: float, allow: bool, ws: Any) -> tuple[int, float]:
    """The GPS velocity update, H = [I 0] (Ekf.update_velocity)."""
    n = x.shape[0]
    y = ws[18 * n + 24:18 * n + 27]
    for k in range(3):
        y[k] = v[k] - x[k]
    ph = ws[15 * n + 15:18 * n + 15].reshape((n, 3))
    for i in range(n):
        for k in range(3):
            ph[i, k] = p[i, k]
    hph = ws[18 * n + 15:18 * n + 24].reshape((3, 3))
    for i in range(3):
        for k in range(3):
            hph[i, k] = p[i, k]
    return update3(x, p, y, ph, hph, r, gate, allow, ws)


def mag_model(phi: Any, theta: Any, psi: Any, mn: Any, me: Any, md: Any) -> tuple[Any, ...]:
    """The magnetometer's model (eq. 2.3, R of eq. 2.4): ``h = R(Theta) m`` for the Earth field ``m = (mn, me,
    md)`` (NED) and its Jacobian ``dh/d[phi, theta, psi]``, as (h0, h1, h2, dh00, dh01, ..., dh22). R's rows:
    [ct cp, ct sp, -st], [sf st cp - cf sp, sf st sp + cf cp, sf ct], [cf st cp + sf sp, cf st sp - sf cp, cf ct];
    ``hn``, ``he`` the field's horizontal components along and across the heading (d hn/dpsi = he,
    d he/dpsi = -hn). The EKF's update, its numpy and batch paths and the BM1422's model all run this."""
    cf, sf, ct, st = cos(phi), sin(phi), cos(theta), sin(theta)
    cp, sp = cos(psi), sin(psi)
    hn = cp * mn + sp * me
    he = -sp * mn + cp * me
    return (ct * hn - st * md, sf * st * hn + cf * he + sf * ct * md, cf * st * hn - sf * he + cf * ct * md,
            0.0 * hn, -st * hn - ct * md, ct * he,
            cf * st * hn - sf * he + cf * ct * md, sf * ct * hn - sf * st * md, sf * st * he - cf * hn,
            -sf * st * hn - cf * he - sf * ct * md, cf * ct * hn - cf * st * md, cf * st * he + sf * hn)


def ekf_update_mag(x: Any, p: Any, m: Any, m_ref: Any, r: float, gate: float, allow: bool, ref_norm: float,
                   tolerance: float, ws: Any) -> tuple[int, float]:
    """The magnetometer update, h = R(Theta) m_ref, H = [0 dh/dTheta 0] (eq. 2.3, Ekf.update_mag, ekf._mag_model);
    a sample whose magnitude is off |m_ref| by more than ``tolerance`` of it is not taken (MAGNITUDE)."""
    mx, my, mz = m[0], m[1], m[2]
    if abs(sqrt(mx * mx + my * my + mz * mz) - ref_norm) > tolerance * ref_norm:
        return MAGNITUDE, nan
    h0, h1, h2, d00, d01, d02, d10, d11, d12, d20, d21, d22 = mag_model(x[3], x[4], x[5], m_ref[0], m_ref[1],
                                                                         m_ref[2])
    n = x.shape[0]
    y = ws[18 * n + 24:18 * n + 27]
    y[0], y[1], y[2] = mx - h0, my - h1, mz - h2
    dh = ws[18 * n + 27:18 * n + 36].reshape((3, 3))
    dh[0, 0], dh[0, 1], dh[0, 2] = d00, d01, d02
    dh[1, 0], dh[1, 1], dh[1, 2] = d10, d11, d12
    dh[2, 0], dh[2, 1], dh[2, 2] = d20, d21, d22
    ph = ws[15 * n + 15:18 * n + 15].reshape((n, 3))  # P H^T = P[:, 3:6] dh^T
    for i in range(n):
        p3, p4, p5 = p[i, 3], p[i, 4], p[i, 5]
        for k in range(3):
            ph[i, k] = p3 * dh[k, 0] + p4 * dh[k, 1] + p5 * dh[k, 2]
    hph = ws[18 * n + 15:18 * n + 24].reshape((3, 3))  # H P H^T = dh (P H^T)[3:6]
    for i in range(3):
        for k in range(3):
            hph[i, k] = dh[i, 0] * ph[3, k] + dh[i, 1] * ph[4, k] + dh[i, 2] * ph[5, k]
    return update3(x, p, y, ph, hph, r, gate, allow, ws)


def ekf_update_course(x: Any, p: Any, vn: float, ve: float, sigma2: float, sigma_v: float, min_speed: float,
                      gate: float, ws: Any) -> int:
    """The GPS course update compiled (Ekf.update_course): :func:`course_gate`, then H = e_psi, K = P e_psi / s,
    x += K y~, P -= K (P e_psi)^T, symmetrised, in place. Returns the outcome (-1: too slow for a course)."""
    outcome, y, s = course_gate(vn, ve, x[5], p[5, 5], sigma2, sigma_v, min_speed, gate)
    if outcome != ACCEPTED:
        return outcome
    n = x.shape[0]
    ph = ws[18 * n + 36:19 * n + 36]
    for i in range(n):
        ph[i] = p[i, 5]
    for i in range(n):
        x[i] += ph[i] / s * y
    for i in range(n):
        ki = ph[i] / s
        for j in range(i, n):
            v = 0.5 * ((p[i, j] - ki * ph[j]) + (p[j, i] - ph[j] / s * ph[i]))
            p[i, j] = v
            p[j, i] = v
    canonical(x, p)
    return ACCEPTED


def finite(x: Any, p: Any) -> bool:
    """No nan or inf in x and P (their sum, in four partial sums: an overflowing sum is as lost)."""
    s0 = s1 = s2 = s3 = 0.0
    for v in x:
        s0 += v
    q = p.ravel()
    m = q.shape[0]
    i = 0
    while i + 4 <= m:
        s0 += q[i]
        s1 += q[i + 1]
        s2 += q[i + 2]
        s3 += q[i + 3]
        i += 4
    while i < m:
        s0 += q[i]
        i += 1
    return isfinite(s0 + s1 + s2 + s3)


# --- ahrs -------------------------------------------------------------------------------------------------------
def ahrs_lp(st: Any, x0: float, x1: float, x2: float, dt: float, tau: float) -> tuple[float, float, float]:
    """The inclination's second-order Butterworth low-pass on the state's LP slots: cut-off sqrt(2) / (2 pi tau)
    (VQF's choice), transposed direct form II, started at steady state on its first input; the coefficients follow
    dt (computed in double, ``math``, then held in the state's precision: constants of a rate)."""
    if abs(dt - st[LP_DT]) > 1e-3 * max(dt, 1e-9):
        fc = math.sqrt(2.0) / (2.0 * math.pi * tau)
        c = math.tan(math.pi * fc * float(dt))
        d = c * c + math.sqrt(2.0) * c + 1.0
        b0 = c * c / d
        st[LP_B], st[LP_B + 1], st[LP_B + 2] = num(b0), num(2 * b0), num(b0)
        st[LP_A], st[LP_A + 1] = num(2 * (c * c - 1.0) / d), num((1.0 - math.sqrt(2.0) * c + c * c) / d)
        st[LP_DT] = dt
    b0, b1, b2 = st[LP_B], st[LP_B + 1], st[LP_B + 2]
    a1, a2 = st[LP_A], st[LP_A + 1]
    s = LP_S
    if st[LP_PRIMED] == 0.0:
        st[s], st[s + 1] = x0 * (1.0 - b0), x0 * (b2 - a2)
        st[s + 2], st[s + 3] = x1 * (1.0 - b0), x1 * (b2 - a2)
        st[s + 4], st[s + 5] = x2 * (1.0 - b0), x2 * (b2 - a2)
        st[LP_PRIMED] = num(1.0)
    y0 = b0 * x0 + st[s]
    st[s] = b1 * x0 - a1 * y0 + st[s + 1]
    st[s + 1] = b2 * x0 - a2 * y0
    y1 = b0 * x1 + st[s + 2]
    st[s + 2] = b1 * x1 - a1 * y1 + st[s + 3]
    st[s + 3] = b2 * x1 - a2 * y1
    y2 = b0 * x2 + st[s + 4]
    st[s + 4] = b1 * x2 - a1 * y2 + st[s + 5]
    st[s + 5] = b2 * x2 - a2 * y2
    return y0, y1, y2


def ahrs_advance(st: Any, fx: float, fy: float, fz: float, gx: float, gy: float, gz: float, dt: float,
                 speed: float, accel_long: float, prm: Any) -> bool:
    """Ahrs.advance after the speed (``speed``: nan when none; 0 is none too), sections 1-3 and 5 of the ahrs
    module: rest and gyro bias, the strapdown, the inclination low-passed in the gyro's frame, q_acc; on the
    first sample q_acc from the accelerometer alone. ``prm``: [rest_s, tau_acc, REST_MAX_RATE, REST_NORM_TOL_G,
    REST_MAX_SPEED]. Returns whether the strapdown ran (the first sample: not)."""
    rest_s, tau_acc = prm[0], prm[1]
    # 3. rest and bias (Ahrs._rest)
    k = min(1.0, dt / 1.0)
    if st[REST_PRIMED] == 0.0:
        st[REST_G], st[REST_G + 1], st[REST_G + 2] = gx, gy, gz
        st[REST_A], st[REST_A + 1], st[REST_A + 2] = fx, fy, fz
        st[REST_PRIMED] = num(1.0)
    else:
        g = REST_G
        a = REST_A
        st[g] += k * (gx - st[g])
        st[g + 1] += k * (gy - st[g + 1])
        st[g + 2] += k * (gz - st[g + 2])
        st[a] += k * (fx - st[a])
        st[a + 1] += k * (fy - st[a + 1])
        st[a + 2] += k * (fz - st[a + 2])
        d0, d1, d2 = gx - st[g], gy - st[g + 1], gz - st[g + 2]
        dg = sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        d0, d1, d2 = fx - st[a], fy - st[a + 1], fz - st[a + 2]
        da = sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        # the means, not the sample: the noise of one sample must not end a rest (a 1.01 g accelerometer with
        # 5 mg of noise is over 1.02 g one sample in 50, and a rest needs 150 in a row); the bias up to the
        # zero-rate offset per axis, |f| to within the accelerometer's few percent of 1 g
        rate = max(abs(st[g]), max(abs(st[g + 1]), abs(st[g + 2])))
        norm = sqrt(st[a] * st[a] + st[a + 1] * st[a + 1] + st[a + 2] * st[a + 2])
        moving = speed > prm[4]  # nan: no speed known
        still = dg < 2.0 * _DEG and da < 0.05 and rate < prm[2] and abs(norm - 1.0) < prm[3] and not moving
        st[REST_T] = st[REST_T] + dt if still else num(0.0)
        at_rest = st[REST_T] >= rest_s
        st[AT_REST] = num(1.0) if at_rest else num(0.0)
        if at_rest:  # the bias: the mean of the low-passed gyro over the rest (at least 1 s, at most 20 s of it)
            b = BIAS
            k = dt / min(max(st[REST_T] - rest_s + dt, 1.0), _REST_MEMORY_S)
            st[b] += k * (st[g] - st[b])
            st[b + 1] += k * (st[g + 1] - st[b + 1])
            st[b + 2] += k * (st[g + 2] - st[b + 2])
    wx, wy, wz = gx - st[BIAS], gy - st[BIAS + 1], gz - st[BIAS + 2]
    ux, uy, uz = -fx, -fy, -fz
    if speed == speed and speed != 0.0:  # 5. the linear acceleration of the ride, in g
        v = speed / _G0
        ux += accel_long / _G0
        uy += wz * v
        uz -= wy * v
    if st[STARTED] == 0.0:
        st[STARTED] = num(1.0)
        n = sqrt(ux * ux + uy * uy + uz * uz)  # the smallest rotation taking u onto down (0, 0, 1)
        q = Q_ACC
        st[q], st[q + 1], st[q + 2], st[q + 3] = num(1.0), num(0.0), num(0.0), num(0.0)
        if n > 0.0:
            w2 = 0.5 * (1.0 + uz / n)
            if w2 < 1e-12:  # pointing straight up: any horizontal axis
                st[q], st[q + 1] = num(0.0), num(1.0)
            else:
                w = sqrt(w2)
                st[q], st[q + 1], st[q + 2] = w, 0.5 * (uy / n) / w, -0.5 * (ux / n) / w
        ahrs_lp(st, ux, uy, uz, dt, tau_acc)
        return False
    # 1. strapdown
    half = 0.5 * dt
    ang = sqrt(wx * wx + wy * wy + wz * wz) * half
    if ang > 1e-12:
        kk = sin(ang) / (ang / half)
        bw, bx, by, bz = cos(ang), wx * kk, wy * kk, wz * kk
    else:
        bw, bx, by, bz = 1.0, wx * half, wy * half, wz * half
    aw, ax, ay, az = st[Q_GYR], st[Q_GYR + 1], st[Q_GYR + 2], st[Q_GYR + 3]
    qw = aw * bw - ax * bx - ay * by - az * bz
    qx = aw * bx + ax * bw + ay * bz - az * by
    qy = aw * by - ax * bz + ay * bw + az * bx
    qz = aw * bz + ax * by - ay * bx + az * bw
    n = sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    if n > 0.0 and isfinite(n):
        qw, qx, qy, qz = qw / n, qx / n, qy / n, qz / n
    else:
        qw, qx, qy, qz = num(1.0), num(0.0), num(0.0), num(0.0)
    st[Q_GYR], st[Q_GYR + 1], st[Q_GYR + 2], st[Q_GYR + 3] = qw, qx, qy, qz
    # 2. inclination
    tx, ty, tz = 2 * (qy * uz - qz * uy), 2 * (qz * ux - qx * uz), 2 * (qx * uy - qy * ux)
    lx, ly, lz = ahrs_lp(st, ux + qw * tx + qy * tz - qz * ty, uy + qw * ty + qz * tx - qx * tz,
                         uz + qw * tz + qx * ty - qy * tx, dt, tau_acc)
    bw, bx, by, bz = st[Q_ACC], st[Q_ACC + 1], st[Q_ACC + 2], st[Q_ACC + 3]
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
        else:
            qw, qx, qy, qz = -bx, bw, -bz, by
        n = sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        q = Q_ACC
        if n > 0.0 and isfinite(n):
            st[q], st[q + 1], st[q + 2], st[q + 3] = qw / n, qx / n, qy / n, qz / n
        else:
            st[q], st[q + 1], st[q + 2], st[q + 3] = num(1.0), num(0.0), num(0.0), num(0.0)
    return True


def ahrs_heading(aw: Any, ax: Any, ay: Any, az: Any, bw: Any, bx: Any, by: Any, bz: Any, mx: Any, my: Any,
                 mz: Any, dt: Any, delta: Any, known: bool, field_norm: Any, field_dip: Any, field_az: Any,
                 tau_mag: Any) -> tuple[int, Any]:
    """The ahrs' heading correction (its section 4): the field rotated into the 6D frame, ``e = (q_acc (x) q_gyr)
    m (q_acc (x) q_gyr)*``; disturbed when its magnitude is off the reference by over 20 % or its dip by over
    10 deg (skipped); else the heading offset ``delta`` moves towards ``target = az_ref - atan2(e_E, e_N)`` by
    ``min(1, dt / tau_mag)`` of the wrapped difference (set to it the first time). Returns (0: not finite,
    1: disturbed, 2: taken; the new delta). The numpy and float32 filter and the compiled :func:`ahrs_mag`."""
    if not (isfinite(mx) and isfinite(my) and isfinite(mz)):
        return 0, delta
    w = aw * bw - ax * bx - ay * by - az * bz
    a = aw * bx + ax * bw + ay * bz - az * by
    b = aw * by - ax * bz + ay * bw + az * bx
    c = aw * bz + ax * by - ay * bx + az * bw
    tx, ty, tz = 2 * (b * mz - c * my), 2 * (c * mx - a * mz), 2 * (a * my - b * mx)
    ex, ey, ez = mx + w * tx + b * tz - c * ty, my + w * ty + c * tx - a * tz, mz + w * tz + a * ty - b * tx
    norm = sqrt(ex * ex + ey * ey + ez * ez)
    dip = atan2(ez, hypot(ex, ey))
    if abs(norm - field_norm) > 0.2 * field_norm or abs(dip - field_dip) > 10.0 * _DEG:
        return 1, delta
    target = remainder(field_az - atan2(ey, ex), _TWO_PI)
    if not known:
        return 2, target
    return 2, remainder(delta + min(1.0, dt / tau_mag) * remainder(target - delta, _TWO_PI), _TWO_PI)


def ahrs_mag(st: Any, mx: float, my: float, mz: float, dt: float, field_norm: float, field_dip: float,
             field_az: float, tau_mag: float) -> int:
    """:func:`ahrs_heading` on the compiled ahrs' state array (Q_ACC, Q_GYR, DELTA, HEADING_KNOWN)."""
    outcome, delta = ahrs_heading(st[Q_ACC], st[Q_ACC + 1], st[Q_ACC + 2], st[Q_ACC + 3], st[Q_GYR], st[Q_GYR + 1],
                                  st[Q_GYR + 2], st[Q_GYR + 3], mx, my, mz, dt, st[DELTA], st[HEADING_KNOWN] != 0.0,
                                  field_norm, field_dip, field_az, tau_mag)
    if outcome == 2:
        st[DELTA] = delta
        st[HEADING_KNOWN] = num(1.0)
    return outcome


def ahrs_euler(st: Any) -> tuple[float, float, float]:
    """Ahrs.attitude's angles (rad): q = R_z(delta) (x) q_acc (x) q_gyr, normalised, to ZYX roll, pitch, yaw."""
    h = 0.5 * st[DELTA]
    dw, dz = cos(h), sin(h)
    aw, ax, ay, az = st[Q_ACC], st[Q_ACC + 1], st[Q_ACC + 2], st[Q_ACC + 3]
    bw, bx, by, bz = st[Q_GYR], st[Q_GYR + 1], st[Q_GYR + 2], st[Q_GYR + 3]
    w = aw * bw - ax * bx - ay * by - az * bz
    x = aw * bx + ax * bw + ay * bz - az * by
    y = aw * by - ax * bz + ay * bw + az * bx
    z = aw * bz + ax * by - ay * bx + az * bw
    # (dw, 0, 0, dz) (x) (w, x, y, z)
    w, x, y, z = dw * w - dz * z, dw * x - dz * y, dw * y + dz * x, dw * z + dz * w
    n = sqrt(w * w + x * x + y * y + z * z)
    if not n > 0.0 or not isfinite(n):
        w, x, y, z = num(1.0), num(0.0), num(0.0), num(0.0)
    else:
        w, x, y, z = w / n, x / n, y / n, z / n
    r20 = 2 * (x * z - w * y)
    r21 = 2 * (y * z + w * x)
    r22 = 1 - 2 * (x * x + y * y)
    r10 = 2 * (x * y + w * z)
    r00 = 1 - 2 * (y * y + z * z)
    return atan2(r21, r22), -asin(max(num(-1.0), min(num(1.0), r20))), atan2(r10, r00)


# --- the BMI160 -------------------------------------------------------------------------------------------------
def bmi160_filter(st: Any, fs: Any, om: Any) -> tuple[float, float, float, float, float, float, int]:
    """Bmi160._filtered: one sample at the output data rate through offset, drift, saturation at full scale and
    the 3 dB low-pass (transposed direct form II, primed at steady state on its first input); ``fs`` the specific
    force (m/s^2), ``om`` the rates (rad/s). Returns the six outputs [accel g, gyro deg/s] and the saturation flags
    (1: accel, 2: gyro)."""
    c = 1.0 / _G0
    x0, x1, x2 = fs[0] * c + st[B_OFF], fs[1] * c + st[B_OFF + 1], fs[2] * c + st[B_OFF + 2]
    x3, x4, x5 = om[0] * _RAD + st[B_OFF + 3], om[1] * _RAD + st[B_OFF + 4], om[2] * _RAD + st[B_OFF + 5]
    if st[B_DRIFTING] != 0.0:
        d = B_DRIFT
        x0, x1, x2 = x0 + st[d], x1 + st[d + 1], x2 + st[d + 2]
        x3, x4, x5 = x3 + st[d + 3], x4 + st[d + 4], x5 + st[d + 5]
    fa, fg = st[B_FS], st[B_FS + 1]
    flags = 0
    if not (-fa <= x0 <= fa and -fa <= x1 <= fa and -fa <= x2 <= fa):
        flags |= 1
        x0, x1, x2 = min(max(x0, -fa), fa), min(max(x1, -fa), fa), min(max(x2, -fa), fa)
    if not (-fg <= x3 <= fg and -fg <= x4 <= fg and -fg <= x5 <= fg):
        flags |= 2
        x3, x4, x5 = min(max(x3, -fg), fg), min(max(x4, -fg), fg), min(max(x5, -fg), fg)
    b0, b1, b2, a1, a2 = st[B_LPA], st[B_LPA + 1], st[B_LPA + 2], st[B_LPA + 3], st[B_LPA + 4]
    g0, g1, g2, h1, h2 = st[B_LPG], st[B_LPG + 1], st[B_LPG + 2], st[B_LPG + 3], st[B_LPG + 4]
    z = B_Z
    if st[B_PRIMED] == 0.0:
        st[z], st[z + 1], st[z + 2] = (b1 - a1) * x0 + (b2 - a2) * x0, (b1 - a1) * x1 + (b2 - a2) * x1, \
            (b1 - a1) * x2 + (b2 - a2) * x2
        st[z + 3], st[z + 4], st[z + 5] = (g1 - h1) * x3 + (g2 - h2) * x3, (g1 - h1) * x4 + (g2 - h2) * x4, \
            (g1 - h1) * x5 + (g2 - h2) * x5
        st[z + 6], st[z + 7], st[z + 8] = (b2 - a2) * x0, (b2 - a2) * x1, (b2 - a2) * x2
        st[z + 9], st[z + 10], st[z + 11] = (g2 - h2) * x3, (g2 - h2) * x4, (g2 - h2) * x5
        st[B_PRIMED] = 1.0
    y0, y1, y2 = b0 * x0 + st[z], b0 * x1 + st[z + 1], b0 * x2 + st[z + 2]
    y3, y4, y5 = g0 * x3 + st[z + 3], g0 * x4 + st[z + 4], g0 * x5 + st[z + 5]
    st[z] = b1 * x0 - a1 * y0 + st[z + 6]
    st[z + 1] = b1 * x1 - a1 * y1 + st[z + 7]
    st[z + 2] = b1 * x2 - a1 * y2 + st[z + 8]
    st[z + 3] = g1 * x3 - h1 * y3 + st[z + 9]
    st[z + 4] = g1 * x4 - h1 * y4 + st[z + 10]
    st[z + 5] = g1 * x5 - h1 * y5 + st[z + 11]
    st[z + 6], st[z + 7], st[z + 8] = b2 * x0 - a2 * y0, b2 * x1 - a2 * y1, b2 * x2 - a2 * y2
    st[z + 9], st[z + 10], st[z + 11] = g2 * x3 - h2 * y3, g2 * x4 - h2 * y4, g2 * x5 - h2 * y5
    return y0, y1, y2, y3, y4, y5, flags


def _lsb(v: float) -> int:
    """bmi160._lsb: rounded half to even, saturated to int16."""
    if v > 32767.0:
        return 32767
    if v < -32768.0:
        return -32768
    return int(rint(v))


def bmi160_read(st: Any, fs: Any, om: Any, noise: Any, k: int, lsb6: Any, phys6: Any) -> int:
    """Bmi160.read and .physical: :func:`bmi160_filter`, the white noise (row ``k`` of the block ``noise``, scaled
    by the sigmas), the quantisation to int16 LSB (``lsb6``) and the driver's conversion back (``phys6``, g and
    deg/s). Returns the saturation flags."""
    y0, y1, y2, y3, y4, y5, flags = bmi160_filter(st, fs, om)
    if st[B_NOISY] != 0.0:
        sa, sg = st[B_SIGMA], st[B_SIGMA + 1]
        y0, y1, y2 = y0 + noise[k, 0] * sa, y1 + noise[k, 1] * sa, y2 + noise[k, 2] * sa
        y3, y4, y5 = y3 + noise[k, 3] * sg, y4 + noise[k, 4] * sg, y5 + noise[k, 5] * sg
    sa, sg = st[B_SENS], st[B_SENS + 1]
    lsb6[0], lsb6[1], lsb6[2] = _lsb(y0 * sa), _lsb(y1 * sa), _lsb(y2 * sa)
    lsb6[3], lsb6[4], lsb6[5] = _lsb(y3 * sg), _lsb(y4 * sg), _lsb(y5 * sg)
    ia, ig = 1.0 / sa, 1.0 / sg
    for i in range(3):
        phys6[i] = lsb6[i] * ia
        phys6[3 + i] = lsb6[3 + i] * ig
    return flags


# --- the EKF step in one call -----------------------------------------------------------------------------------
def ekf_step(x: Any, p: Any, a: Any, accel_g: Any, gyro_dps: Any, dt: float, prm: Any, gps: Any, mag: Any,
             m_ref: Any, io: Any, gate3: float, gate1: float, ws: Any) -> None:
    """Ekf.advance after initialisation, in one call: the prediction (with the velocity check of
    VELOCITY_VARIANCE_MAX when due), the yaw from the first GPS course, the velocity and course updates on a GPS
    cycle, the magnetometer update, and the finiteness of the result.

    ``prm``: [sigma_a, sigma_g, n_bg, n_ba, R_gps, R_mag, sigma_course^2, sigma_gps, |m_ref|, magnitude tolerance,
    the course's minimum speed, the velocity variance after forgetting, q_bias...]. ``io`` in: [0] GPS this cycle,
    [1] magnetometer this cycle, [2] yaw known, [3], [4] de-weighting allowed (GPS, magnetometer), [5] course
    aiding, [6] the velocity variance bound (VELOCITY_VARIANCE_MAX when the check is due, else inf); out: [7] the
    velocity was forgotten, [8] the yaw was set from the course, [9] the velocity outcome, [10] the course outcome
    (-1: too slow for one), [11] the magnetometer outcome, [12] finite."""
    n_bg, n_ba = int(prm[2]), int(prm[3])
    ekf_predict(x, p, a, accel_g, gyro_dps, dt, prm[0], prm[1], prm[12:], n_bg, n_ba, ws)
    io[7] = 0.0
    vmax = io[6]
    if p[0, 0] > vmax or p[1, 1] > vmax or p[2, 2] > vmax:
        n = x.shape[0]
        for i in range(3):
            for j in range(n):
                p[i, j] = 0.0
                p[j, i] = 0.0
            p[i, i] = prm[11]
        io[7] = 1.0
    io[8] = 0.0
    io[10] = -1.0
    if io[0] != 0.0:
        vn, ve = gps[0], gps[1]
        if io[2] == 0.0 and hypot(vn, ve) > 3.0:
            x[5] = atan2(ve, vn)
            n = x.shape[0]
            for j in range(n):
                p[5, j] = 0.0
                p[j, 5] = 0.0
            p[5, 5] = prm[6]
            io[8] = 1.0
        outcome, _ = ekf_update_velocity(x, p, gps, prm[4], gate3, io[3] != 0.0, ws)
        io[9] = outcome
        if io[5] != 0.0:
            io[10] = ekf_update_course(x, p, vn, ve, prm[6], prm[7], prm[10], gate1, ws)
    if io[1] != 0.0:
        outcome, _ = ekf_update_mag(x, p, mag, m_ref, prm[5], gate3, io[4] != 0.0, prm[8], prm[9], ws)
        io[11] = outcome
    io[12] = 1.0 if finite(x, p) else 0.0


# --- the BM1422 -------------------------------------------------------------------------------------------------
def bm1422_read(euler: Any, field: Any, offset: Any, noise: Any, k: int, white: float, full_scale: float,
                ut_per_lsb: float, out: Any) -> None:
    """Bm1422.read with an identity soft-iron matrix: R(Theta) m_ned + ``offset`` (the hard iron and any
    disturbance) + white noise (row ``k`` of ``noise`` times ``white``), saturated at +-``full_scale`` uT, quantised
    to ``ut_per_lsb`` (half to even) and converted back, into ``out`` (uT)."""
    h = mag_model(euler[0], euler[1], euler[2], field[0], field[1], field[2])
    m0, m1, m2 = h[0] + offset[0], h[1] + offset[1], h[2] + offset[2]
    if white:
        m0, m1, m2 = m0 + noise[k, 0] * white, m1 + noise[k, 1] * white, m2 + noise[k, 2] * white
    fs = full_scale
    m0 = -fs if m0 < -fs else fs if m0 > fs else m0
    m1 = -fs if m1 < -fs else fs if m1 > fs else m1
    m2 = -fs if m2 < -fs else fs if m2 > fs else m2
    c = 1.0 / ut_per_lsb
    out[0] = rint(m0 * c) * ut_per_lsb
    out[1] = rint(m1 * c) * ut_per_lsb
    out[2] = rint(m2 * c) * ut_per_lsb


def ekf_batch_step(x: Any, p: Any, a: Any, accel_g: Any, gyro_dps: Any, dt: float, prm: Any, gps: Any, mag: Any,
                   m_ref: Any, io: Any, gate3: float, gate1: float, ws: Any) -> None:
    """:func:`ekf_step` for each of N filters (BatchEkf): ``x`` (N, n), ``p`` (N, n, n), the inputs (N, 3), ``io``
    (N, 13) a row each; ``a`` one scratch A (every entry that differs from the identity is written per filter)."""
    for m in range(x.shape[0]):
        ekf_step(x[m], p[m], a, accel_g[m], gyro_dps[m], dt, prm, gps[m], mag[m], m_ref, io[m], gate3, gate1, ws)


#: every function above, in the order they are defined (what :func:`bind` rebinds and _jit compiles)
KERNELS = ("remainder", "num", "select", "canonical", "ekf_transition", "ekf_predict", "inv3", "gate3", "course_gate",
           "update3", "ekf_update_velocity",
           "mag_model", "ekf_update_mag", "ekf_update_course", "finite", "ahrs_lp", "ahrs_advance", "ahrs_heading",
           "ahrs_mag", "ahrs_euler", "bmi160_filter", "_lsb", "bmi160_read", "ekf_step", "bm1422_read",
           "ekf_batch_step")


def bind(wrap: Any = None, **env: Any) -> SimpleNamespace:
    """The functions of :data:`KERNELS` with the names of ``env`` (``cos``, ``remainder``, ...) replaced in their
    globals; each function passed through ``wrap`` (``numba.njit``: the compiled binding), their calls to each
    other going to the wrapped ones."""
    g = dict(globals())
    g.update(env)
    for name in KERNELS:
        if name not in env:
            f = globals()[name]
            fn = FunctionType(f.__code__, g, name, f.__defaults__)
            fn.__qualname__, fn.__doc__ = f.__qualname__, f.__doc__
            g[name] = wrap(fn) if wrap is not None else fn
    return SimpleNamespace(**{name: g[name] for name in KERNELS})


def _remainder_np(x: Any, y: Any) -> Any:
    """IEEE remainder in numpy (x - y rint(x / y)): float32 scalars stay float32, arrays elementwise."""
    return x - y * np.rint(x / y)


#: uncompiled float64 on Python floats: ``math`` (``math.remainder``, exact, as the host's Python filters always had)
F64 = bind(remainder=math.remainder)
#: uncompiled with numpy's ufuncs: float32 scalars (each operation rounded to single precision) and arrays over N
UFUNC = bind(cos=np.cos, sin=np.sin, tan=np.tan, sqrt=np.sqrt, atan2=np.arctan2, hypot=np.hypot, asin=np.arcsin,
             copysign=np.copysign, remainder=_remainder_np, isfinite=np.isfinite, select=np.where)


_OF: dict[int, tuple[Any, SimpleNamespace]] = {}


def of(o: Any) -> SimpleNamespace:
    """The uncompiled binding of a filter's arithmetic ``o`` (:class:`~vimu.firmware_sim.filters.arith.Arith`: its
    ``cos``, ``sqrt``, ``remainder``, ...), made once per Arith: float64 ``math``, float32 numpy scalars."""
    hit = _OF.get(id(o))
    if hit is None or hit[0] is not o:
        names = ("cos", "sin", "tan", "sqrt", "atan2", "hypot", "asin", "copysign", "remainder")
        hit = _OF[id(o)] = (o, bind(num=o.f, **{name: getattr(o, name) for name in names}))
    return hit[1]
