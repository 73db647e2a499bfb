"""Rigid-body kinematics of chapter 2.1: FRD body axes, NED inertial axes, ZYX Euler angles.

``R(Theta)`` (eq. 2.4) rotates NED vectors into the body frame; ``M(Theta)`` (eq. 2.2) maps body rates to Euler
angle rates. An accelerometer measures the specific force ``f = R(Theta) (a - g)`` with ``g = [0, 0, g0]`` in NED
(eq. 2.5 without noise): level and at rest it reads ``f = [0, 0, -g0]``.
"""
from __future__ import annotations

import math

import numpy as np

from vimu.firmware_sim import equations
from vimu.firmware_sim.units import G0

GRAVITY_NED = np.array([0.0, 0.0, G0])


def rotation_ned_to_body(phi: float, theta: float, psi: float) -> np.ndarray:
    """R(Theta) of eq. 2.4 (inertial NED -> body FRD)."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    return np.array([
        [cp * ct, sp * ct, -st],
        [cp * st * sf - cf * sp, cf * cp + sf * sp * st, ct * sf],
        [sf * sp + cf * cp * st, cf * sp * st - cp * sf, cf * ct],
    ])


def euler_rate_matrix(phi: float, theta: float) -> np.ndarray:
    """M_omega(Theta) of eq. 2.2: Theta_dot = M @ [p, q, r]."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct, tt = math.cos(theta), math.tan(theta)
    return np.array([
        [1.0, sf * tt, cf * tt],
        [0.0, cf, -sf],
        [0.0, sf / ct, cf / ct],
    ])


def body_rates(phi: float, theta: float, euler_dot: np.ndarray) -> np.ndarray:
    """[p, q, r] from the Euler angle rates (inverse of eq. 2.2)."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    phid, thetad, psid = euler_dot
    return np.array([
        phid - st * psid,
        cf * thetad + sf * ct * psid,
        -sf * thetad + cf * ct * psid,
    ])


def specific_force(phi: float, theta: float, psi: float, accel_ned: np.ndarray) -> np.ndarray:
    """Body-frame specific force (m/s^2) for an inertial acceleration ``accel_ned``."""
    return rotation_ned_to_body(phi, theta, psi) @ (np.asarray(accel_ned, dtype=float) - GRAVITY_NED)


def ned_to_body3(phi: float, theta: float, psi: float, vn: float, ve: float, vd: float) -> tuple[float, float, float]:
    """R(Theta) v for one vector, on floats in and out: the one source of R(Theta) (eq. 2.4), the magnetometer
    model's ``h = R(Theta) m`` (:func:`vimu.firmware_sim.equations.mag_model`, float64, its Jacobian unused)."""
    h0, h1, h2, *_ = equations.F64.mag_model(phi, theta, psi, vn, ve, vd)
    return h0, h1, h2


def ned_to_body(phi: float, theta: float, psi: float, v: np.ndarray) -> np.ndarray:
    """R(Theta) v for one vector, on scalars (faster than building R)."""
    vn, ve, vd = v.tolist() if isinstance(v, np.ndarray) else v
    return np.array(ned_to_body3(phi, theta, psi, vn, ve, vd))


# --- the same equations over arrays (tabulated scenarios) ---------------------------------------------------
def body_rates_v(phi: np.ndarray, theta: np.ndarray, phid: np.ndarray, thetad: np.ndarray,
                 psid: np.ndarray) -> np.ndarray:
    """(N, 3) body rates [p, q, r] from Euler angles and their rates (inverse of eq. 2.2), element-wise."""
    cf, sf = np.cos(phi), np.sin(phi)
    ct, st = np.cos(theta), np.sin(theta)
    return np.column_stack((phid - st * psid, cf * thetad + sf * ct * psid, -sf * thetad + cf * ct * psid))


def specific_force_v(phi: np.ndarray, theta: np.ndarray, psi: np.ndarray, accel_ned: np.ndarray) -> np.ndarray:
    """(N, 3) body specific force ``R(Theta) (a - g)`` (eqs. 2.4, 2.5) for (N, 3) NED accelerations."""
    cf, sf = np.cos(phi), np.sin(phi)
    ct, st = np.cos(theta), np.sin(theta)
    cp, sp = np.cos(psi), np.sin(psi)
    d = np.asarray(accel_ned, dtype=float) - GRAVITY_NED
    dn, de, dd = d[:, 0], d[:, 1], d[:, 2]
    return np.column_stack((
        cp * ct * dn + sp * ct * de - st * dd,
        (cp * st * sf - cf * sp) * dn + (cf * cp + sf * sp * st) * de + ct * sf * dd,
        (sf * sp + cf * cp * st) * dn + (cf * sp * st - cp * sf) * de + cf * ct * dd,
    ))
