"""The thesis' observability conclusions (section 2.4), reproduced numerically."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from firmware_sim import observability, scenarios

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def ride() -> scenarios.Scenario:
    return scenarios.make("ride", seed=0)


def test_gps_leaves_yaw_unobservable_without_horizontal_acceleration(ride: scenarios.Scenario) -> None:
    s = observability.observability(ride, "imu-gps", 40.0).summary()
    assert s["rank_max"] == 6 and s["rank_min"] == 5  # turns and braking reveal the yaw, straights do not
    assert set(s["unobservable_share"]) == {"yaw"}  # type: ignore[arg-type]
    st = observability.observability(scenarios.make("static"), "imu-gps", 10.0).summary()
    assert st["rank_max"] == 5 and st["unobservable_share"] == {"yaw": 1.0}


def test_magnetometer_never_observes_the_velocities(ride: scenarios.Scenario) -> None:
    s = observability.observability(ride, "imu-mag", 40.0).summary()
    assert s["rank_max"] <= 3
    share = s["unobservable_share"]
    assert share["vN"] == share["vE"] == share["vD"] == 1.0  # type: ignore[index]


def test_imu_alone_observes_nothing(ride: scenarios.Scenario) -> None:
    r = observability.observability(ride, "imu", 20.0)
    assert r.summary()["rank_max"] == 0
    assert r.p_att_eig[-1].min() >= r.p_att_eig[0].min()  # the attitude covariance only grows


def test_cli_json() -> None:
    r = subprocess.run([sys.executable, "-m", "tools.cli", "observability", "--setup", "imu-gps", "--scenario",
                        "static", "--duration", "5", "--json"], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["unobservable_share"] == {"yaw": 1.0}
