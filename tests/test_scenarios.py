"""Scenarios: physical consistency (rates vs angles, specific force vs velocity), seeds, features, the registry,
and a node running each one."""
from __future__ import annotations

import math

import numpy as np
import pytest

from vimu.firmware_sim import scenarios
from vimu.firmware_sim.clock import VirtualClock
from vimu.firmware_sim.kinematics import (GRAVITY_NED, body_rates, euler_rate_matrix, rotation_ned_to_body,
                                     specific_force)
from vimu.firmware_sim.node import Node
from vimu.firmware_sim.scenarios.magcal import Magcal
from vimu.firmware_sim.scenarios.ride import Knots, Ride
from vimu.firmware_sim.scenarios.stepper import MICROSTEP_DEG, Stepper
from vimu.firmware_sim.scenarios.thermal import Thermal
from vimu.firmware_sim.sensors.bm1422 import BOLOGNA_FIELD_NED
from vimu.firmware_sim.sensors.bmi160 import Bmi160Noise
from vimu.firmware_sim.units import DEG, G0, RAD


def wrap(a: np.ndarray | float) -> np.ndarray:
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi


@pytest.fixture(scope="module")
def ride() -> Ride:
    return Ride(seed=0)


@pytest.fixture(scope="module")
def magcal() -> Magcal:
    return Magcal(seed=0)


def integrate_euler(sc: scenarios.Scenario, h: float, t_end: float) -> float:
    """RK4 of Theta_dot = M(Theta) omega(t) from the initial truth; the largest angle error (rad) on the way."""
    x = np.array(sc.sample(0.0).euler, dtype=float)
    worst = 0.0
    t = 0.0
    w0 = sc.sample(0.0).omega
    while t < t_end - 1e-9:
        wm = sc.sample(t + 0.5 * h).omega
        w1 = sc.sample(t + h).omega
        k1 = euler_rate_matrix(x[0], x[1]) @ w0
        x2 = x + 0.5 * h * k1
        k2 = euler_rate_matrix(x2[0], x2[1]) @ wm
        x3 = x + 0.5 * h * k2
        k3 = euler_rate_matrix(x3[0], x3[1]) @ wm
        x4 = x + h * k3
        k4 = euler_rate_matrix(x4[0], x4[1]) @ w1
        x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        t += h
        w0 = w1
        worst = max(worst, float(np.max(np.abs(wrap(x - sc.sample(t).euler)))))
    return worst


def integrate_velocity(sc: scenarios.Scenario, h: float, t_end: float) -> float:
    """Trapezoid of a_ned = R^T f + g from the initial velocity; the largest velocity error (m/s) on the way."""
    def accel(t: float) -> tuple[np.ndarray, np.ndarray]:
        s = sc.sample(t)
        return rotation_ned_to_body(*s.euler).T @ s.specific_force + GRAVITY_NED, s.velocity

    a0, v = accel(0.0)
    v = v.copy()
    worst, t = 0.0, 0.0
    while t < t_end - 1e-9:
        a1, v_true = accel(t + h)
        v = v + 0.5 * h * (a0 + a1)
        a0 = a1
        t += h
        worst = max(worst, float(np.max(np.abs(v - v_true))))
    return worst


def grid(sc: Ride | Magcal) -> np.ndarray:
    return sc.table.table


# --- ride ---------------------------------------------------------------------------------------------------
def test_ride_body_rates_integrate_to_the_euler_angles(ride: Ride) -> None:
    assert integrate_euler(ride, 0.005, ride.duration) * RAD < 0.05


def test_ride_specific_force_integrates_to_the_velocity(ride: Ride) -> None:
    assert integrate_velocity(ride, 0.005, ride.duration) < 0.05


def test_ride_samples_match_the_scalar_kinematics(ride: Ride) -> None:
    rng = np.random.default_rng(1)
    for i in rng.integers(0, len(ride.t_grid), 50):
        s = ride.sample(float(ride.t_grid[i]))
        phi, theta, psi = ride.euler_unwrapped[i]
        np.testing.assert_allclose(s.specific_force, specific_force(phi, theta, psi, ride.accel_ned[i]), atol=1e-9)
        assert abs(wrap(s.euler[2] - psi)) < 1e-9 and -math.pi <= s.euler[2] < math.pi
        # velocity along the heading, horizontal (no sideslip, flat track)
        v = s.velocity
        assert abs(math.atan2(v[1], v[0]) - wrap(psi)) < 1e-9 or abs(wrap(math.atan2(v[1], v[0]) - psi)) < 1e-9
        assert v[2] == 0.0


def test_ride_is_a_balanced_turn_everywhere(ride: Ride) -> None:
    tab = grid(ride)
    phi, theta = tab[:, 0], tab[:, 1]
    p, q, r = tab[:, 3], tab[:, 4], tab[:, 5]
    psi_dot = (np.sin(phi) * q + np.cos(phi) * r) / np.cos(theta)  # third row of eq. 2.2
    speed = np.linalg.norm(tab[:, 9:12], axis=1)
    np.testing.assert_allclose(phi, np.arctan(speed * psi_dot / G0), atol=1e-3 * DEG)
    steady = (np.abs(p) < 2 * DEG) & (np.abs(phi) > 30 * DEG)
    assert steady.sum() * ride.dt > 5.0  # seconds of steady cornering
    assert np.max(np.abs(tab[steady, 7])) < 0.05 * G0
    # the accelerometer alone sees no lean: the body y force stays small even at 50 deg
    deep = np.abs(phi) > 45 * DEG
    assert deep.any() and np.max(np.abs(tab[deep, 7])) < 0.05 * G0 and np.min(-tab[deep, 8]) > 1.3 * G0


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 7, 42, 1234])
def test_ride_features_for_every_seed(seed: int) -> None:
    ride = Ride(seed=seed)
    tab = grid(ride)
    roll = np.abs(tab[:, 0]) * RAD
    assert 50.0 <= roll.max() <= 56.0
    assert ride.speed.min() >= 15.0 - 1e-6 and ride.speed.min() <= 15.05
    assert ride.speed.max() <= 60.0 + 1e-6 and ride.speed.max() >= 59.95
    decel = -ride.accel_long.min() / G0
    assert 0.75 <= decel <= 1.0 + 1e-9  # braking to about 1 g
    assert 0.25 <= ride.accel_long.max() / G0 <= 0.5 + 1e-9
    roll_rate = np.abs(tab[:, 3]) * RAD
    assert 60.0 <= roll_rate.max() <= 95.0  # chicane flicks
    assert np.abs(tab[:, 1]).max() * RAD < 1.0  # pitch: a few tenths of a degree
    assert {"hairpin", "deep", "chicane"} <= set(ride.plan)


def test_ride_is_smooth(ride: Ride) -> None:
    """No steps in the truth: consecutive 1 ms samples differ by what the rates allow."""
    tab = grid(ride)
    jumps = np.abs(np.diff(tab, axis=0)).max(axis=0)
    assert jumps[0] < 100 * DEG * ride.dt  # roll: below 100 deg/s
    assert np.all(jumps[3:6] < 200 * DEG * ride.dt)  # body rate derivatives below 200 deg/s^2
    assert np.all(jumps[6:9] < 100.0 * ride.dt)  # specific force jerk below 100 m/s^3 (1 g of brake in 0.3 s)
    # the Euler rates themselves are continuous (C2 angles): the roll acceleration is bounded
    phi_ddot = np.diff(tab[:, 3]) / ride.dt
    assert np.max(np.abs(phi_ddot)) * RAD < 300.0


def test_ride_seeds_are_reproducible_and_vary_the_track() -> None:
    a, b, c = Ride(seed=5), Ride(seed=5), Ride(seed=6)
    np.testing.assert_array_equal(grid(a), grid(b))
    assert a.plan == b.plan
    n = min(len(grid(a)), len(grid(c)))
    assert not np.allclose(grid(a)[:n], grid(c)[:n])
    assert not np.allclose(a.position_ned[:n], c.position_ned[:n])
    # the laps after the first are seeded too: the same seed rides the same track for ever
    for t in (a.lap_end + 7.3, 1000.0):
        sa, sb, sc = a.sample(t), b.sample(t), c.sample(t)
        np.testing.assert_array_equal(sa.euler, sb.euler)
        np.testing.assert_array_equal(sa.velocity, sb.velocity)
        assert not np.allclose(sa.velocity, sc.velocity)
    assert a.plans[1] == b.plans[1] and len(a.plans) >= 8


def test_ride_duration_and_interpolation() -> None:
    ride = Ride(seed=0, duration=30.0)
    assert ride.duration == 30.0 and ride.sample(30.0).t == 30.0
    assert 30.0 <= ride.lap_end < 60.0  # the first lap ends on a straight after its last element
    np.testing.assert_array_equal(ride.sample(-1.0).omega, ride.sample(0.0).omega)
    # interpolation, not indexing: halfway between two grid points
    s0, s1, sm = ride.sample(10.0), ride.sample(10.001), ride.sample(10.0005)
    np.testing.assert_allclose(sm.specific_force, 0.5 * (s0.specific_force + s1.specific_force), atol=1e-12)


def test_knots_profile_is_c1_with_exact_derivative() -> None:
    k = Knots()
    k.to(1.0, 2.0)
    k.hold_until(1.5)
    k.to(3.0, -1.0)
    t = np.linspace(-0.5, 3.5, 40001)
    y, dy = k.eval(t)
    assert y[0] == 0.0 and y[-1] == -1.0 and abs(y[np.searchsorted(t, 1.2)] - 2.0) < 1e-12
    np.testing.assert_allclose(np.gradient(y, t), dy, atol=1e-3)
    with pytest.raises(ValueError):
        k.to(2.0, 5.0)


# --- stepper ------------------------------------------------------------------------------------------------
def test_stepper_roll_only_at_rest_with_exact_specific_force() -> None:
    st = Stepper(seed=0)
    for t in np.linspace(0, st.duration, 997):
        s = st.sample(float(t))
        phi = s.euler[0]
        assert s.euler[1] == 0.0 and s.euler[2] == 0.0
        assert s.omega[1] == 0.0 and s.omega[2] == 0.0
        np.testing.assert_array_equal(s.velocity, np.zeros(3))
        np.testing.assert_allclose(s.specific_force, specific_force(phi, 0.0, 0.0, np.zeros(3)), atol=1e-12)
        np.testing.assert_allclose(s.omega, body_rates(phi, 0.0, np.array([s.omega[0], 0.0, 0.0])), atol=1e-12)


def test_stepper_rate_integrates_to_the_roll() -> None:
    st = Stepper(seed=0)
    h = 0.0005
    t = np.arange(0.0, st.duration + h / 2, h)
    samples = [st.sample(float(x)) for x in t]
    p = np.array([s.omega[0] for s in samples])
    phi = np.array([s.euler[0] for s in samples])
    integral = phi[0] + np.concatenate(([0.0], np.cumsum(0.5 * h * (p[1:] + p[:-1]))))
    assert np.max(np.abs(integral - phi)) * RAD < 0.05
    assert np.max(np.abs(p)) * RAD < 1.5 * 30.0  # the commanded rate (<= 30 deg/s) plus the ripple


def test_stepper_quantised_to_microsteps_at_dwell_and_sweeps_to_45() -> None:
    assert MICROSTEP_DEG == pytest.approx(0.1125)
    st = Stepper(seed=3)
    assert st.amplitude_deg == 45.0 and 40.0 <= st.duration <= 90.0
    seen = set()
    for start, end, roll_deg in st.dwells:
        for t in np.linspace(start, end, 7):
            s = st.sample(float(t))
            steps = s.euler[0] * RAD / MICROSTEP_DEG
            assert abs(steps - round(steps)) < 1e-9
            assert s.euler[0] * RAD == pytest.approx(roll_deg, abs=1e-9) and s.omega[0] == 0.0
        seen.add(round(roll_deg, 6))
    assert seen == {0.0, 45.0, -45.0}
    roll = np.array([st.sample(float(t)).euler[0] for t in np.arange(0, st.duration, 0.001)]) * RAD
    assert roll.max() == pytest.approx(45.0, abs=1e-9) and roll.min() == pytest.approx(-45.0, abs=1e-9)
    # while moving, the roll passes through the microstep grid: every microstep position is visited
    steps = np.round(roll / MICROSTEP_DEG)
    assert set(np.arange(-400, 401)) <= set(steps.astype(int).tolist())


def test_stepper_microstep_ripple_and_rate_from_seed() -> None:
    smooth, rippled = Stepper(seed=1, ripple=0.0), Stepper(seed=1, ripple=1.0)
    assert smooth.rates_dps == rippled.rates_dps and all(20.0 <= r <= 30.0 for r in smooth.rates_dps)
    assert Stepper(seed=2).rates_dps != smooth.rates_dps
    t_mid = smooth.dwells[0][1] + 1.0  # cruising towards +45
    rates_smooth = [smooth.sample(t_mid + k * 1e-4).omega[0] for k in range(100)]
    rates_rippled = [rippled.sample(t_mid + k * 1e-4).omega[0] for k in range(100)]
    rate = rates_smooth[0]
    assert np.ptp(rates_smooth) < 1e-9 and 20 * DEG <= rate <= 30 * DEG
    # ripple 1: the rotor stops at every microstep and runs at twice the mean rate between them
    assert min(rates_rippled) < 0.02 * rate and max(rates_rippled) > 1.95 * rate
    period = MICROSTEP_DEG * DEG / rate  # one microstep
    mean = np.mean([rippled.sample(t_mid + k * period / 100).omega[0] for k in range(1000)])  # ten microsteps
    assert mean == pytest.approx(rate, rel=0.01)
    assert Stepper(rate_dps=25.0).rates_dps == [25.0, 25.0, 25.0]


# --- thermal ------------------------------------------------------------------------------------------------
def test_thermal_sweeps_0_to_80_slowly_at_rest() -> None:
    th = Thermal()
    assert th.duration == 2400.0
    temps = np.array([th.sample(float(t)).ambient_c for t in np.arange(0, th.duration + 1, 1.0)])
    assert temps[0] == 0.0 and temps[-1] == 80.0 and np.all(np.diff(temps) >= 0)
    assert np.max(np.diff(temps)) * 60 < 3.0  # below 3 degC per minute
    s = th.sample(1000.0)
    np.testing.assert_allclose(s.specific_force, [0.0, 0.0, -G0])
    assert not np.any(s.omega) and not np.any(s.velocity) and not np.any(s.euler)
    assert Thermal(duration=600.0, dwell_s=60.0).sample(300.0).ambient_c == pytest.approx(40.0)


# --- magcal -------------------------------------------------------------------------------------------------
def test_magcal_body_rates_integrate_to_the_euler_angles(magcal: Magcal) -> None:
    assert integrate_euler(magcal, 0.005, magcal.duration) * RAD < 0.05


def test_magcal_specific_force_integrates_to_the_velocity(magcal: Magcal) -> None:
    assert integrate_velocity(magcal, 0.005, magcal.duration) < 0.05


@pytest.mark.parametrize("seed", [0, 1, 9])
def test_magcal_covers_all_orientations_nearly_at_rest(seed: int) -> None:
    mc = Magcal(seed=seed)
    tab = grid(mc)
    roll, pitch = tab[:, 0] * RAD, tab[:, 1] * RAD
    assert roll.min() < -175 and roll.max() > 175 and np.all(np.abs(roll) <= 180.0)
    assert pitch.min() < -79 and pitch.max() > 79 and np.all(np.abs(pitch) <= 80.0 + 1e-9)
    assert np.ptp(mc.euler_unwrapped[:, 2]) * RAD >= 360.0
    assert np.abs(mc.accel_ned).max() < 0.06 * G0  # turned by hand, nearly at rest
    assert np.abs(tab[:, 3:6]).max() * RAD < 200.0  # within the gyro's 250 deg/s
    # the Earth field seen in body axes comes from every direction: all octants, no hole wider than 40 deg
    m = np.array(BOLOGNA_FIELD_NED)
    dirs = np.array([rotation_ned_to_body(*tab[i, 0:3]) @ m for i in range(0, len(tab), 20)])
    dirs /= np.linalg.norm(dirs, axis=1)[:, None]
    assert len({tuple(np.sign(d)) for d in dirs}) == 8
    k = np.arange(300) + 0.5  # a Fibonacci grid on the sphere
    z = 1 - 2 * k / 300
    grid_pts = np.column_stack((np.sqrt(1 - z * z) * np.cos(np.pi * (1 + 5 ** 0.5) * k),
                                np.sqrt(1 - z * z) * np.sin(np.pi * (1 + 5 ** 0.5) * k), z))
    hole = np.degrees(np.arccos(np.clip(grid_pts @ dirs.T, -1, 1)).min(axis=1)).max()
    assert hole < 40.0


def test_magcal_seeds_reproducible() -> None:
    np.testing.assert_array_equal(grid(Magcal(seed=4)), grid(Magcal(seed=4)))
    assert not np.allclose(grid(Magcal(seed=4)), grid(Magcal(seed=5)))


# --- registry and the node ----------------------------------------------------------------------------------
def test_registry_names_and_options() -> None:
    assert scenarios.NAMES == ("static", "sine", "ride", "stepper", "thermal", "magcal")
    for name in scenarios.NAMES:
        sc = scenarios.make(name, seed=2)
        assert sc.name == name and sc.seed == 2 and not sc.recorded
    assert scenarios.make("ride", seed=1, duration=20.0).duration == 20.0
    assert scenarios.make("thermal", duration=1200.0).duration == 1200.0
    with pytest.raises(ValueError, match="static, sine, ride, stepper, thermal, magcal"):
        scenarios.make("rdie")


@pytest.mark.parametrize("name", scenarios.NAMES)
def test_node_runs_every_scenario(name: str) -> None:
    sc = scenarios.make(name, seed=0)
    node = Node(VirtualClock(), scenario=sc, noise=Bmi160Noise.none())
    seen = []
    for _ in range(300):
        node.run(cycles=1)
        assert node.sample is not None
        seen.append(node.sample)
    last = seen[-1]
    assert last.t == pytest.approx(2.99, abs=1e-9)
    for s in seen:
        assert np.all(np.isfinite(s.accel_g)) and np.all(np.isfinite(s.gyro_dps)) and math.isfinite(s.temp_c)
        # the sensors read the truth (ideal noise; the range and the 20 Hz low-pass lag a little)
        f = sc.sample(s.t).specific_force / G0
        assert np.linalg.norm(s.accel_g) < 2.0 and np.max(np.abs(s.accel_g - f)) < 0.35
    if name in ("static", "thermal"):
        np.testing.assert_allclose(last.accel_g, [0.0, 0.0, -1.0], atol=2e-3)
        np.testing.assert_allclose(last.gyro_dps, [0.0, 0.0, 0.0], atol=0.05)
    if name == "stepper":  # the first dwell: level
        np.testing.assert_allclose(seen[200].accel_g, [0.0, 0.0, -1.0], atol=2e-3)
    if name == "thermal":
        assert last.temp_c < 5.0  # ambient 0 degC plus a little self-heating
    if name == "ride":  # the first straight: full throttle
        assert max(s.accel_g[0] for s in seen) > 0.2
    if name == "magcal":
        assert max(np.max(np.abs(s.gyro_dps)) for s in seen) > 30.0
