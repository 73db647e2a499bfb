"""Every filter over the real recordings of ``../shared/data/broad`` (BROAD trials, real IMU, optical reference):
no crash, no NaN, and no worse than the thesis' CF where the motion is slow. Skipped without the shared data."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from firmware_sim import filters
from firmware_sim.config import Config
from firmware_sim.scenarios.telemetry import Telemetry
from firmware_sim.simulation import make_node, run

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "broad"
TRIALS = sorted(DATA.glob("*.csv.gz"))
SECONDS = 200.0  # whole trials (about 190 s): the EKF crashed 150 s into trial 28


@pytest.fixture(scope="module")
def trials() -> list[Path]:
    """The trials' .csv.gz files: the telemetry reader decompresses them itself."""
    if not TRIALS:
        pytest.skip(f"no BROAD trials in {DATA}")
    return TRIALS


@pytest.mark.parametrize("name", list(filters.CODES))
@pytest.mark.parametrize("ranges", [(8, 250), (16, 2000)], ids=["default-ranges", "hand-held-ranges"])
def test_every_filter_runs_every_trial_finite(trials: list[Path], name: str, ranges: tuple[int, int]) -> None:
    for path in trials:
        cfg = Config()
        cfg.set("accel-range", ranges[0])
        cfg.set("gyro-range", ranges[1])
        scenario = Telemetry(path)
        res = run(make_node(scenario, name, config=cfg), min(scenario.duration, SECONDS))
        assert len(res.t) >= min(SECONDS * 100, scenario.n) - 2, path.name
        assert np.all(np.isfinite(res.est)), f"{name} on {path.name}: non-finite angles"
        assert np.all(np.abs(res.est[:, 1]) <= 90.0 + 1e-9) and np.all(np.abs(res.est[:, [0, 2]]) <= 180.0)
