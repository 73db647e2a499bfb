"""``vimu telemetry import``: logs in other axes, units and rates become vimu telemetry whose accelerometer reads the
known tilt at rest (sign included) and whose gyro axes map alike; resampling, the report (gaps, ranges, JSON), the
range warning, .csv.gz in and out (also through ``vimu simulate``), the quaternion reference, and every bad input as
one line with exit 2. No bus: every command here is a file tool."""
from __future__ import annotations

import csv
import gzip
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from vimu.firmware_sim.errors import TelemetryError
from vimu.firmware_sim.filters.complementary import accel_angles
from vimu.firmware_sim.kinematics import rotation_ned_to_body
from vimu.firmware_sim.scenarios.telemetry import Telemetry
from vimu.firmware_sim.units import DEG, G0
from vimu.tools import cli
from vimu.analysis import telemetry_import as imp

ROLL, PITCH, YAW = 10.0, -5.0, 30.0  # deg, ZYX: right side down 10 deg, nose down 5 deg
RATES_FRD = np.array([5.0, -3.0, 20.0])  # deg/s: every axis distinct and signed
MAG_NED = np.array([20.0, 1.0, 45.0])  # uT
#: v_frd = A v_in for the input conventions under test
A_FLU = np.diag([1.0, -1.0, -1.0])
A_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
T_ENU = A_ENU  # v_ned = T v_enu: the same swap and sign
BROAD = Path(__file__).resolve().parents[2] / "shared" / "data" / "broad"


def r_ned_frd(roll: float = ROLL, pitch: float = PITCH, yaw: float = YAW) -> np.ndarray:
    return rotation_ned_to_body(roll * DEG, pitch * DEG, yaw * DEG).T


def at_rest_frd(n: int) -> dict[str, np.ndarray]:
    """Specific force (g), rates (deg/s) and field (uT) in FRD of a board at rest at ROLL, PITCH, YAW."""
    rbn = r_ned_frd().T
    f = rbn @ np.array([0.0, 0.0, -1.0])
    return {"accel": np.tile(f, (n, 1)), "gyro": np.tile(RATES_FRD, (n, 1)), "mag": np.tile(rbn @ MAG_NED, (n, 1))}


def quat_from_rotation(r: np.ndarray) -> np.ndarray:
    """w, x, y, z of a rotation matrix (w > 0 branch; fine away from 180 deg turns)."""
    w = math.sqrt(max(0.0, 1.0 + np.trace(r))) / 2.0
    return np.array([w, (r[2, 1] - r[1, 2]) / (4 * w), (r[0, 2] - r[2, 0]) / (4 * w), (r[1, 0] - r[0, 1]) / (4 * w)])


def write_csv(path: Path, header: list[str], rows: Any) -> Path:
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "wt", newline="") as fh:  # type: ignore[operator]
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(rows)
    return path


def foreign_log(path: Path, a: np.ndarray, n: int = 400, hz: float = 200.0, quat_world: np.ndarray | None = None
                ) -> Path:
    """An at-rest log in the axes ``a`` (v_frd = a v_in): ms timestamps at ``hz``, m/s^2, rad/s, nT, own column
    names; with ``quat_world`` (v_ned = T v_world) a reference quaternion of the input's body in that world."""
    frd = at_rest_frd(n)
    acc = frd["accel"] @ a * G0  # v_in = a^T v_frd, row-wise: v @ a
    gyr = np.radians(frd["gyro"] @ a)
    mag = frd["mag"] @ a * 1000.0
    t_ms = 123456 + np.arange(n) * (1000.0 / hz)
    header = ["time_ms", "acc_x", "acc_y", "acc_z", "gyr_x", "gyr_y", "gyr_z", "mag_x", "mag_y", "mag_z", "note"]
    rows = [[repr(float(t_ms[k]))] + [repr(float(v)) for v in (*acc[k], *gyr[k], *mag[k])] + ["x"] for k in range(n)]
    if quat_world is not None:
        q = quat_from_rotation(quat_world.T @ r_ned_frd() @ a)  # R_world_in = T^T R_ned_frd A
        header += ["q0", "q1", "q2", "q3"]
        rows = [r + [repr(float(v)) for v in q] for r in rows]
    return write_csv(path, header, rows)


MAP = ("t=time_ms,ax=acc_x,ay=acc_y,az=acc_z,gx=gyr_x,gy=gyr_y,gz=gyr_z,mx=mag_x,my=mag_y,mz=mag_z")
UNITS = "t=ms,accel=m/s2,gyro=rad/s,mag=nT"


def vimu(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    rc = cli.main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def assert_one_line_error(rc: int, err: str, *words: str) -> None:
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vimu "), err
    assert "Traceback" not in err and ": error: " in err, err
    for w in words:
        assert w in lines[0], (w, err)


# --- axes and units ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("axes,a", [("FLU", A_FLU), ("NWU", A_FLU), ("x=x,y=-y,z=-z", A_FLU), ("ENU", A_ENU),
                                    ("RFU", A_ENU), ("x=y,y=x,z=-z", A_ENU)])
def test_foreign_axes_give_the_known_tilt_and_rates(tmp_path: Path, capsys: pytest.CaptureFixture[str], axes: str,
                                                     a: np.ndarray) -> None:
    src = foreign_log(tmp_path / "log.csv", a)
    out = tmp_path / "out.csv"
    rc, text, err = vimu(capsys, "telemetry", "import", str(src), "-o", str(out), "--columns", MAP, "--units", UNITS,
                         "--axes", axes)
    assert rc == 0, err
    tel = Telemetry(out)
    assert tel.n == 200  # 2 s at 200 Hz (last row 1.995 s) on a 10 ms grid from 0
    np.testing.assert_allclose(tel.t_rel, np.arange(200) * 0.01, atol=1e-12)
    roll, pitch = accel_angles(*tel.accel_g[100])
    assert math.degrees(roll) == pytest.approx(ROLL, abs=1e-4) and math.degrees(pitch) == pytest.approx(PITCH, abs=1e-4)
    assert np.linalg.norm(tel.accel_g[0]) == pytest.approx(1.0, abs=1e-6)  # m/s^2 -> g
    np.testing.assert_allclose(tel.gyro_dps, np.tile(RATES_FRD, (200, 1)), atol=1e-5)  # rad/s -> deg/s, same axes
    assert tel.mag_ut is not None
    np.testing.assert_allclose(tel.mag_ut[0], r_ned_frd().T @ MAG_NED, atol=1e-4)  # nT -> uT, same axes
    assert "roll 10.0 deg, pitch -5.0 deg" in text


def test_without_the_axis_mapping_the_tilt_is_wrong(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The check above would catch an identity mapping: a FLU log read as FRD has the wrong tilt and a warning."""
    src = foreign_log(tmp_path / "log.csv", A_FLU)
    rc, text, err = vimu(capsys, "telemetry", "import", str(src), "-o", str(tmp_path / "o.csv"), "--columns", MAP,
                         "--units", UNITS)
    assert rc == 0, err
    roll, _ = accel_angles(*Telemetry(tmp_path / "o.csv").accel_g[0])
    assert abs(math.degrees(roll) - ROLL) > 90.0
    assert "az reads +" in text and "FLU or ENU" in text


def test_gravity_sign_and_other_units(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    frd = at_rest_frd(50)
    g = -frd["accel"] * 1000.0  # gravity, mg, FRD
    t0 = 1_700_000_000_000_000_000  # ns since 1970: kept exact relative to the first row
    rows = [[t0 + k * 10_000_000, *g[k], *(frd["gyro"][k] * 1000.0), 3.6 * 12.5, "", ROLL * DEG, PITCH * DEG, ""]
            for k in range(50)]
    src = write_csv(tmp_path / "g.csv", ["t", "ax", "ay", "az", "gx", "gy", "gz", "speed", "empty", "roll", "pitch",
                                         "yaw"], rows)
    out = tmp_path / "o.csv"
    rc, _, err = vimu(capsys, "telemetry", "convert", str(src), "-o", str(out), "--units",
                      "t=ns,accel=mg,gyro=mdps,speed=km/h,angles=rad", "--accel-sign", "gravity",
                      "--columns", "roll=roll,pitch=pitch,yaw=yaw")
    assert rc == 0, err
    tel = Telemetry(out)
    assert tel.n == 50 and tel.speed_ms is not None
    np.testing.assert_allclose(tel.accel_g, frd["accel"], atol=1e-7)
    np.testing.assert_allclose(tel.gyro_dps, frd["gyro"], atol=1e-6)
    np.testing.assert_allclose(tel.speed_ms, 12.5)
    np.testing.assert_allclose(tel.t_rel, np.arange(50) * 0.01, atol=1e-12)
    assert tel.truth_deg is not None and np.isnan(tel.truth_deg[:, 2]).all()  # an empty cell: unknown
    np.testing.assert_allclose(tel.truth_deg[:, :2], np.tile([ROLL, PITCH], (50, 1)), atol=1e-6)


def test_mag_axes_and_left_handed(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A magnetometer whose axes differ from the IMU's (x, y swapped, z negated: ENU-like, as an AK8963 beside an
    MPU6500), and a left-handed mapping accepted only when told."""
    frd = at_rest_frd(20)
    mag_in = frd["mag"] @ A_ENU
    rows = [[k * 0.01, *frd["accel"][k], *frd["gyro"][k], *mag_in[k]] for k in range(20)]
    src = write_csv(tmp_path / "m.csv", ["t", "ax", "ay", "az", "gx", "gy", "gz", "mx", "my", "mz"], rows)
    out = tmp_path / "o.csv"
    rc, _, err = vimu(capsys, "telemetry", "import", str(src), "-o", str(out), "--mag-axes", "ENU")
    assert rc == 0, err
    tel = Telemetry(out)
    assert tel.mag_ut is not None
    np.testing.assert_allclose(tel.mag_ut, frd["mag"], atol=1e-4)
    np.testing.assert_allclose(tel.accel_g, frd["accel"], atol=1e-6)
    rc, _, err = vimu(capsys, "telemetry", "import", str(src), "-o", str(out), "--mag-axes", "x=y,y=x,z=z")
    assert_one_line_error(rc, err, "--mag-axes", "left-handed")
    rc, _, err = vimu(capsys, "telemetry", "import", str(src), "-o", str(out), "--mag-axes", "x=y,y=x,z=z",
                      "--left-handed")
    assert rc == 0, err
    assert Telemetry(out).mag_ut[0, 2] == pytest.approx(mag_in[0, 2], abs=1e-4)  # type: ignore[index]


def test_axes_parsing() -> None:
    np.testing.assert_array_equal(imp.axes("ENU").matrix, A_ENU)
    np.testing.assert_array_equal(imp.axes("x=-y,y=x,z=z").matrix, [[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    np.testing.assert_array_equal(imp.axes("RDF").matrix, [[0, 0, 1], [1, 0, 0], [0, 1, 0]])
    assert imp.axes("FRD").det == 1 and imp.axes("NED").describe() == "x=x,y=y,z=z"
    assert imp.axes("FLD").det == -1  # left-handed: refused by the command unless --left-handed


# --- resampling ----------------------------------------------------------------------------------------------
def test_resampling_interpolates_sensors_and_takes_the_nearest_reference(tmp_path: Path,
                                                                          capsys: pytest.CaptureFixture[str]) -> None:
    rng = np.random.default_rng(3)
    n = 300
    t = np.cumsum(np.full(n, 1 / 285.714) + rng.uniform(-3e-4, 3e-4, n)) + 50.0  # BROAD's rate, jittered
    yaw = (t - t[0]) * 400.0 % 360.0 - 180.0  # wraps through +-180 several times
    rows = [[repr(float(t[k])), 0.5 * (t[k] - t[0]), 0, -1, 100 * (t[k] - t[0]), 0, 0, 0, 0, repr(float(yaw[k]))]
            for k in range(n)]
    src = write_csv(tmp_path / "j.csv", ["t", "ax", "ay", "az", "gx", "gy", "gz", "roll_true", "pitch_true",
                                         "yaw_true"], rows)
    out = tmp_path / "o.csv"
    rc, _, err = vimu(capsys, "telemetry", "import", str(src), "-o", str(out))
    assert rc == 0, err
    tel = Telemetry(out)
    assert tel.n == int((t[-1] - t[0]) * 100 + 1e-6) + 1
    np.testing.assert_allclose(tel.accel_g[:, 0], 0.5 * tel.t_rel, atol=1e-6)  # a ramp stays a ramp
    np.testing.assert_allclose(tel.gyro_dps[:, 0], 100 * tel.t_rel, atol=1e-5)
    assert tel.truth_deg is not None
    assert set(np.round(tel.truth_deg[:, 2], 6)) <= set(np.round(yaw, 6))  # samples, never blends across +-180


def test_gaps_refused_then_filled(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    t = np.concatenate([np.arange(100) * 0.01, 1.29 + np.arange(100) * 0.01])  # 0.3 s without rows after 0.99 s
    rows = [[f"{t[k]:.2f}", 0, 0, -1, 0, 0, 0, 1.0, 2.0, 3.0] for k in range(len(t))]
    src = write_csv(tmp_path / "gap.csv", ["t", "ax", "ay", "az", "gx", "gy", "gz", "roll_true", "pitch_true",
                                           "yaw_true"], rows)
    out = tmp_path / "o.csv"
    rc, text, err = vimu(capsys, "telemetry", "import", str(src), "-o", str(out))
    assert_one_line_error(rc, err, "1 gap", "0.3 s", "line 102", "--fill-gaps")
    assert not out.exists() and "gaps     1 longer than 0.1 s" in text and "line 102" in text
    rc, text, err = vimu(capsys, "telemetry", "import", str(src), "-o", str(out), "--fill-gaps", "--json",
                      "--max-gap", "0.095")  # the reference is left empty farther than 0.0475 s from a row
    assert rc == 0, err
    rep = json.loads(text)
    assert rep["gaps"]["count"] == 1 and rep["gaps"]["longest_s"] == pytest.approx(0.3)
    assert rep["gaps"]["list"] == [{"t_s": 0.99, "length_s": pytest.approx(0.3), "line": 102}]
    tel = Telemetry(out)
    assert tel.n == 229 and tel.truth_deg is not None
    inside = (tel.t_rel > 1.035) & (tel.t_rel < 1.245)  # 1.04 ... 1.24 s: 0.05 s or more from a row
    assert np.all(np.isnan(tel.truth_deg[inside])) and not np.isnan(tel.truth_deg[~inside]).any()
    rc, _, err = vimu(capsys, "telemetry", "import", str(src), "--max-gap", "0.5")  # report only: no gap at 0.5 s
    assert rc == 0, err


# --- the report ----------------------------------------------------------------------------------------------
def test_report_rates_ranges_and_range_warning(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    n = 200
    gz = np.where(np.arange(n) == 120, 1380.0, 10.0)
    ax = np.where(np.arange(n) == 50, 9.1, 0.0)
    rows = [[k * 0.005, ax[k], 0, -1, 0, 0, gz[k]] for k in range(n)]
    src = write_csv(tmp_path / "fast.csv", ["t", "ax", "ay", "az", "gx", "gy", "gz"], rows)
    rc, text, err = vimu(capsys, "telemetry", "import", str(src))
    assert rc == 0, err
    assert "gyro peaks at 1,380 deg/s" in text and "--set gyro-range=2000" in text
    assert "accel peaks at 9.1 g" in text and "--set accel-range=16" in text
    assert "200 Hz" in text and "report only" in text
    rc, text, err = vimu(capsys, "telemetry", "import", str(src), "--json")
    rep = json.loads(text)
    assert rep["rows"] == n and rep["rate_hz"] == pytest.approx(200.0) and rep["median_dt_s"] == pytest.approx(0.005)
    assert rep["p99_dt_s"] == pytest.approx(0.005) and rep["gaps"]["count"] == 0
    assert rep["channels"]["gz"] == {"min": 10.0, "max": 1380.0, "unit": "deg/s"}
    assert rep["channels"]["ax"]["max"] == 9.1
    assert rep["suggested_settings"] == {"accel-range": 16, "gyro-range": 2000}
    assert rep["output"] is None


def test_a_quiet_log_has_no_warning(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = foreign_log(tmp_path / "log.csv", A_ENU)
    rc, text, err = vimu(capsys, "telemetry", "import", str(src), "--columns", MAP, "--units", UNITS, "--axes", "ENU",
                         "--json")
    rep = json.loads(text)
    assert rc == 0 and rep["warnings"] == [] and rep["suggested_settings"] == {}
    assert rep["rate_hz"] == pytest.approx(200.0) and rep["axes"] == "x=y,y=x,z=-z"


def test_the_norm_check_suggests_the_unit(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = foreign_log(tmp_path / "log.csv", A_FLU)  # m/s^2, imported as g
    rc, text, _ = vimu(capsys, "telemetry", "import", str(src), "--columns", MAP, "--units", "t=ms,gyro=rad/s",
                       "--axes", "FLU")
    assert rc == 0 and "--units accel=m/s2" in text


# --- gzip ----------------------------------------------------------------------------------------------------
def test_gzip_in_and_out_and_simulate_reads_it(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = foreign_log(tmp_path / "log.csv.gz", A_FLU)
    out = tmp_path / "ride.csv.gz"
    rc, _, err = vimu(capsys, "telemetry", "import", str(src), "-o", str(out), "--columns", MAP, "--units", UNITS,
                      "--axes", "FLU")
    assert rc == 0, err
    assert out.read_bytes()[:2] == b"\x1f\x8b"
    tel = Telemetry(out)
    assert tel.n == 200 and math.degrees(accel_angles(*tel.accel_g[0])[0]) == pytest.approx(ROLL, abs=1e-4)
    est = tmp_path / "est.csv"
    rc, text, err = vimu(capsys, "simulate", "--telemetry", str(out), "--filter", "cf", "--out", str(est), "--json")
    assert rc == 0, err
    assert json.loads(text)["cycles"] >= 199 and est.stat().st_size > 100
    misnamed = tmp_path / "ride_gz_without_suffix.csv"  # found by its magic bytes, not its name
    misnamed.write_bytes(out.read_bytes())
    assert Telemetry(misnamed).n == 200


def test_corrupt_gzip_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    good = foreign_log(tmp_path / "log.csv.gz", A_FLU, n=4000)
    data = good.read_bytes()
    cut = tmp_path / "cut.csv.gz"
    cut.write_bytes(data[: len(data) // 2])
    rc, _, err = vimu(capsys, "telemetry", "import", str(cut), "--columns", MAP)
    assert_one_line_error(rc, err, "corrupt gzip", "cut.csv.gz")
    tel = tmp_path / "tel.csv.gz"
    frd = at_rest_frd(4000)
    Telemetry.write(tel, np.arange(4000) * 0.01, frd["accel"], frd["gyro"])
    data = tel.read_bytes()
    tel.write_bytes(data[: len(data) // 2])
    with pytest.raises(TelemetryError, match="corrupt gzip"):
        Telemetry(tel)
    rc, _, err = vimu(capsys, "simulate", "--telemetry", str(tel), "--filter", "cf", "--out", str(tmp_path / "e.csv"))
    assert_one_line_error(rc, err, "corrupt gzip", "tel.csv.gz")


# --- the reference quaternion --------------------------------------------------------------------------------
def test_quaternion_reference_in_enu_agrees_with_the_accelerometer(tmp_path: Path,
                                                                     capsys: pytest.CaptureFixture[str]) -> None:
    """BROAD-like: body z up (FLU), the reference rotating it into ENU; R_ned_frd = T R_enu_b diag(1, -1, -1)."""
    src = foreign_log(tmp_path / "b.csv", A_FLU, quat_world=T_ENU)
    out = tmp_path / "o.csv"
    rc, text, err = vimu(capsys, "telemetry", "import", str(src), "-o", str(out), "--columns",
                         MAP + ",qw=q0,qx=q1,qy=q2,qz=q3", "--units", UNITS, "--axes", "FLU", "--world", "ENU")
    assert rc == 0, err
    tel = Telemetry(out)
    assert tel.truth_deg is not None and "the quaternion" in text
    np.testing.assert_allclose(tel.truth_deg, np.tile([ROLL, PITCH, YAW], (tel.n, 1)), atol=1e-6)
    roll, pitch = accel_angles(*tel.accel_g[0])
    assert tel.truth_deg[0, :2] == pytest.approx([math.degrees(roll), math.degrees(pitch)], abs=1e-4)


def test_quaternion_with_the_wrong_world_disagrees(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = foreign_log(tmp_path / "b.csv", A_FLU, quat_world=T_ENU)
    out = tmp_path / "o.csv"
    rc, _, err = vimu(capsys, "telemetry", "import", str(src), "-o", str(out), "--columns",
                      MAP + ",qw=q0,qx=q1,qy=q2,qz=q3", "--units", UNITS, "--axes", "FLU")  # --world NED: wrong
    assert rc == 0, err
    truth = Telemetry(out).truth_deg
    assert truth is not None and abs(truth[0, 0] - ROLL) > 1.0


@pytest.mark.skipif(not (BROAD / "02_undisturbed_slow_rotation_B.csv.gz").exists(), reason="no BROAD data")
def test_broad_quaternion_gives_its_euler_columns(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The BROAD files carry both: the quaternion (NED from FRD) converted gives their Euler angles' vertical."""
    src = BROAD / "02_undisturbed_slow_rotation_B.csv.gz"
    out = tmp_path / "q.csv.gz"
    rc, _, err = vimu(capsys, "telemetry", "import", str(src), "-o", str(out), "--columns", "qw=qw,qx=qx,qy=qy,qz=qz")
    assert rc == 0, err
    ref, got = Telemetry(src), Telemetry(out)
    assert ref.truth_deg is not None and got.truth_deg is not None and got.n == ref.n

    def down(e: np.ndarray) -> np.ndarray:
        r, p = np.radians(e[:, 0]), np.radians(e[:, 1])
        return np.column_stack((-np.sin(p), np.sin(r) * np.cos(p), np.cos(r) * np.cos(p)))

    ok = np.all(np.isfinite(ref.truth_deg), axis=1)
    assert np.array_equal(ok, np.all(np.isfinite(got.truth_deg), axis=1))
    cos = np.sum(down(ref.truth_deg[ok]) * down(got.truth_deg[ok]), axis=1)
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 1e-3


# --- bad input -----------------------------------------------------------------------------------------------
GOOD = "time,ax,ay,az,gx,gy,gz\n0,0,0,-1,0,0,0\n0.01,0,0,-1,0,0,0\n0.02,0,0,-1,0,0,0\n"


@pytest.mark.parametrize("text,extra,words", [
    ("t,ax,ay,az,gx,gy\n0,0,0,-1,0,0\n", [], ["'gz' missing"]),
    (GOOD, ["--columns", "t=stamp"], ["no column 'stamp'"]),
    (GOOD, [], ["'t' missing", "--columns t=NAME"]),
    (GOOD, ["--columns", "t=time", "--units", "accel=furlong"], ["--units", "unknown unit 'furlong'"]),
    (GOOD, ["--columns", "t=time", "--units", "jerk=g"], ["--units", "no quantity 'jerk'"]),
    (GOOD, ["--columns", "t=time", "--axes", "x=-y,y=x"], ["--axes", "no z="]),
    (GOOD, ["--columns", "t=time", "--axes", "x=y,y=y,z=z"], ["--axes", "used twice"]),
    (GOOD, ["--columns", "t=time", "--axes", "FLQ"], ["--axes", "'Q'"]),
    (GOOD, ["--columns", "t=time", "--axes", "x=-y,y=-x,z=z"], ["left-handed", "--left-handed"]),
    (GOOD, ["--columns", "tt=time"], ["--columns", "no key 'tt'"]),
    ("time,ax,ay,az,gx,gy,gz\n0,0,0,-1,0,0,0\n0.01,0,zero,-1,0,0,0\n", ["--columns", "t=time"],
     ["line 3", "'ay'", "'zero' is not a number"]),
    ("time,ax,ay,az,gx,gy,gz\n0,0,0,-1,0,0,0\n0.01,0,,-1,0,0,0\n", ["--columns", "t=time"], ["line 3", "empty cell"]),
    ("time,ax,ay,az,gx,gy,gz\n0,0,0,-1,0,0,0\n0.02,0,0,-1,0,0,0\n0.01,0,0,-1,0,0,0\n", ["--columns", "t=time"],
     ["line 4", "does not increase"]),
    ("time,ax,ay,az,gx,gy,gz\n0,0,0,-1,0,0,0\n0.01,0,0,-1\n", ["--columns", "t=time"], ["line 3", "4 cells"]),
    ("time,ax,ay,az,gx,gy,gz\n0,0,0,-1,0,0,inf\n", ["--columns", "t=time"], ["line 2", "not a finite number"]),
    ("", [], ["empty file"]),
    ("t,ax,ay,az,gx,gy,gz\n", [], ["no data rows"]),
    ("t,ax,ay,az,gx,gy,gz,mx,my\n0,0,0,-1,0,0,0,1,2\n", [], ["'mz' missing", "come together"]),
])
def test_bad_input_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, extra: list[str],
                               words: list[str]) -> None:
    src = tmp_path / "bad.csv"
    src.write_text(text)
    rc, _, err = vimu(capsys, "telemetry", "import", str(src), "-o", str(tmp_path / "o.csv"), *extra)
    assert_one_line_error(rc, err, *words)
    assert not (tmp_path / "o.csv").exists()


def test_missing_file_and_bad_output_directory(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, _, err = vimu(capsys, "telemetry", "import", str(tmp_path / "nope.csv"))
    assert_one_line_error(rc, err, "cannot read")
    src = tmp_path / "ok.csv"
    src.write_text(GOOD)
    rc, _, err = vimu(capsys, "telemetry", "import", str(src), "-o", str(tmp_path / "no" / "o.csv"))
    assert_one_line_error(rc, err, "no directory")
    rc, _, err = vimu(capsys, "telemetry", "import", str(src), "-o", str(src), "--columns", "t=time")
    assert_one_line_error(rc, err, "is the input file")


def test_header_less_file_by_column_numbers(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = tmp_path / "raw.txt"
    src.write_text("# logger v1\n0;9;0;0;-1;0;0;0\n10;9;0;0;-1;0;0;5\n20;9;0;0;-1;0;0;10\n")
    out = tmp_path / "o.csv"
    rc, _, err = vimu(capsys, "telemetry", "import", str(src), "-o", str(out), "--no-header", "--units", "t=ms",
                      "--columns", "t=1,ax=3,ay=4,az=5,gx=6,gy=7,gz=8")
    assert rc == 0, err
    tel = Telemetry(out)
    assert tel.n == 3 and list(tel.gyro_dps[:, 2]) == [0.0, 5.0, 10.0] and list(tel.accel_g[0]) == [0.0, 0.0, -1.0]


def test_the_readme_example_runs_as_written(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    """The "Importing your own logs" commands (docs/estimation.md), on a FLU phone log in ms, m/s^2 and rad/s."""
    import shlex

    text = (Path(__file__).resolve().parents[1] / "docs" / "estimation.md").read_text()
    block = text.split("### Importing your own logs\n", 1)[1].split("```sh\n", 1)[1].split("```", 1)[0]
    commands = [shlex.split(c) for c in block.replace("\\\n", " ").splitlines() if c.startswith("vimu ")]
    assert [c[1] for c in commands] == ["telemetry", "simulate"]
    log = foreign_log(tmp_path / "log.csv", A_FLU)
    (tmp_path / "phone.csv").write_text(log.read_text().replace("time_ms", "time"))
    monkeypatch.chdir(tmp_path)
    for argv in commands:
        rc, _, err = vimu(capsys, *argv[1:])
        assert rc == 0, (argv, err)
    tel = Telemetry(tmp_path / "phone.csv.gz")
    assert math.degrees(accel_angles(*tel.accel_g[0])[0]) == pytest.approx(ROLL, abs=1e-4)
    assert (tmp_path / "phone_est.csv").stat().st_size > 100
