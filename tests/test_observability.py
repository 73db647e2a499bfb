"""The thesis' observability conclusions (section 2.4), reproduced numerically."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vimu.firmware_sim import scenarios

from vimu.analysis import observability

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def ride() -> scenarios.Scenario:
    return scenarios.make("ride", seed=0)


@pytest.mark.slow
def test_gps_leaves_yaw_unobservable_without_horizontal_acceleration(ride: scenarios.Scenario) -> None:
    s = observability.observability(ride, "imu-gps", 40.0).summary()
    assert s["rank_max"] == 6 and s["rank_min"] == 5  # turns and braking reveal the yaw, straights do not
    # per window: the rotation about the specific force, the vertical on a straight (yaw), tilted through a sustained
    # acceleration (it moves the vertical); the windows together reveal everything
    assert set(s["unobservable_share"]) == {"yaw", "inclination"}  # type: ignore[arg-type]
    assert s["run_rank"] == 6 and s["run_unobservable"] == [] and s["filter"]["inclination_observable"]  # type: ignore[index]
    st = observability.observability(scenarios.make("static"), "imu-gps", 10.0).summary()
    assert st["rank_max"] == 5 and st["unobservable_share"] == {"yaw": 1.0}
    assert st["run_unobservable"] == ["yaw"] and st["run_unobservable_axis_ned"] == pytest.approx([0, 0, 1], abs=1e-6)


@pytest.mark.slow
def test_magnetometer_never_observes_the_velocities(ride: scenarios.Scenario) -> None:
    s = observability.observability(ride, "imu-mag", 40.0).summary()
    assert s["rank_max"] <= 3
    share = s["unobservable_share"]
    assert share["vN"] == share["vE"] == share["vD"] == 1.0  # type: ignore[index]


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["static", "ride"])
def test_magnetometer_leaves_the_rotation_about_the_field_and_so_the_inclination_unobservable(scenario: str) -> None:
    """A single field vector: the rotation about it is unobservable in every window, for any motion (the rank does
    not reach 3 for the attitude even on the ride, where forward Euler on the Euler angles used to fake it), and it
    tilts the vertical by |m_h| / |m| = 0.51 of its angle: the analysis says so, and so does the filter, which
    therefore outputs its backup from the start, once, and stays there."""
    from vimu.firmware_sim.sensors.bm1422 import BOLOGNA_FIELD_NED

    s = observability.observability(scenarios.make(scenario, seed=0), "imu-mag", 20.0).summary()
    assert s["rank_max"] == 2 and s["unobservable_share"]["inclination"] == 1.0  # type: ignore[index]
    assert s["inclination_observable_share"] == 0.0 and "inclination" in s["run_unobservable"]  # type: ignore[operator]
    m = np.array(BOLOGNA_FIELD_NED, dtype=float)
    axis = np.array(s["run_unobservable_axis_ned"])
    assert np.degrees(np.arccos(min(1.0, abs(float(axis @ m)) / np.linalg.norm(m)))) < 0.5  # rounded to 1e-4
    f = s["filter"]
    assert f["inclination_observable"] is False  # type: ignore[index]
    assert f["unobservable_axis_ned"] == pytest.approx(list(axis), abs=1e-3)  # type: ignore[index]
    assert f["fallbacks"] == 1 and f["fallback_share"] == 1.0 and "inclination" in f["reason"]  # type: ignore[index]
    # the roll variance the analysis reports is the filter's (P[3, 3]: at least the smallest eigenvalue, which is
    # what the issue had quoted as the roll variance), and the variance along the unobservable axis is the large one
    smallest = min(s["p_attitude_eig_deg2_end"])  # type: ignore[type-var]
    assert s["p_roll_var_deg2_end"] >= smallest  # type: ignore[operator]
    assert s["p_unobservable_axis_var_deg2_end"] > 100 * smallest  # type: ignore[operator]


def test_imu_alone_observes_nothing(ride: scenarios.Scenario) -> None:
    r = observability.observability(ride, "imu", 20.0)
    assert r.summary()["rank_max"] == 0
    assert r.p_att_eig[-1].min() >= r.p_att_eig[0].min()  # the attitude covariance only grows


@pytest.mark.slow
def test_cli_json() -> None:
    r = subprocess.run([sys.executable, "-m", "vimu", "observability", "--setup", "imu-gps", "--scenario",
                        "static", "--duration", "5", "--json"], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["unobservable_share"] == {"yaw": 1.0}
