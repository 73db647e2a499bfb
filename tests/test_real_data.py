"""Every filter over the real recordings of ``../shared/data/broad`` (BROAD trials, real IMU, optical reference):
no crash, no NaN, and no worse than the thesis' CF where the motion is slow. Skipped without the shared data."""
from __future__ import annotations

import gzip
from pathlib import Path

import numpy as np
import pytest

from vimu.firmware_sim import filters
from vimu.firmware_sim.config import Config
from vimu.firmware_sim.scenarios.telemetry import Telemetry
from vimu.analysis.simulation import make_node, run

pytestmark = pytest.mark.slow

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


#: the trials' Earth field (N, E, D uT, the data's README)
FIELDS = {"02": (15.66, 0.12, 40.87), "10": (13.00, 0.07, 39.50), "15": (13.00, 0.08, 39.78),
          "25": (16.99, 0.23, 40.92), "28": (15.48, 0.42, 41.86)}


def _down(euler_deg: np.ndarray) -> np.ndarray:
    r, p = np.radians(euler_deg[:, 0]), np.radians(euler_deg[:, 1])
    return np.column_stack((-np.sin(p), np.sin(r) * np.cos(p), np.cos(r) * np.cos(p)))


def _inclination_rmse(path: Path, name: str) -> tuple[float, float]:
    """(inclination RMSE over the motion phases, deg; fallback share) of ``name`` on a trial, configured as
    ``bench/bench_broad.py`` does (hand-held ranges, the trial's field)."""
    import csv

    with gzip.open(path, "rt", newline="") as f:
        rows = list(csv.DictReader(f))
    w, x, y, z = (np.array([float(r[k]) if r[k] else np.nan for r in rows]) for k in ("qw", "qx", "qy", "qz"))
    true = np.column_stack((2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)))
    move = np.array([float(r["movement"]) for r in rows])
    cfg = Config()
    cfg.set("accel-range", 16)
    cfg.set("gyro-range", 2000)
    for axis, value in zip("ned", FIELDS[path.name[:2]]):
        cfg.set(f"mag-field-{axis}", value)
    scenario = Telemetry(path)
    res = run(make_node(scenario, name, config=cfg), scenario.duration)
    n = min(len(res.est), len(true))
    est = _down(res.est[:n])
    keep = (move[:n] > 0.5) & np.all(np.isfinite(true[:n]), axis=1)
    cos = np.clip(np.sum(est[keep] * true[:n][keep], axis=1), -1.0, 1.0)
    return float(np.sqrt(np.mean(np.degrees(np.arccos(cos)) ** 2))), float(np.mean(res.fallback))


@pytest.mark.parametrize("name", ["ekf-mag", "ekf-gps", "ekf-gps-mag"])
def test_the_ekfs_without_velocity_aiding_fall_back_and_score_like_ahrs(trials: list[Path], name: str) -> None:
    """Issue 9 (a): no GPS on the BROAD trials, so no EKF can observe the inclination (ekf-mag never could: the
    magnetometer leaves the rotation about the field unobservable, and it tilts the vertical by 0.36 of its angle
    here). They fall back to ahrs and score within 10 % of it (ekf-mag was 8-28 deg off, 19-71x ahrs)."""
    for path in trials:
        ref, _ = _inclination_rmse(path, "ahrs")
        rmse, share = _inclination_rmse(path, name)
        assert np.isfinite(rmse) and rmse <= 1.1 * ref, f"{name} on {path.name}: {rmse:.2f} deg vs ahrs {ref:.2f}"
        assert share > 0.99, f"{name} on {path.name}: fallback {100 * share:.1f} % of the time"
