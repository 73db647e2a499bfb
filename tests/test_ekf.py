"""EKF model: analytic Jacobians against finite differences; behaviour on simple motions."""
from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_sim.filters.ekf import (body_to_ned, dC_times, euler_rates, mag_model, transition)
from firmware_sim.kinematics import euler_rate_matrix, rotation_ned_to_body

RNG = np.random.default_rng(7)
ANGLES = [tuple(RNG.uniform([-1.2, -1.2, -3.0], [1.2, 1.2, 3.0])) for _ in range(8)]
EPS = 1e-6


def _num_jac(fun, x0: np.ndarray) -> np.ndarray:
    cols = []
    for i in range(len(x0)):
        d = np.zeros_like(x0)
        d[i] = EPS
        cols.append((fun(x0 + d) - fun(x0 - d)) / (2 * EPS))
    return np.array(cols).T


@pytest.mark.parametrize("ang", ANGLES)
def test_rotation_matches_eq_2_4(ang: tuple[float, float, float]) -> None:
    assert body_to_ned(*ang) == pytest.approx(rotation_ned_to_body(*ang).T)


@pytest.mark.parametrize("ang", ANGLES)
def test_velocity_jacobian(ang: tuple[float, float, float]) -> None:
    f = np.array([1.3, -4.2, -9.1])
    num = _num_jac(lambda a: body_to_ned(*a) @ f, np.array(ang))
    assert dC_times(*ang, f) == pytest.approx(num, abs=1e-7)


@pytest.mark.parametrize("ang", ANGLES)
def test_euler_rate_jacobian(ang: tuple[float, float, float]) -> None:
    w = np.array([0.4, -0.7, 1.1])
    m, rates, d = euler_rates(ang[0], ang[1], w)
    assert m == pytest.approx(euler_rate_matrix(ang[0], ang[1]))
    assert rates == pytest.approx(m @ w)
    num = _num_jac(lambda a: euler_rates(a[0], a[1], w)[1], np.array(ang))
    assert d == pytest.approx(num, abs=1e-6)


@pytest.mark.parametrize("ang", ANGLES)
def test_magnetometer_jacobian(ang: tuple[float, float, float]) -> None:
    m_ned = np.array([23.8, 1.5, 40.5])
    h, dh = mag_model(*ang, m_ned)
    assert h == pytest.approx(rotation_ned_to_body(*ang) @ m_ned)
    num = _num_jac(lambda a: mag_model(*a, m_ned)[0], np.array(ang))
    assert dh == pytest.approx(num, abs=1e-5)


@pytest.mark.parametrize("n_bg,n_ba", [(0, 0), (3, 0), (3, 3), (0, 3)])
def test_transition_jacobian_is_the_discrete_a_k(n_bg: int, n_ba: int) -> None:
    n = 6 + n_bg + n_ba
    x = np.concatenate(([12.0, -3.0, 0.4], ANGLES[1], RNG.normal(0, 0.01, n - 6)))
    f = np.array([0.5, 2.0, -9.5])
    w = np.array([0.3, -0.2, 0.5])
    dt = 0.01
    _, a = transition(x, f, w, dt, n_bg, n_ba)
    num = _num_jac(lambda xx: transition(xx, f, w, dt, n_bg, n_ba)[0], x)
    assert a == pytest.approx(num, abs=1e-7)
    assert a[0:3, 0:3] == pytest.approx(np.eye(3))
