"""EKF model: analytic Jacobians against finite differences; behaviour on simple motions."""
from __future__ import annotations


import numpy as np
import pytest

from vimu.firmware_sim.filters.ekf import (body_to_ned, dC_times, euler_rates, mag_model, transition)
from vimu.firmware_sim.kinematics import euler_rate_matrix, rotation_ned_to_body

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


@pytest.mark.parametrize("bias", [(False, False), (True, False), (True, True), (False, True)])
def test_fast_prediction_is_eq_3_7_with_the_reference_jacobian(bias: tuple[bool, bool]) -> None:
    from vimu.firmware_sim.filters.base import ImuSample
    from vimu.firmware_sim.filters.ekf import EkfNoise
    from vimu.firmware_sim.filters.ekf_gps import EkfGps
    from vimu.firmware_sim.units import DEG, G0

    ekf = EkfGps(EkfNoise(), gyro_bias=bias[0], accel_bias=bias[1])
    n = ekf.n
    ekf.initialised = True
    ekf.x = np.concatenate(([10.0, 2.0, -0.3], [0.4, -0.2, 2.5], RNG.normal(0, 0.01, n - 6)))
    q0 = RNG.normal(size=(n, n))
    ekf.P = 1e-6 * q0 @ q0.T  # small, so that Q (about 1e-10) is not lost in rounding
    x0, p0 = ekf.x.copy(), ekf.P.copy()
    s = ImuSample(0.0, np.array([0.1, -0.3, -0.95]), np.array([10.0, -4.0, 20.0]), 25.0)
    dt = 0.01
    ekf.predict(s, dt)
    x_ref, a = transition(x0, s.accel_g * G0, s.gyro_dps * DEG, dt, ekf.n_bg, ekf.n_ba)
    assert ekf.x == pytest.approx(x_ref, abs=1e-12)
    p_ref = a @ p0 @ a.T
    diff = ekf.P - p_ref  # what is left must be Q: symmetric, positive on the diagonal, only where noise enters
    assert diff == pytest.approx(diff.T, abs=1e-12)
    assert np.all(np.diag(diff)[[0, 1, 2, 3, 4, 5]] > 0)
    assert diff[0:3, 3:] == pytest.approx(np.zeros((3, n - 3)), abs=1e-15)
    m = euler_rates(x0[3], x0[4], np.zeros(3))[0]  # Q_TT = dt^2 sigma_g^2 M M^T, M at x_{k-1} (eq. 3.13)
    qg = (dt * ekf.noise.gyro_rads) ** 2
    assert diff[3:6, 3:6] / qg == pytest.approx(m @ m.T, rel=1e-6, abs=1e-9)
    assert diff[0:3, 0:3] / (dt * ekf.noise.accel_ms2) ** 2 == pytest.approx(np.eye(3), abs=1e-6)


@pytest.mark.parametrize("kind", ["ekf-gps", "ekf-gps-mag", "ekf-mag"])
def test_batch_ekf_is_the_same_filter(kind: str) -> None:
    """N copies of the vectorised EKF fed the node's samples follow the scalar EKF exactly."""
    from vimu.firmware_sim import scenarios
    from vimu.analysis import simulation
    from vimu.firmware_sim.filters.ekf_batch import BatchEkf

    node = simulation.make_node(scenarios.make("ride", seed=2), kind, seed=2)
    ekf = node.filter.ekf  # type: ignore[union-attr]
    batch = BatchEkf(3, ekf.noise, ekf.use_gps, ekf.use_mag, bool(ekf.n_bg), bool(ekf.n_ba), ekf.m_ref)
    prev_t = None
    for _ in range(1500):
        node.scheduler.run_cycle()
        s = node.sample
        dt = 0.01 if prev_t is None else s.t - prev_t
        prev_t = s.t
        rep = lambda v: None if v is None else np.tile(v, (3, 1))  # noqa: E731
        batch.step(rep(s.accel_g), rep(s.gyro_dps), dt, rep(s.gps_vel), rep(s.mag_ut))
    assert batch.x == pytest.approx(np.tile(ekf.x, (3, 1)), abs=1e-8)
    assert batch.P[1] == pytest.approx(ekf.P, rel=1e-9, abs=1e-12)


# --- the Euler angles stay canonical: roll and yaw wrapped, pitch within +-90 deg ----------------------------------
def _attitude_matrix(roll_deg: float, pitch_deg: float, yaw_deg: float) -> np.ndarray:
    return rotation_ned_to_body(*np.radians([roll_deg, pitch_deg, yaw_deg]))


def test_ekf_angles_stay_canonical_through_the_wrap_and_past_90_deg_of_pitch() -> None:
    from vimu.firmware_sim.filters.base import ImuSample
    from vimu.firmware_sim.filters.ekf_mag import EkfMag

    ekf = EkfMag(gyro_bias=False, accel_bias=False)
    # the board at 89.5 deg of pitch, rolled to 179.5 deg (upside down), its body pitch rate q = -100 deg/s
    # raising the Euler pitch (theta_dot = q cos(phi)): one step of 10 ms goes past 90 deg
    phi, theta, psi = np.radians([179.5, 89.5, 10.0])
    ekf.initialised, ekf.yaw_known = True, True
    ekf.x[3:6] = (phi, theta, psi)
    ekf.P = np.eye(ekf.n) * 1e-4
    ekf.P[3, 4] = ekf.P[4, 3] = 2e-5
    f = -np.array([np.sin(-theta), np.cos(-theta) * np.sin(phi), np.cos(-theta) * np.cos(phi)])  # at rest
    q = -100.0
    s = ImuSample(0.01, f, np.array([0.0, q, 0.0]), 25.0)
    ekf.predict(s, 0.01)
    att = ekf.attitude()
    assert -180.0 <= att.roll < 180.0 and -90.0 <= att.pitch <= 90.0 and -180.0 <= att.yaw < 180.0
    # the same attitude as the plain integral (eq. 2.2), which has left the canonical range
    sr, cr = np.sin(phi), np.cos(phi)
    w = np.radians(q)
    plain = np.degrees([phi + 0.01 * w * sr * np.tan(theta), theta + 0.01 * w * cr,
                        psi + 0.01 * w * sr / np.cos(theta)])
    assert plain[1] > 90.0 and att.pitch < 90.0  # it did cross, and came back as the equivalent attitude
    assert np.allclose(_attitude_matrix(att.roll, att.pitch, att.yaw), _attitude_matrix(*plain), atol=1e-9)
    assert np.allclose(ekf.P, ekf.P.T) and np.all(np.linalg.eigvalsh(ekf.P) > 0)
    # roll alone across +-180 deg: wrapped, not 180.5
    ekf.x[3:6] = np.radians([179.9, 10.0, 0.0])
    ekf.predict(ImuSample(0.02, np.array([0.0, 0.0, -1.0]), np.array([100.0, 0.0, 0.0]), 25.0), 0.01)
    assert ekf.attitude().roll == pytest.approx(-179.1, abs=0.05)


def test_cf_blends_across_the_roll_wrap() -> None:
    """Upside down, rolling through +-180 deg: the CF's accelerometer correction takes the short way round."""
    from vimu.firmware_sim.filters.base import ImuSample
    from vimu.firmware_sim.filters.complementary import ComplementaryFilter

    cf = ComplementaryFilter(0.98)
    rate = 20.0  # deg/s
    worst = 0.0
    for k in range(300):  # 170 -> 230 (= -130) deg in 3 s
        roll = 170.0 + rate * 0.01 * k
        r = np.radians(roll)
        s = ImuSample(0.01 * k, np.array([0.0, -np.sin(r), -np.cos(r)]), np.array([rate, 0.0, 0.0]), 25.0)
        out = cf.step(s, 0.01)
        err = (out.roll - roll + 180.0) % 360.0 - 180.0
        worst = max(worst, abs(err))
        assert -180.0 <= out.roll < 180.0
    assert worst < 0.5
