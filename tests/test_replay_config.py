"""Replaying recordings as the board would read them: readings clipped at the configured ranges (flagged
saturated), and the board's configuration for a run from the command line (``--set NAME=VALUE``)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from firmware_sim.config import Config
from firmware_sim.scenarios.telemetry import Telemetry, write_telemetry
from firmware_sim.simulation import make_node

REPO = Path(__file__).resolve().parents[1]


def _recording(path: Path) -> Path:
    n = 300
    t = np.arange(n) * 0.01
    accel = np.tile([0.0, 0.0, -1.0], (n, 1))
    gyro = np.zeros((n, 3))
    gyro[100:150, 2] = 600.0  # a fast spin: beyond the default 250 deg/s
    accel[100:150, 0] = 12.0  # and a knock beyond the default 8 g
    write_telemetry(path, t, accel, gyro)
    return path


@pytest.mark.parametrize("ranges,expect", [((8, 250), (8.0, 250.0, True)), ((16, 2000), (12.0, 600.0, False))])
def test_replayed_readings_are_clipped_at_the_configured_ranges(tmp_path: Path, ranges: tuple[int, int],
                                                                expect: tuple[float, float, bool]) -> None:
    cfg = Config()
    cfg.set("accel-range", ranges[0])
    cfg.set("gyro-range", ranges[1])
    node = make_node(Telemetry(_recording(tmp_path / "rec.csv")), "ahrs", config=cfg)
    node.run(cycles=120)
    s = node.sample
    assert s is not None
    assert float(s.accel_g[0]) == pytest.approx(expect[0], rel=1e-3)
    assert float(s.gyro_dps[2]) == pytest.approx(expect[1], rel=2e-3)  # full scale: 32767 LSB, 249.75 deg/s
    assert node.saturated is expect[2]


def _simulate(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "tools.cli", "simulate", *args], capture_output=True, text=True,
                          cwd=REPO, timeout=120)


def test_set_gives_the_board_its_configuration_and_checks_it(tmp_path: Path) -> None:
    rec = _recording(tmp_path / "rec.csv")
    out = tmp_path / "o.csv"
    base = ["--telemetry", str(rec), "--filter", "ahrs", "--out", str(out), "--json"]
    assert _simulate(*base).returncode == 0
    r = _simulate(*base, "--set", "gyro-rang=2000")
    assert r.returncode == 2 and "did you mean gyro-range" in r.stderr and not r.stdout
    r = _simulate(*base, "--set", "gyro-range=3000")
    assert r.returncode == 2 and "is not one of" in r.stderr
    r = _simulate(*base, "--set", "rate=50", "--duration", "2")
    assert r.returncode == 0, r.stderr
    rows = out.read_text().splitlines()
    assert abs(len(rows) - 1 - 100) <= 1  # 2 s at 50 Hz
