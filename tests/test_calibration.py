"""Calibration (thesis 3.7-3.8): known drift and hard/soft iron are recovered; ``vimu calibrate`` uploads them.

Tolerances, and why:
* synthetic cubic + 1 mg white noise, 4000 samples over 0..80 degC: the fitted Comp(T) within 0.5 mg RMS and 1 mg
  max of the true curve (the standard error of a 4-parameter fit is about 1 mg * sqrt(4 / 4000) = 0.03 mg);
* the emulated board's own offset + drift through the thermal scenario: within 0.3 mg / 0.01 deg/s over 0..80 degC;
  compensated readings of a Node at 0 and 80 degC within 0.5 mg / 0.02 deg/s of [0, 0, -1] g / 0 (means of
  100 samples: 0.1 mg / 0.005 deg/s of noise);
* hard iron within 0.5 uT of the truth (noise 0.3 uT, 0.042 uT LSB); soft-iron matrix elements within 0.01.
"""
from __future__ import annotations

import io
import json
import threading
import uuid
from contextlib import contextmanager, redirect_stderr, redirect_stdout
from pathlib import Path
from collections.abc import Iterator

import can
import numpy as np
import pytest

from vimu.analysis import calibration as cal
from vimu.firmware_sim import scenarios
from vimu.firmware_sim.scenarios.base import Scenario
from vimu.firmware_sim.sensors.board import SensorBoard
from vimu.firmware_sim.clock import RealClock, VirtualClock
from vimu.firmware_sim.kinematics import rotation_ned_to_body
from vimu.firmware_sim.node import Node
from vimu.firmware_sim.params import TC_AXES, TC_COEFS, TC_RANGES
from vimu.firmware_sim.scenarios.static import Static
from vimu.firmware_sim.scenarios.telemetry import write_telemetry
from vimu.firmware_sim.sensors.bm1422 import BOLOGNA_FIELD_NED, UT_PER_LSB
from vimu.firmware_sim.sensors.bmi160 import drift_at, random_drift
from vimu.firmware_sim.store import NvStore
from vimu.tools import cli
from vimu.tools.calibrate import calibration_scenario, emulated_board

FIELD = np.array(BOLOGNA_FIELD_NED)
HARD_IRON = np.array([-60.0, -40.0, -60.0])
GRID = np.linspace(0.0, 80.0, 161)
SEED = 3


def true_comp(offset: np.ndarray, drift: np.ndarray, temps: np.ndarray) -> np.ndarray:
    return np.array([offset + drift_at(drift, t) for t in temps])


# --- (a) synthetic cubic ----------------------------------------------------------------------------------------
def synthetic(rng: np.random.Generator, n: int = 4000, sigma: float = 0.001) -> tuple[np.ndarray, ...]:
    coefs = random_drift(rng, 0.01)
    coefs[:, 3] += [0.004, -0.003, 0.006]  # a constant offset on top of the drift (D)
    temps = rng.uniform(0.0, 80.0, n)
    values = cal.comp_curve(coefs, temps) + np.array([0.0, 0.0, -1.0]) + rng.normal(0.0, sigma, (n, 3))
    return coefs, temps, values


def test_synthetic_cubic_is_recovered() -> None:
    coefs, temps, values = synthetic(np.random.default_rng(11))
    fit = cal.fit_temperature(temps, values, np.array([0.0, 0.0, -1.0]), quantity="accel", range_value=8)
    err = fit.comp(GRID) - cal.comp_curve(coefs, GRID)
    assert np.all(np.sqrt(np.mean(err ** 2, axis=0)) < 0.0005)
    assert np.all(np.max(np.abs(err), axis=0) < 0.001)
    # coefficients, loosely: each term's size at 80 degC (A 80^3, B 80^2, C 80, D) within 3 mg of the truth's
    term_scale = np.array([80.0 ** 3, 80.0 ** 2, 80.0, 1.0])
    assert np.all(np.abs(fit.coefficients - coefs) * term_scale < 0.003)
    assert np.all(np.abs(fit.residual_rms - 0.001) < 0.0001)  # the noise, no model error left
    assert fit.coefficients.shape == (3, 4) and fit.n == 4000 and np.all(fit.n_used >= 3990)


def test_noise_free_cubic_is_exact_and_uploads_are_float32() -> None:
    coefs, temps, _ = synthetic(np.random.default_rng(12))
    values = cal.comp_curve(coefs, temps) + np.array([0.0, 0.0, -1.0])
    fit = cal.fit_temperature(temps, values, quantity="accel", range_value=4)
    np.testing.assert_allclose(fit.comp(GRID), cal.comp_curve(coefs, GRID), atol=1e-12)
    np.testing.assert_allclose(fit.coefficients, coefs, rtol=1e-6, atol=1e-15)
    up = fit.uploads()
    assert [u[:4] for u in up] == [("accel", 4, a, c, ) for a in TC_AXES for c in TC_COEFS]
    assert all(u[4] == float(np.float32(u[4])) for u in up)
    assert [u[4] for u in up] == [float(np.float32(v)) for v in fit.coefficients.reshape(-1)]
    assert np.all(fit.float32_error() < 1e-8)  # float32 costs nothing measurable (1e-5 mg)
    with pytest.raises(ValueError):
        fit.uploads(range_value=3)


def test_gyro_expected_is_zero_and_outliers_are_rejected() -> None:
    rng = np.random.default_rng(13)
    coefs = random_drift(rng, 0.3)
    temps = rng.uniform(0.0, 80.0, 3000)
    values = cal.comp_curve(coefs, temps) + rng.normal(0.0, 0.05, (3000, 3))
    values[::300] += 5.0  # ten knocks of 5 deg/s
    fit = cal.fit_temperature(temps, values, quantity="gyro", range_value=250)
    assert np.all(fit.n_used == 2990)
    assert np.all(np.max(np.abs(fit.comp(GRID) - cal.comp_curve(coefs, GRID)), axis=0) < 0.01)
    kept = cal.fit_temperature(temps, values, quantity="gyro", reject_sigma=None)
    assert np.any(np.max(np.abs(kept.comp(GRID) - cal.comp_curve(coefs, GRID)), axis=0) > 0.01)


def test_bad_temperature_input_is_a_value_error() -> None:
    with pytest.raises(ValueError):
        cal.fit_temperature(np.arange(10.0), np.zeros((10, 2)), np.zeros(3))
    with pytest.raises(ValueError):
        cal.fit_temperature(np.full(50, 25.0), np.zeros((50, 3)), np.zeros(3))  # one temperature: no cubic
    with pytest.raises(ValueError):
        cal.fit_temperature(np.arange(10.0), np.zeros((10, 3)))  # neither expected nor quantity


# --- (b) the emulated board's own drift, end to end ---------------------------------------------------------
@pytest.fixture(scope="module")
def thermal_fits() -> tuple[dict[str, cal.TempCompFit], object]:
    board = emulated_board(SEED, np.zeros(3))
    rec = cal.record_board(calibration_scenario("thermal", SEED), board, every=10)
    assert rec.temp_c.min() < 1.0 and rec.temp_c.max() > 79.0, "the thermal scenario sweeps 0..80 degC"
    fits = {"accel": cal.fit_temperature(rec.temp_c, rec.accel_g, quantity="accel", range_value=8),
            "gyro": cal.fit_temperature(rec.temp_c, rec.gyro_dps, quantity="gyro", range_value=250)}
    return fits, board


def test_thermal_scenario_recovers_the_devices_drift(thermal_fits: tuple[dict, object]) -> None:
    fits, board = thermal_fits
    imu = board.imu  # type: ignore[attr-defined]
    accel_err = fits["accel"].comp(GRID) - true_comp(imu.accel_offset, imu.accel_drift, GRID)
    gyro_err = fits["gyro"].comp(GRID) - true_comp(imu.gyro_offset, imu.gyro_drift, GRID)
    assert np.max(np.abs(accel_err)) < 0.0003
    assert np.max(np.abs(gyro_err)) < 0.01
    # the device does drift: more than 2 mg across the sweep, so the check above can fail
    drift = true_comp(imu.accel_offset, imu.accel_drift, GRID)
    assert np.max(np.ptp(drift, axis=0)) > 0.002


def compensated_mean(ambient_c: float, fits: dict[str, cal.TempCompFit] | None) -> tuple[np.ndarray, np.ndarray]:
    """Mean accel and gyro of 100 node samples of the same device (seed) at rest at ``ambient_c``."""
    node = Node(VirtualClock(), scenario=Static(ambient_c=ambient_c), board=emulated_board(SEED, np.zeros(3)))
    for quantity, fit in (fits or {}).items():
        r = TC_RANGES[quantity].index(fit.range_value)
        for axis in range(3):
            for coef in range(4):
                node.config.tc_set(quantity, r, axis, coef, fit.coefficients[axis, coef])
    node.apply_config()
    accel, gyro = [], []
    for _ in range(100):
        node.run(cycles=1)
        assert node.sample is not None
        accel.append(node.sample.accel_g)
        gyro.append(node.sample.gyro_dps)
    return np.mean(accel, axis=0), np.mean(gyro, axis=0)


@pytest.mark.parametrize("ambient_c", [0.0, 80.0])
def test_uploaded_coefficients_compensate_the_node(thermal_fits: tuple[dict, object], ambient_c: float) -> None:
    fits, _ = thermal_fits
    level = np.array([0.0, 0.0, -1.0])
    accel, gyro = compensated_mean(ambient_c, fits)
    assert np.max(np.abs(accel - level)) < 0.0005, accel
    assert np.max(np.abs(gyro)) < 0.02, gyro
    raw_accel, _ = compensated_mean(ambient_c, None)
    assert np.max(np.abs(raw_accel - level)) > 0.002  # uncompensated it is visibly off


def test_board_read_path_reads_what_the_firmware_reads() -> None:
    """The fast path (board.read every 10th tick) and the node's read task see the same temperatures at the same
    times, and the same readings up to the noise."""
    sc = calibration_scenario("thermal", SEED)
    a = cal.record_board(sc, emulated_board(SEED, np.zeros(3)), duration_s=60.0, every=10)
    b = cal.record_node(sc, emulated_board(SEED, np.zeros(3)), duration_s=60.0, every=10)
    np.testing.assert_allclose(a.t, b.t, atol=1e-9)
    np.testing.assert_array_equal(a.temp_c, b.temp_c)
    assert np.max(np.abs(a.accel_g.mean(axis=0) - b.accel_g.mean(axis=0))) < 0.0003
    assert np.max(np.abs(a.gyro_dps.mean(axis=0) - b.gyro_dps.mean(axis=0))) < 0.015
    assert a.mag_ut is not None and b.mag_ut is not None


# --- (c) magnetometer -------------------------------------------------------------------------------------------
def synthetic_mag(rng: np.random.Generator, soft: np.ndarray, n: int = 3000) -> np.ndarray:
    euler = np.column_stack((rng.uniform(-np.pi, np.pi, n), np.arcsin(rng.uniform(-1, 1, n)),
                             rng.uniform(-np.pi, np.pi, n)))
    body = np.array([rotation_ned_to_body(*e) @ FIELD for e in euler])
    m = body @ soft.T + HARD_IRON + rng.normal(0.0, 0.3, (n, 3))
    return np.rint(m / UT_PER_LSB) * UT_PER_LSB


def test_sphere_fit_on_synthetic_readings() -> None:
    m = synthetic_mag(np.random.default_rng(21), np.eye(3))
    center, radius = cal.fit_sphere(m)
    assert np.max(np.abs(center - HARD_IRON)) < 0.1
    assert abs(radius - np.linalg.norm(FIELD)) < 0.1
    fit = cal.fit_sphere(m)
    assert 0.25 < fit.residual_rms < 0.35 and fit.coverage > 0.8
    assert fit.offsets() == [("mag-offset-x", round(center[0], 3)), ("mag-offset-y", round(center[1], 3)),
                             ("mag-offset-z", round(center[2], 3))]


def test_ellipsoid_fit_recovers_a_soft_iron_matrix() -> None:
    soft = np.array([[1.10, 0.05, -0.03], [0.05, 0.92, 0.04], [-0.03, 0.04, 1.02]])  # symmetric
    m = synthetic_mag(np.random.default_rng(22), soft)
    center, w, radius = cal.fit_ellipsoid(m, field_ut=float(np.linalg.norm(FIELD)))
    assert np.max(np.abs(center - HARD_IRON)) < 0.2
    assert np.max(np.abs(w - np.linalg.inv(soft))) < 0.01
    fit = cal.fit_ellipsoid(m)  # without the field strength: det W = 1
    assert abs(np.linalg.det(fit.soft_iron) - 1.0) < 1e-9
    assert np.max(np.abs(fit.soft_iron @ soft - np.cbrt(np.linalg.det(soft)) * np.eye(3))) < 0.01
    assert fit.residual_rms < 0.35
    assert cal.fit_sphere(m).residual_rms > 1.0  # a sphere does not fit it
    # any soft iron (not symmetric): W S is a rotation times a scale
    skew = soft + np.array([[0.0, 0.06, 0.0], [-0.02, 0.0, 0.0], [0.0, 0.0, 0.0]])
    g = cal.fit_ellipsoid(synthetic_mag(np.random.default_rng(23), skew)).soft_iron @ skew
    gram = g.T @ g
    assert np.max(np.abs(gram / np.mean(np.diag(gram)) - np.eye(3))) < 0.02


def test_magnetometer_turned_about_one_axis_has_poor_coverage() -> None:
    yaws = np.linspace(-np.pi, np.pi, 500)
    m = np.array([rotation_ned_to_body(0.0, 0.0, y) @ FIELD for y in yaws]) + HARD_IRON
    assert cal.fit_sphere(m).coverage < 0.1


def test_magcal_scenario_recovers_hard_and_soft_iron() -> None:
    sc = calibration_scenario("magcal", SEED)
    rec = cal.record_board(sc, emulated_board(SEED, HARD_IRON), every=10)
    assert rec.mag_ut is not None
    sphere = cal.fit_sphere(rec.mag_ut)
    assert np.max(np.abs(sphere.center - HARD_IRON)) < 0.5
    assert abs(sphere.radius - np.linalg.norm(FIELD)) < 0.5
    assert sphere.coverage > 0.3
    soft = np.array([[1.08, 0.04, 0.0], [0.04, 0.95, -0.03], [0.0, -0.03, 1.0]])
    rec = cal.record_board(sc, emulated_board(SEED, HARD_IRON, soft), every=10)
    e = cal.fit_ellipsoid(rec.mag_ut, field_ut=float(np.linalg.norm(FIELD)))  # type: ignore[arg-type]
    assert np.max(np.abs(e.center - HARD_IRON)) < 0.5
    assert np.max(np.abs(e.soft_iron - np.linalg.inv(soft))) < 0.01


# --- (d) vimu calibrate -----------------------------------------------------------------------------------------
def run_cli(*argv: str) -> tuple[int, str, str]:
    """``vimu calibrate ARGV`` in-process; without a bus of the test's own it gets a virtual one nobody is on, so
    that it never reaches a shared bus."""
    if "-i" not in argv:
        argv = (*argv, "-i", "virtual", "-c", f"calib-none-{uuid.uuid4().hex[:8]}")
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        code = cli.main(["calibrate", *argv])
    return code, out.getvalue(), err.getvalue()


@contextmanager
def node_on_virtual_bus(store: NvStore | None, scenario: Scenario | None = None,
                        board: SensorBoard | None = None) -> Iterator[tuple[Node, str]]:
    channel = f"calib-{uuid.uuid4().hex}"
    stop = threading.Event()
    with can.Bus(interface="virtual", channel=channel) as port:
        node = Node(RealClock(), port=port, store=store, scenario=scenario or Static(), seed=0, board=board)
        thread = threading.Thread(target=node.run, kwargs={"should_stop": stop.is_set}, daemon=True)
        thread.start()
        try:
            yield node, channel
        finally:
            stop.set()
            thread.join(5.0)
            assert not thread.is_alive()


@pytest.mark.slow
def test_mag_calibration_round_trip_through_the_bus(tmp_path: Path) -> None:
    """The node's own magnetometer (its hard iron) is what the calibration sees: the tool records the node's
    IMU_MagRaw frames while it runs the magcal scenario, fits, uploads, and the node's compensated frames then
    show the Earth field's sphere about 0."""
    store = NvStore(tmp_path / "ee.json")
    board = SensorBoard.default(np.random.default_rng(SEED), hard_iron=HARD_IRON)
    with node_on_virtual_bus(store, scenarios.make("magcal", seed=SEED), board) as (node, channel):
        code, out, err = run_cli("mag", "--json", "--upload", "--duration", "12", "--verify", "3",
                                 "-i", "virtual", "-c", channel)
        compensated = node.mag_comp
    assert code == 0, err
    assert f"bus virtual channel {channel}" in err
    result = json.loads(out)
    assert result["upload"] == {"written": 3, "verified": True, "saved": True}
    assert result["samples"] > 1000  # 12 s of 100 Hz frames
    offsets = result["offsets"]
    assert np.max(np.abs(np.array(list(offsets.values())) - HARD_IRON)) < 0.5
    for name, value in offsets.items():
        assert node.config.value(name) == pytest.approx(value, abs=1e-9)
    saved = store.load().config
    assert [saved.value(n) for n in offsets] == pytest.approx(list(offsets.values()), abs=1e-9)
    # before: the uncompensated hard iron (|h| = 88 uT) spreads |m| far off the 47 uT field; after: noise only
    assert result["offsets_before"] == {"mag-offset-x": 0.0, "mag-offset-y": 0.0, "mag-offset-z": 0.0}
    assert result["residual_before"] > 20.0 and result["residual_after"] < 1.0
    assert compensated is not None and abs(np.linalg.norm(compensated) - np.linalg.norm(FIELD)) < 2.0


def test_mag_calibration_of_a_board_at_rest_is_not_uploaded(tmp_path: Path) -> None:
    """A board that was not turned gives a blob, not a sphere: its fit (the Earth field as the 'hard iron')
    must never reach the node."""
    with node_on_virtual_bus(NvStore(tmp_path / "ee.json")) as (node, channel):
        code, out, err = run_cli("mag", "--upload", "--duration", "1.5", "-i", "virtual", "-c", channel)
    assert code == 1
    assert "not uploaded" in err and "--scenario magcal" in err
    assert [node.config.value(f"mag-offset-{a}") for a in "xyz"] == [0.0, 0.0, 0.0]


def test_mag_calibration_of_the_emulated_board_is_never_uploaded() -> None:
    code, out, err = run_cli("mag", "--emulated", "--upload", "-i", "virtual", "-c", f"none-{uuid.uuid4().hex}")
    assert code == 2 and out == "" and err.count("\n") == 1
    assert "not the node's" in err


def test_upload_temperature_compensation_over_a_virtual_bus(tmp_path: Path) -> None:
    store = NvStore(tmp_path / "ee.json")
    with node_on_virtual_bus(store) as (node, channel):
        code, out, err = run_cli("temp", "--json", "--upload", "--accel-range", "4", "--gyro-range", "500",
                                 "-i", "virtual", "-c", channel)
    assert code == 0, err
    result = json.loads(out)
    assert result["upload"] == {"written": 24, "verified": True, "saved": True}
    ups = result["uploads"]
    assert len(ups) == 24 and {(u["quantity"], u["range"]) for u in ups} == {("accel", 4), ("gyro", 500)}
    for u in ups:
        r = TC_RANGES[u["quantity"]].index(u["range"])
        stored = node.config.tc_get(u["quantity"], r, TC_AXES.index(u["axis"]), TC_COEFS.index(u["coef"]))
        assert stored == float(np.float32(u["value"]))  # the JSON holds the float32's shortest form
        assert u["value"] == float(str(np.float32(stored)))
        fitted = result["fits"][u["quantity"]]["coefficients"][u["axis"]][u["coef"]]
        assert stored == float(np.float32(fitted))
    assert any(u["value"] != 0.0 for u in ups)
    assert store.load().config.tempcomp == node.config.tempcomp


def test_upload_nack_is_exit_1_in_words() -> None:
    with node_on_virtual_bus(None) as (node, channel):  # no non-volatile store: Save is refused
        code, out, err = run_cli("temp", "--upload", "-i", "virtual", "-c", channel)
    assert code == 1
    assert "NACK 8 (StoreFailed)" in err
    assert any(node.config.tc_get("accel", 2, a, 3) != 0.0 for a in range(3))  # written before the Save


@pytest.mark.parametrize("kind,command", [("temp", "Unlock"), ("mag", "MagOffsetX")])
def test_upload_without_a_node_is_exit_3(kind: str, command: str) -> None:
    code, out, err = run_cli(kind, "--upload", "--timeout", "0.2", "-i", "virtual", "-c", f"empty-{uuid.uuid4().hex}")
    assert code == 3  # no node, as in every tool (1: the node refused, a fit not uploaded)
    assert f"no response to {command}" in err


@pytest.mark.parametrize("argv,message", [
    (("mag", "--hard-iron", "1,2"), "--hard-iron"),
    (("mag", "--emulated", "--duration", "0"), "--duration"),
    (("mag", "--hard-iron", "1,x,3"), "--hard-iron"),
    (("mag", "--soft-iron", "1,0,0,0,1,0,0,0"), "--soft-iron"),
    (("temp", "--scenario-duration", "-5"), "--scenario-duration"),
    (("temp", "--telemetry", "/nonexistent/sweep.csv"), "cannot read"),
])
def test_bad_input_is_exit_2_one_line(argv: tuple[str, ...], message: str) -> None:
    code, out, err = run_cli(*argv)
    assert code == 2 and out == ""
    # an option's value refused by the parser of its kind (vimu calibrate mag: error: argument ...), the rest by the
    # command
    assert err.count("\n") == 1 and message in err and err.startswith(("vimu calibrate: error:",
                                                                      f"vimu calibrate {argv[0]}: error:"))


def test_telemetry_csv(tmp_path: Path) -> None:
    rng = np.random.default_rng(31)
    coefs, temps, values = synthetic(rng, n=2000)
    gyro = cal.comp_curve(coefs * 10.0, temps) + rng.normal(0.0, 0.05, (2000, 3))
    mag = synthetic_mag(rng, np.eye(3), n=2000)
    path = tmp_path / "sweep.csv"
    write_telemetry(path, np.arange(2000) * 0.1, values, gyro, mag=mag, temp=temps)
    code, out, err = run_cli("temp", "--telemetry", str(path), "--json")
    assert code == 0, err
    result = json.loads(out)
    fit = cal.fit_temperature(temps, values, quantity="accel", range_value=8)
    got = result["fits"]["accel"]["coefficients"]
    assert [float(np.float32(got[a][c])) for a in TC_AXES for c in TC_COEFS] == [u[4] for u in fit.uploads()]
    assert "truth" not in result
    code, out, err = run_cli("mag", "--telemetry", str(path), "--json")
    assert code == 0, err
    assert np.max(np.abs(np.array(json.loads(out)["sphere"]["center"]) - HARD_IRON)) < 0.1
    bad = tmp_path / "bad.csv"
    bad.write_text("t,ax,ay,az,gx,gy,gz,temp\n0,0,0,-1,0,0,0,oops\n")
    code, out, err = run_cli("temp", "--telemetry", str(bad))
    assert code == 2 and "line 2: column 'temp': 'oops' is not a number" in err and err.count("\n") == 1
    bad.write_text("t,ax,ay,az,gx,gy,gz\n0,0,0,-1,0,0,0\n0.01,0,0,-1,0,0,0\n")
    code, out, err = run_cli("temp", "--telemetry", str(bad))
    assert code == 2 and "no temp column" in err
    code, out, err = run_cli("mag", "--telemetry", str(bad))
    assert code == 2 and "no mx, my, mz columns" in err


def test_text_output_lists_the_tempcomp_values() -> None:
    code, out, err = run_cli("temp", "--seed", str(SEED))
    assert code == 0, err
    rows = [line.split() for line in out.splitlines() if line.startswith(("accel ", "gyro "))
            and len(line.split()) == 5]
    assert [(r[0], int(r[1]), r[2], r[3]) for r in rows] == \
        [("accel", 8, a, c) for a in TC_AXES for c in TC_COEFS] + \
        [("gyro", 250, a, c) for a in TC_AXES for c in TC_COEFS]
    board = emulated_board(SEED, np.zeros(3))
    coefs = np.array([float(r[4]) for r in rows[:12]]).reshape(3, 4)
    err_mg = cal.comp_curve(coefs, GRID) - true_comp(board.imu.accel_offset, board.imu.accel_drift, GRID)
    assert np.max(np.abs(err_mg)) < 0.0003  # the printed values round-trip (9 significant digits)
    assert "residual RMS" in out


def test_cli_soft_iron_and_ellipsoid_centre() -> None:
    code, out, err = run_cli("mag", "--emulated", "--json", "--scenario-duration", "30", "--hard-iron", "10,-20,30",
                             "--soft-iron", "1.1,0.05,0,0.05,0.95,0,0,0,1", "--fit", "ellipsoid")
    assert code == 0, err
    result = json.loads(out)
    assert result["samples"] == 301 and result["offsets_from"] == "ellipsoid"
    assert np.max(np.abs(np.array(list(result["offsets"].values())) - [10.0, -20.0, 30.0])) < 0.5
    soft = np.array(result["ellipsoid"]["soft_iron"]) @ np.array([[1.1, 0.05, 0], [0.05, 0.95, 0], [0, 0, 1]])
    assert np.max(np.abs(soft / np.mean(np.diag(soft)) - np.eye(3))) < 0.01


def test_plot(tmp_path: Path) -> None:
    out_png = tmp_path / "mag.png"
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        code, out, err = run_cli("mag", "--emulated", "--plot", str(out_png))
        assert code == 2 and "--plot needs matplotlib" in err and not out_png.exists()
    else:
        code, out, err = run_cli("mag", "--emulated", "--plot", str(out_png))
        assert code == 0, err
        assert out_png.stat().st_size > 1000
