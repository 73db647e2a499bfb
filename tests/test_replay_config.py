"""Replaying recordings as the board would read them: readings clipped at the configured ranges (flagged
saturated), and the board's configuration for a run from the command line (``--set NAME=VALUE``)."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vimu.firmware_sim.config import Config
from vimu.firmware_sim.scenarios.telemetry import Telemetry, write_telemetry
from vimu.analysis.simulation import make_node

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
    return subprocess.run([sys.executable, "-m", "vimu", "simulate", *args], capture_output=True, text=True,
                          cwd=REPO, timeout=120)


@pytest.mark.slow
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


def _export(path: Path, params: dict[str, str], zero_gyro: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> Path:
    lines = ["format = 1", "[params]"] + [f'{k} = "{v}"' for k, v in params.items()]
    lines += ["[zero]", f"gyro = [{', '.join(str(v) for v in zero_gyro)}]"]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.slow
def test_config_file_gives_the_board_its_configuration_then_set_over_it(tmp_path: Path) -> None:
    """--config FILE.toml (the export format): parameters and zero offsets for the run, then --set over it; the
    IDs checked as a whole (can-id 0x0EC alone would cover the wheel-speed ID 0x0F0; with wheel-id 0x300 it does
    not), whatever the order in the file."""
    rec = _recording(tmp_path / "rec.csv")
    out = tmp_path / "o.csv"
    cfg = _export(tmp_path / "board.toml", {"can-id": "0x0EC", "wheel-id": "0x300", "gyro-range": "2000dps",
                                            "rate": "50Hz"}, zero_gyro=(0.0, 0.0, 5.0))
    base = ["--telemetry", str(rec), "--filter", "ahrs", "--out", str(out), "--json", "--duration", "2"]
    r = _simulate(*base, "--config", str(cfg))
    assert r.returncode == 0, r.stderr
    assert abs(len(out.read_text().splitlines()) - 1 - 100) <= 1  # 50 Hz from the file
    r = _simulate(*base, "--config", str(cfg), "--set", "rate=100")
    assert r.returncode == 0, r.stderr
    assert abs(len(out.read_text().splitlines()) - 1 - 200) <= 1  # --set wins over the file
    # the zero offset of the file is subtracted: a board at rest turns at -5 deg/s about z
    from vimu.firmware_sim.configfile import apply_export

    config = Config()
    apply_export(config, cfg)
    node = make_node(Telemetry(rec), "ahrs", config=config)
    node.run(cycles=20)
    assert node.sample is not None and float(node.sample.gyro_dps[2]) == pytest.approx(-5.0, abs=0.01)
    assert node.frames.base_id == 0x0EC and node.frames.wheel_id == 0x300


@pytest.mark.slow
@pytest.mark.parametrize("text,error", [
    ('format = 1\n[params]\ngyro-range = "3000"\n', "board.toml: gyro-range: 3000"),
    ('format = 1\n[params]\ncan-id = "0x0EC"\n', "board.toml: wheel-id 0x0F0 would be one of the node's own"),
    ('format = 1\n[params]\ngyro-rnage = "2000"\n', "unknown parameter 'gyro-rnage'"),
    ("format = 2\n", "unknown export format 2"),
    ("format = [1\n", "not TOML"),
])
def test_a_bad_config_file_is_one_line_and_exit_2(tmp_path: Path, text: str, error: str) -> None:
    rec = _recording(tmp_path / "rec.csv")
    bad = tmp_path / "board.toml"
    bad.write_text(text)
    r = _simulate("--telemetry", str(rec), "--filter", "ahrs", "--out", str(tmp_path / "o.csv"), "--config", str(bad))
    assert r.returncode == 2 and error in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "Traceback" not in r.stderr


@pytest.mark.slow
def test_run_takes_the_config_file_in_ram_and_says_so(tmp_path: Path) -> None:
    cfg = _export(tmp_path / "board.toml", {"rate": "50Hz", "filter": "ahrs"})
    store = tmp_path / "ee.json"
    r = subprocess.run([sys.executable, "-m", "vimu", "run", "-i", "virtual", "-c", f"cfg-{tmp_path.name}",
                        "--duration", "0.5", "--quiet", "--config-store", str(store), "--config", str(cfg)],
                       capture_output=True, text=True, cwd=REPO, timeout=60)
    assert r.returncode == 0, r.stderr
    assert f"configuration in RAM over the stored one (not saved): {cfg}" in r.stderr
    p50 = re.search(r"cycle p50 ([0-9.]+) ms", r.stderr)
    assert p50 is not None and float(p50.group(1)) == pytest.approx(20.0, abs=0.5)  # 50 Hz (a median, real time)
    assert not store.exists()  # nothing saved
    help_text = _simulate("--help").stdout
    assert "--config FILE.toml" in help_text and "--set NAME=VALUE" in help_text


def test_a_config_file_holds_no_ram_only_parameter_but_at_its_default(tmp_path: Path) -> None:
    """`mode` is RAM-only: a file that sets it (imported, pil-lockstep silenced the node) is refused naming it; at its
    default, as the exports before RAM-only parameters were left out wrote it, it is left out and the file loads."""
    from vimu.firmware_sim.configfile import read_export
    from vimu.firmware_sim.errors import ConfigError

    f = tmp_path / "board.toml"
    f.write_text('format = 1\n[params]\nmode = "pil-lockstep"\nrate = "50Hz"\n')
    with pytest.raises(ConfigError, match=r"board.toml: mode = pil-lockstep is RAM-only .*remove it from the file"):
        read_export(f)
    f.write_text('format = 1\n[params]\nmode = "normal"\nrate = "50Hz"\n')
    raw, _, _ = read_export(f)
    assert raw == {"rate": 50}
