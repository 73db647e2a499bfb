"""Telemetry replay: the CSV format, its errors, zero-order hold, GPS fixes delivered once, and a node replaying it."""
from __future__ import annotations

import math
import subprocess
from pathlib import Path

import numpy as np
import pytest

from vimu.firmware_sim.clock import VirtualClock
from vimu.firmware_sim.errors import TelemetryError, VimuError
from vimu.firmware_sim.node import Node
from vimu.firmware_sim.scenarios.telemetry import Telemetry, write_telemetry
from vimu.firmware_sim.sensors.bmi160 import Bmi160Noise

N = 60
FIX_ROWS = [0, 10, 20, 25, 26, 40, 59]


def recording(n: int = N, t0: float = 100.0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(7)
    gps = np.full((n, 3), np.nan)
    for i in FIX_ROWS:
        gps[i] = rng.normal(0.0, 20.0, 3)
    return {
        "t": t0 + 0.01 * np.arange(n),
        "accel_g": rng.normal(0.0, 0.5, (n, 3)) + [0.0, 0.0, -1.0],
        "gyro_dps": rng.normal(0.0, 30.0, (n, 3)),
        "mag": rng.normal(0.0, 40.0, (n, 3)),
        "gps": gps,
        "temp": 30.0 + rng.normal(0.0, 1.0, n),
        "truth_deg": rng.uniform(-90.0, 90.0, (n, 3)),
    }


@pytest.fixture
def rec_path(tmp_path: Path) -> tuple[Path, dict[str, np.ndarray]]:
    rec = recording()
    path = tmp_path / "ride.csv"
    Telemetry.write(path, rec["t"], rec["accel_g"], rec["gyro_dps"], mag=rec["mag"], gps=rec["gps"],
                    temp=rec["temp"], truth_deg=rec["truth_deg"])
    return path, rec


def write_text(tmp_path: Path, text: str, name: str = "t.csv") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


MINIMAL = "t,ax,ay,az,gx,gy,gz\n0.00,0,0,-1,0,0,0\n0.01,0.1,0,-1,0,0,5\n0.02,0.2,0,-1,0,0,10\n"


# --- format ---------------------------------------------------------------------------------------------------
def test_round_trip_through_the_writer(rec_path: tuple[Path, dict[str, np.ndarray]]) -> None:
    path, rec = rec_path
    tel = Telemetry(path)
    assert tel.recorded and tel.has_mag and tel.has_gps and tel.has_truth and tel.n == N
    assert tel.duration == pytest.approx(0.01 * (N - 1) + 0.01)
    header = "t,ax,ay,az,gx,gy,gz,mx,my,mz,vn,ve,vd,temp,roll_true,pitch_true,yaw_true"
    assert path.read_text().splitlines()[0] == header
    for i in range(N):
        r = tel.readings(0.01 * i)
        np.testing.assert_array_equal(r.accel_g, rec["accel_g"][i])  # shortest round-trip floats: exact
        np.testing.assert_array_equal(r.gyro_dps, rec["gyro_dps"][i])
        assert r.mag_ut is not None
        np.testing.assert_array_equal(r.mag_ut, rec["mag"][i])
        assert r.temp_c == rec["temp"][i] and r.saturated is False
        if i in FIX_ROWS:
            assert r.gps_vel is not None
            np.testing.assert_array_equal(r.gps_vel, rec["gps"][i])
        else:
            assert r.gps_vel is None
        s = tel.sample(0.01 * i)
        np.testing.assert_allclose(s.euler, np.radians(rec["truth_deg"][i]), rtol=1e-15)
        assert np.all(np.isnan(s.omega)) and np.all(np.isnan(s.specific_force)) and np.all(np.isnan(s.velocity))


def test_minimal_file_defaults(tmp_path: Path) -> None:
    tel = Telemetry(write_text(tmp_path, MINIMAL))
    assert not (tel.has_mag or tel.has_gps or tel.has_truth)
    r = tel.readings(0.01)
    assert r.temp_c == 25.0 and r.mag_ut is None and r.gps_vel is None
    np.testing.assert_array_equal(r.gyro_dps, [0.0, 0.0, 5.0])
    assert np.all(np.isnan(tel.sample(0.0).euler))
    assert tel.duration == pytest.approx(0.03)


def test_column_order_and_unknown_columns(tmp_path: Path, rec_path: tuple[Path, dict[str, np.ndarray]]) -> None:
    path, rec = rec_path
    lines = [line.split(",") for line in path.read_text().splitlines()]
    header = lines[0]
    order = np.random.default_rng(3).permutation(len(header)).tolist()
    shuffled = [[" Speed_KMH ", *[row[k] for k in order], "note"] for row in lines]
    shuffled[0] = [" Speed_KMH ", *[header[k].upper() if k % 2 else f" {header[k]} " for k in order], "note"]
    for row in shuffled[1:]:
        row[0], row[-1] = "123.4", "free text"
    other = write_text(tmp_path, "\n".join(",".join(r) for r in shuffled) + "\n\n", "shuffled.csv")
    a, b = Telemetry(path), Telemetry(other)
    for field in ("accel_g", "gyro_dps", "mag_ut", "gps_vel", "temp_c", "truth_deg", "t_rel"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))


def test_quoted_cells_and_crlf(tmp_path: Path) -> None:
    text = 't,"ax",ay,az,gx,gy,gz,comment\r\n0,0,0,-1,0,0,0,"a, b"\r\n0.01,"0.5",0,-1,0,0,0,"x"\r\n'
    tel = Telemetry(write_text(tmp_path, text))
    np.testing.assert_array_equal(tel.readings(0.01).accel_g, [0.5, 0.0, -1.0])


# --- errors ---------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("text, words", [
    ("", ["empty"]),
    ("\n\n", ["empty"]),
    ("t,ax,ay,az,gx,gy,gz\n", ["no data rows"]),
    ("t,ax,ay,az,gx,gy\n0,0,0,-1,0,0\n", ["line 1", "'gz'", "missing"]),
    ("time,ax,ay,az,gx,gy,gz\n0,0,0,-1,0,0,0\n", ["line 1", "'t'"]),
    ("t,ax,ay,az,gx,gy,gz,mx,my\n0,0,0,-1,0,0,0,1,2\n", ["line 1", "'mz'"]),
    ("t,ax,ay,az,gx,gy,gz,vn,vd\n0,0,0,-1,0,0,0,,\n", ["line 1", "'ve'"]),
    ("t,ax,ay,az,gx,gy,gz,ax\n0,0,0,-1,0,0,0,0\n", ["line 1", "'ax'", "twice"]),
    ("t,ax,ay,az,gx,gy,gz\n0,0,0,-1,0,0,0\n0.01,0,x1,-1,0,0,0\n", ["line 3", "'ay'", "'x1'"]),
    ("t,ax,ay,az,gx,gy,gz\n0,0,0,-1,0,0,0\n\n0.01,0,0,-1,0,,0\n", ["line 4", "'gy'", "empty"]),
    ("t,ax,ay,az,gx,gy,gz\n0,0,0,-1,0,0,0\n0.01,0,0,nan,0,0,0\n", ["line 3", "'az'", "finite"]),
    ("t,ax,ay,az,gx,gy,gz\n0,0,0,-1,0,0,0\n0.01,0,0,-1,0\n", ["line 3", "'gy'", "missing"]),
    ("t,ax,ay,az,gx,gy,gz\n0,0,0,-1,0,0,0\n0.01,0,0,-1,0,0,0,9\n", ["line 3", "8 cells"]),
    ("t,ax,ay,az,gx,gy,gz\n0,0,0,-1,0,0,0\n0.01,0,0,-1,0,0,0\n0.01,0,0,-1,0,0,0\n", ["line 4", "'t'", "increase"]),
    ("t,ax,ay,az,gx,gy,gz\n0.02,0,0,-1,0,0,0\n0.01,0,0,-1,0,0,0\n", ["line 3", "'t'"]),
    ("t,ax,ay,az,gx,gy,gz,vn,ve,vd\n0,0,0,-1,0,0,0,1,,3\n", ["line 2", "'ve'", "GPS"]),
    ("t,ax,ay,az,gx,gy,gz,temp\n0,0,0,-1,0,0,0,warm\n", ["line 2", "'temp'"]),
])
def test_errors_name_the_line_and_column(tmp_path: Path, text: str, words: list[str]) -> None:
    path = write_text(tmp_path, text)
    with pytest.raises(TelemetryError) as info:
        Telemetry(path)
    msg = str(info.value)
    assert str(path) in msg
    for w in words:
        assert w in msg, msg
    assert isinstance(info.value, VimuError) and isinstance(info.value, ValueError)


def test_missing_file_is_a_telemetry_error(tmp_path: Path) -> None:
    with pytest.raises(TelemetryError, match="cannot read"):
        Telemetry(tmp_path / "nope.csv")


def test_error_line_numbers_count_multiline_quoted_cells(tmp_path: Path) -> None:
    text = 't,ax,ay,az,gx,gy,gz,note\n0,0,0,-1,0,0,0,"two\nlines"\n0.01,0,0,-1,0,0,bad,x\n'
    with pytest.raises(TelemetryError, match=r"line 4: column 'gz'"):
        Telemetry(write_text(tmp_path, text))


def test_empty_truth_cells_are_unknown(tmp_path: Path) -> None:
    text = "t,ax,ay,az,gx,gy,gz,roll_true,pitch_true,yaw_true\n0,0,0,-1,0,0,0,10,,\n0.01,0,0,-1,0,0,0,,,\n"
    tel = Telemetry(write_text(tmp_path, text))
    assert tel.has_truth
    e0, e1 = tel.sample(0.0).euler, tel.sample(0.01).euler
    assert e0[0] == pytest.approx(math.radians(10)) and math.isnan(e0[1]) and np.all(np.isnan(e1))


# --- replay ---------------------------------------------------------------------------------------------------
def test_zero_order_hold_relative_to_the_first_row(rec_path: tuple[Path, dict[str, np.ndarray]]) -> None:
    path, rec = rec_path  # the file starts at t = 100 s
    tel = Telemetry(path)
    assert tel.row_at(0.0) == 0 and tel.row_at(-5.0) == 0
    assert tel.row_at(0.03 - 1e-7) == 3  # within the 1 us tolerance
    assert tel.row_at(0.03 - 1e-5) == 2
    assert tel.row_at(0.0349) == 3 and tel.row_at(1e6) == N - 1
    np.testing.assert_array_equal(tel.readings(0.0349).accel_g, rec["accel_g"][3])


def test_gps_fix_delivered_exactly_once(rec_path: tuple[Path, dict[str, np.ndarray]]) -> None:
    path, rec = rec_path
    tel = Telemetry(path)
    assert tel.n_fixes == len(FIX_ROWS)
    r = tel.readings(0.0)
    assert r.gps_vel is not None
    assert tel.readings(0.0).gps_vel is None and tel.readings(0.004).gps_vel is None  # same row again
    # skipping rows 1..24: the latest fix among them (row 20) comes once, row 10's is superseded
    r = tel.readings(0.24)
    assert r.gps_vel is not None
    np.testing.assert_array_equal(r.gps_vel, rec["gps"][20])
    assert tel.readings(0.24).gps_vel is None
    got = [i for i in range(25, N) if tel.readings(0.01 * i).gps_vel is not None]
    assert got == [25, 26, 40, 59]
    assert tel.readings(10.0).gps_vel is None  # held after the end: the last fix is not repeated
    tel.rewind()
    assert tel.readings(0.0).gps_vel is not None


def test_gps_after_time_goes_back(rec_path: tuple[Path, dict[str, np.ndarray]]) -> None:
    path, _ = rec_path
    tel = Telemetry(path)
    [tel.readings(0.01 * i) for i in range(30)]
    assert tel.readings(0.10).gps_vel is not None  # back to a fix row: replayed from there
    assert tel.readings(0.11).gps_vel is None and tel.readings(0.20).gps_vel is not None


def test_writer_accepts_a_fix_list_and_rejects_bad_shapes(tmp_path: Path) -> None:
    path = tmp_path / "w.csv"
    t = [0.0, 0.01, 0.02]
    acc = [[0, 0, -1]] * 3
    gyro = [[0, 0, 0]] * 3
    write_telemetry(path, t, acc, gyro, gps=[None, [1.0, 2.0, 3.0], None])
    lines = path.read_text().splitlines()
    assert lines[1].endswith(",,,") and lines[2].endswith(",1.0,2.0,3.0")
    tel = Telemetry(path)
    assert tel.n_fixes == 1 and not tel.has_mag
    with pytest.raises(ValueError, match="accel_g"):
        write_telemetry(path, t, acc[:2], gyro)


# --- the node replaying a file --------------------------------------------------------------------------------
def test_node_replays_the_file(rec_path: tuple[Path, dict[str, np.ndarray]]) -> None:
    path, rec = rec_path
    node = Node(VirtualClock(), scenario=Telemetry(path), noise=Bmi160Noise.none())
    fixes = []
    for i in range(N + 5):
        node.run(cycles=1)
        s = node.sample
        assert s is not None
        j = min(i, N - 1)
        assert s.t == pytest.approx(0.01 * i, abs=1e-9)
        np.testing.assert_allclose(s.accel_g, rec["accel_g"][j], rtol=0, atol=1e-12)
        np.testing.assert_allclose(s.gyro_dps, rec["gyro_dps"][j], rtol=0, atol=1e-12)
        assert s.temp_c == pytest.approx(rec["temp"][j])
        assert s.mag_ut is not None
        np.testing.assert_allclose(s.mag_ut, rec["mag"][j], atol=1e-12)
        if s.gps_vel is not None:
            np.testing.assert_array_equal(s.gps_vel, rec["gps"][j])
            fixes.append(i)
    assert fixes == FIX_ROWS


# --- a recording ends; --loop replays it again -------------------------------------------------------------------
REPO = Path(__file__).resolve().parents[1]


def _run_node(tmp_path: Path, *argv: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    import os
    import sys

    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "vimu", "run", "-i", "virtual", "-c", f"tel-{tmp_path.name}",
                           "--config-store", str(tmp_path / "ee.json"), "--quiet", *argv], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=timeout)


def test_run_stops_at_the_end_of_the_file(rec_path: tuple[Path, dict[str, np.ndarray]], tmp_path: Path) -> None:
    path, _ = rec_path
    for timing in (["--virtual-time"], []):
        r = _run_node(tmp_path, "--telemetry", str(path), *timing)
        assert r.returncode == 0, r.stderr
        assert r.stdout == ""
        ends = [ln for ln in r.stderr.splitlines() if "end of the telemetry file" in ln]
        assert len(ends) == 1 and str(path) in ends[0] and "--loop" in ends[0], r.stderr
        assert f"stopped after {N} cycles" in r.stderr, r.stderr  # one cycle per row, no more


def test_run_loops_the_file_with_loop(rec_path: tuple[Path, dict[str, np.ndarray]], tmp_path: Path) -> None:
    path, _ = rec_path
    r = _run_node(tmp_path, "--telemetry", str(path), "--loop", "--virtual-time", "--duration", "3")
    assert r.returncode == 0, r.stderr
    assert "stopped after 300 cycles" in r.stderr and "end of the telemetry file" not in r.stderr


def test_a_looped_recording_starts_again_and_delivers_its_fixes_again(
        rec_path: tuple[Path, dict[str, np.ndarray]]) -> None:
    path, rec = rec_path
    tel = Telemetry(path, loop=True)
    assert tel.end is None and Telemetry(path).end == pytest.approx(N * 0.01)
    fixes = []
    for k in range(3 * N):
        r = tel.readings(0.01 * k)
        np.testing.assert_array_equal(r.accel_g, rec["accel_g"][k % N])
        if r.gps_vel is not None:
            fixes.append(k)
    assert fixes == [lap * N + i for lap in range(3) for i in FIX_ROWS]


def test_simulate_stops_at_the_end_of_the_file(rec_path: tuple[Path, dict[str, np.ndarray]], tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    from vimu.tools import cli

    path, _ = rec_path
    out = tmp_path / "est.csv"
    assert cli.main(["simulate", "--telemetry", str(path), "--filter", "cf", "--duration", "100",
                     "--out", str(out)]) == 0
    assert "ends after 0.6 s" in capsys.readouterr().err
    assert len(out.read_text().splitlines()) == N + 1
    assert cli.main(["simulate", "--scenario", "ride", "--loop", "--filter", "cf", "--out", str(out)]) == 2
    assert "--loop replays a --telemetry file" in capsys.readouterr().err


def test_simulate_warns_once_when_a_recording_goes_beyond_the_configured_ranges(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Issue 20: ``vimu simulate --telemetry`` clipped a recording beyond the configured ranges without a word (BROAD
    at the default ranges: roll RMS 0.82 deg against 0.37). One warning per sensor, with the --set that replays it,
    as ``vimu telemetry import`` says it; none once the ranges hold it."""
    from vimu.tools import cli

    n = 300
    t = np.arange(n) * 0.01
    gyro = np.zeros((n, 3))
    gyro[:, 0] = 600.0 * np.sin(2 * np.pi * t)  # beyond 250 and 500 deg/s
    accel = np.tile([0.0, 0.0, -1.0], (n, 1))
    accel[150, 1] = 12.0  # a kerb strike: beyond 8 g
    path = tmp_path / "hard.csv"
    write_telemetry(path, t, accel, gyro)
    out = tmp_path / "est.csv"
    assert cli.main(["simulate", "--telemetry", str(path), "--filter", "ahrs", "-o", str(out)]) == 0
    warnings = [ln for ln in capsys.readouterr().err.splitlines() if "warning" in ln]
    assert warnings == [
        "vimu simulate: warning: the telemetry's accel peaks at 12 g, beyond the configured range 8 g: replay with "
        "--set accel-range=16",
        "vimu simulate: warning: the telemetry's gyro peaks at 600 deg/s, beyond the configured range 250 deg/s: "
        "replay with --set gyro-range=1000"]
    assert cli.main(["simulate", "--telemetry", str(path), "--filter", "ahrs", "-o", str(out), "--set",
                     "accel-range=16", "--set", "gyro-range=1000"]) == 0
    assert "warning" not in capsys.readouterr().err
