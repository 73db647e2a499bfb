"""Every generated scenario stays physical for any duration: consistent across its joins (a new lap, a repeated
sweep, the turn of a temperature cycle) and long after its nominal length, and the node runs an hour of each in
virtual time with the accuracy it has in the first lap."""
from __future__ import annotations

import math
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np
import pytest

from vimu.firmware_sim import scenarios

from vimu.analysis import simulation
from vimu.firmware_sim.kinematics import GRAVITY_NED, euler_rate_matrix, rotation_ned_to_body
from vimu.firmware_sim.units import DEG, G0, RAD

pytestmark = pytest.mark.slow

HOUR = 3600.0


def _wrap(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi


def euler_drift(sc: scenarios.Scenario, t0: float, t1: float, h: float = 0.002) -> float:
    """RK4 of Theta_dot = M(Theta) omega(t) from the truth at ``t0`` to ``t1``: the largest angle error (rad)
    against the scenario's own angles on the way."""
    x = np.array(sc.sample(t0).euler, dtype=float)
    t, worst = t0, 0.0
    w0 = sc.sample(t).omega
    while t < t1 - 1e-9:
        wm, w1 = sc.sample(t + 0.5 * h).omega, sc.sample(t + h).omega
        k1 = euler_rate_matrix(x[0], x[1]) @ w0
        k2 = euler_rate_matrix(*(x + 0.5 * h * k1)[:2]) @ wm
        k3 = euler_rate_matrix(*(x + 0.5 * h * k2)[:2]) @ wm
        k4 = euler_rate_matrix(*(x + h * k3)[:2]) @ w1
        x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        t += h
        w0 = w1
        worst = max(worst, float(np.max(np.abs(_wrap(x - sc.sample(t).euler)))))
    return worst


def velocity_drift(sc: scenarios.Scenario, t0: float, t1: float, h: float = 0.002) -> float:
    """Trapezoid of v_dot = R(Theta)^T f + g (eq. 2.5) from the truth at ``t0``: the largest velocity error (m/s)."""
    def accel(t: float) -> tuple[np.ndarray, np.ndarray]:
        s = sc.sample(t)
        return rotation_ned_to_body(*s.euler).T @ s.specific_force + GRAVITY_NED, s.velocity

    a0, v = accel(t0)
    v = v.copy()
    t, worst = t0, 0.0
    while t < t1 - 1e-9:
        a1, v_true = accel(t + h)
        v = v + 0.5 * h * (a0 + a1)
        a0, t = a1, t + h
        worst = max(worst, float(np.max(np.abs(v - v_true))))
    return worst


def seams(sc: scenarios.Scenario) -> list[float]:
    """Where to look: the nominal end (where the old scenarios stopped moving) and the first joins."""
    nominal = sc.duration if sc.duration is not None else 120.0
    joins = [t for t in sc.joins(3.0 * nominal + 200.0)][:2]
    return sorted({nominal, *joins})


@pytest.mark.parametrize("name", scenarios.NAMES)
def test_kinematics_hold_across_every_join(name: str) -> None:
    sc = scenarios.make(name, seed=1)
    for t in seams(sc):
        # a window of 6 s around the seam: the angles integrate from the rates, the velocity from the force
        assert euler_drift(sc, t - 3.0, t + 3.0) * RAD < 0.02, f"{name}: angles at t={t:g}"
        assert velocity_drift(sc, t - 3.0, t + 3.0) < 0.02, f"{name}: velocity at t={t:g}"
        # and nothing jumps: 2 ms apart, every quantity moves by what its rate allows
        a, b = sc.sample(t - 0.001), sc.sample(t + 0.001)
        assert np.max(np.abs(_wrap(a.euler - b.euler))) < 300 * DEG * 0.002
        assert np.max(np.abs(a.omega - b.omega)) < 1000 * DEG * 0.002
        assert np.max(np.abs(a.specific_force - b.specific_force)) < 200.0 * 0.002
        assert np.max(np.abs(a.velocity - b.velocity)) < 2.0 * G0 * 0.002
        assert abs(a.ambient_c - b.ambient_c) < 0.01


def test_the_ride_is_still_a_ride_after_an_hour() -> None:
    ride = scenarios.make("ride", seed=3)
    t0 = HOUR
    assert euler_drift(ride, t0, t0 + 20.0) * RAD < 0.05 and velocity_drift(ride, t0, t0 + 20.0) < 0.05
    speeds, leans, rates = [], [], []
    for t in np.arange(t0, t0 + 300.0, 0.05):
        s = ride.sample(float(t))
        speed = float(np.linalg.norm(s.velocity))
        speeds.append(speed)
        leans.append(abs(s.euler[0]) * RAD)
        rates.append(np.abs(s.omega).max() * RAD)
        assert s.velocity[2] == 0.0  # a flat track
        # a balanced turn: the lean is the one the speed and the heading rate ask for
        phi, theta = s.euler[0], s.euler[1]
        psi_dot = (math.sin(phi) * s.omega[1] + math.cos(phi) * s.omega[2]) / math.cos(theta)
        assert abs(math.atan(speed * psi_dot / G0) - phi) * RAD < 0.01
    assert 15.0 - 1e-6 <= min(speeds) and max(speeds) <= 60.0 + 1e-6 and max(speeds) - min(speeds) > 15.0
    assert 25.0 < max(leans) <= 56.0 and max(rates) < 100.0
    assert len(ride.plans) > 20  # laps of about two minutes, each drawn from the seed


# --- an hour of each, in virtual time ----------------------------------------------------------------------------
#: scenario -> (filter, roll RMS bound, roll max bound, pitch RMS bound) in deg over the hour, after 5 s; the
#: bounds of the first lap (issue 3's accuracy report) with a margin, not tuned to this run
HOUR_RUNS: dict[str, tuple[str, float, float, float]] = {
    "static": ("cf", 0.2, 0.3, 0.2),
    "sine": ("ekf-gps", 0.35, 1.2, 0.5),
    "ride": ("ekf-gps", 0.4, 1.2, 0.75),
    "stepper": ("cf", 0.3, 1.1, 0.2),
    "thermal": ("cf", 0.8, 1.2, 0.9),  # no temperature compensation: the offsets drift with the chamber
    "magcal": ("cf", 1.5, 8.0, 0.6),
}


def _one_hour(name: str) -> dict[str, Any]:
    filt = HOUR_RUNS[name][0]
    r = simulation.simulate(scenarios.make(name, seed=0), filt, HOUR)
    e = r.errors()
    assert e is not None
    blocks = []
    keep = r.t >= simulation.CONVERGENCE_S
    for k in range(6):  # ten minutes each
        sel = (r.t[keep] >= 600.0 * k) & (r.t[keep] < 600.0 * (k + 1))
        blocks.append(float(np.sqrt(np.mean(e[sel, 0] ** 2))))
    return {"metrics": r.metrics(), "finite": bool(np.isfinite(r.est).all()), "t_end": float(r.t[-1]),
            "roll_abs": float(np.abs(r.est[:, 0]).max()), "pitch_abs": float(np.abs(r.est[:, 1]).max()),
            "blocks": blocks}


@pytest.fixture(scope="module")
def hour_runs() -> dict[str, dict[str, Any]]:
    """The six runs, two at a time (this machine's two cores; each takes 15-40 s of CPU)."""
    with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as pool:
        return dict(zip(HOUR_RUNS, pool.map(_one_hour, HOUR_RUNS)))


@pytest.mark.parametrize("name", list(HOUR_RUNS))
def test_an_hour_of_every_scenario_stays_finite_and_accurate(name: str, hour_runs: dict[str, dict[str, Any]]
                                                            ) -> None:
    run = hour_runs[name]
    m = run["metrics"]
    _, roll_rms, roll_max, pitch_rms = HOUR_RUNS[name]
    assert run["finite"] and run["t_end"] == pytest.approx(HOUR - 0.01)
    assert run["roll_abs"] <= 180.0 and run["pitch_abs"] <= 90.0
    assert m["cycles"] == 360_000
    assert m["roll_rms"] <= roll_rms and m["roll_max"] <= roll_max and m["pitch_rms"] <= pitch_rms, m
    # no slow divergence: the last ten minutes are as good as the rest
    blocks = run["blocks"]
    assert blocks[-1] <= 1.5 * max(blocks[:-1]) + 0.02, blocks
