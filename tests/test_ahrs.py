"""The ``ahrs`` filter (firmware_sim/filters/ahrs.py): quaternion strapdown, inclination from the accelerometer
low-passed in the gyro's frame, rest bias, heading from the magnetometer only, centripetal compensation."""
from __future__ import annotations

import math

import numpy as np
import pytest

from vimu.firmware_sim import filters, scenarios
from vimu.firmware_sim.config import Config
from vimu.firmware_sim.filters.ahrs import Ahrs, euler, qrot
from vimu.firmware_sim.filters.base import ImuSample
from vimu.firmware_sim.kinematics import rotation_ned_to_body, specific_force
from vimu.analysis.simulation import simulate
from vimu.firmware_sim.units import DEG, G0, RAD

FIELD = (23.8, 1.5, 40.5)
DT = 0.01


def sample(t: float, phi: float, theta: float, psi: float, rates: tuple[float, float, float] = (0.0, 0.0, 0.0),
           accel_ned: tuple[float, float, float] = (0.0, 0.0, 0.0), mag: bool = True,
           gyro_bias_dps: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> ImuSample:
    f = specific_force(phi, theta, psi, np.array(accel_ned)) / G0
    m = rotation_ned_to_body(phi, theta, psi) @ np.array(FIELD) if mag else None
    return ImuSample(t, f, np.array(rates) * RAD + np.array(gyro_bias_dps), 25.0, m)


def test_static_tilt_heading_and_bias() -> None:
    phi, theta, psi = 20 * DEG, -10 * DEG, 70 * DEG
    f = Ahrs(FIELD)
    for k in range(3000):
        a = f.step(sample(k * DT, phi, theta, psi, gyro_bias_dps=(0.5, -0.3, 0.2)), DT)
    assert a.valid and a.roll == pytest.approx(20.0, abs=0.05) and a.pitch == pytest.approx(-10.0, abs=0.05)
    assert a.yaw == pytest.approx(70.0, abs=0.2)
    assert f.at_rest and np.allclose(np.array(f.bias) * RAD, (0.5, -0.3, 0.2), atol=0.02)  # the rest found it


def test_a_linear_acceleration_does_not_pull_the_inclination() -> None:
    """Level, shaken back and forth at 5 m/s^2 (0.5 g) at 0.5 Hz: the accelerometer's angle swings by 27 deg and
    the thesis' CF follows a good part of it; the ahrs inclination stays within 2 deg (the shaking averages out in
    the inertial frame: a 3 s Butterworth leaves 1/40 of it at 0.5 Hz)."""
    from vimu.firmware_sim.filters.complementary import ComplementaryFilter

    f, cf = Ahrs(FIELD), ComplementaryFilter()
    worst = worst_cf = 0.0
    for k in range(6000):
        t = k * DT
        acc = (5.0 * math.sin(2 * math.pi * 0.5 * t), 0.0, 0.0)
        s = sample(t, 0.0, 0.0, 0.0, accel_ned=acc)
        a, c = f.step(s, DT), cf.step(s, DT)
        if t > 5.0:
            worst = max(worst, abs(a.roll), abs(a.pitch))
            worst_cf = max(worst_cf, abs(c.roll), abs(c.pitch))
    assert worst < 2.0 and worst < worst_cf / 5, (worst, worst_cf)


def test_a_rotation_through_the_vertical_has_no_gimbal_lock() -> None:
    """Pitch rate 90 deg/s for 2 s (nose up through the vertical and over on the back): the filter's vertical is
    the true one all the way (Euler integration breaks at 90 deg)."""
    f = Ahrs(None)
    for k in range(200):
        f.step(sample(k * DT, 0.0, 0.0, 0.0, mag=False), DT)
    worst = 0.0
    for k in range(200):  # body rate q = 90 deg/s about y: theta = 90 deg/s * t, until 180 deg
        t = (k + 1) * DT
        th = 90 * DEG * t
        # the attitude after rotating theta about body y from level: down vector in body = (-sin th, 0, cos th)
        f_body = np.array([math.sin(th), 0.0, -math.cos(th)])  # specific force at rest, g
        f.step(ImuSample(2.0 + t, f_body, np.array([0.0, 90.0, 0.0]), 25.0), DT)
        w, x, y, z = f.quaternion()
        est_down = np.array([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)])
        true_down = np.array([-math.sin(th), 0.0, math.cos(th)])
        worst = max(worst, math.degrees(math.acos(min(1.0, float(est_down @ true_down)))))
    assert worst < 0.5


def test_quaternion_helpers_match_the_rotation_matrix() -> None:
    phi, theta, psi = 0.3, -0.7, 2.1
    from vimu.firmware_sim.filters.ahrs import _from_euler

    q = _from_euler(phi, theta, psi)
    r = rotation_ned_to_body(phi, theta, psi).T  # body -> NED
    v = np.array([0.2, -1.3, 0.7])
    assert np.allclose(qrot(q, *v), r @ v)
    assert np.allclose(euler(q), (phi, theta, psi))


def test_a_disturbed_magnetometer_is_skipped_and_heading_only() -> None:
    f = Ahrs(FIELD)
    for k in range(1000):
        f.step(sample(k * DT, 10 * DEG, 5 * DEG, 30 * DEG), DT)
    before = f.attitude()
    for k in range(1000, 2000):  # a magnet: the field doubled
        s = sample(k * DT, 10 * DEG, 5 * DEG, 30 * DEG)
        assert s.mag_ut is not None
        s.mag_ut = s.mag_ut * 2.0
        a = f.step(s, DT)
    assert f.mag_disturbed == 1000
    assert a.yaw == pytest.approx(before.yaw, abs=0.3) and a.roll == pytest.approx(10.0, abs=0.05)


def test_the_ride_leans_with_the_speed() -> None:
    """In a balanced turn the accelerometer reads no lean: the speed's centripetal term gives it back."""
    r = simulate(scenarios.make("ride"), "ahrs", duration_s=60.0)
    m = r.metrics()
    assert m["roll_rms"] < 1.0 and m["roll_max"] < 3.0, m
    assert filters.CODES["ahrs"] == 4 and filters.make(4, Config()).name == "ahrs"


def test_the_ekfs_fall_back_to_ahrs_unless_told_to_reproduce_the_thesis() -> None:
    from vimu.firmware_sim.config import Config
    from vimu.firmware_sim.filters.complementary import ComplementaryFilter
    from vimu.firmware_sim.filters.supervisor import Supervised

    cfg = Config()
    f = filters.make(filters.CODES["ekf-gps"], cfg)
    assert isinstance(f, Supervised) and isinstance(f.backup, Ahrs)
    cfg.set("ekf-backup", 0)
    f = filters.make(filters.CODES["ekf-gps"], cfg)
    assert isinstance(f, Supervised) and isinstance(f.backup, ComplementaryFilter)
    # without GPS (a static bench: no fix ever) ekf-gps outputs its backup, flagged: ahrs's shaken-level answer
    # stays level where the CF's swings (the test above), here simply the backup's own angles
    cfg.set("ekf-backup", 1)
    f = filters.make(filters.CODES["ekf-gps"], cfg)
    for k in range(500):
        a = f.step(sample(k * DT, 15 * DEG, 0.0, 0.0, mag=False), DT)
    assert a.fallback and a.roll == pytest.approx(15.0, abs=0.05)


def test_a_balanced_turn_leans_with_the_recordings_speed_column(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """A steady balanced turn at 40 deg of lean, 30 m/s: the accelerometer reads 1.31 g straight down the body z
    axis (no lean in it). With the recording's ``speed`` column ahrs finds the lean; without, it is far off (only
    the slow turn of the measured vertical about the true one, averaged in the inertial frame, gives a part back)."""
    from vimu.firmware_sim.scenarios.telemetry import Telemetry, write_telemetry

    phi, v, n = 40 * DEG, 30.0, 3000
    psi_dot = G0 * math.tan(phi) / v
    t = np.arange(n) * DT
    accel = np.tile([0.0, 0.0, -1.0 / math.cos(phi)], (n, 1))
    gyro = np.tile([0.0, psi_dot * math.sin(phi) * RAD, psi_dot * math.cos(phi) * RAD], (n, 1))
    rolls = {}
    for with_speed in (True, False):
        path = tmp_path / f"turn-{with_speed}.csv"
        write_telemetry(path, t, accel, gyro, speed=np.full(n, v) if with_speed else None)
        r = simulate(Telemetry(path), "ahrs")
        rolls[with_speed] = float(np.median(r.est[-500:, 0]))
    assert rolls[True] == pytest.approx(40.0, abs=0.3)
    assert abs(rolls[False] - 40.0) > 20.0


def _path(kind: str) -> Ahrs:
    """The filter on one of its three paths: compiled float64, uncompiled float64 (math), float32 (numpy)."""
    from vimu.firmware_sim import kernels

    if kind == "float32":
        return Ahrs(FIELD, dtype=np.float32)
    if kind == "plain":
        with kernels.disabled():
            return Ahrs(FIELD)
    return Ahrs(FIELD)


def _steady(f: Ahrs, accel_g: np.ndarray, gyro_dps: np.ndarray, seconds: float, seed: int,
            speed_ms: float | None = None) -> float:
    """``seconds`` of constant readings with a real sensor's white noise (5 mg, 0.1 deg/s per sample); the share
    of the cycles the filter was at rest."""
    rng = np.random.default_rng(seed)
    n, rest = int(seconds / DT), 0
    for k in range(n):
        f.step(ImuSample(k * DT, accel_g + rng.normal(0.0, 0.005, 3), gyro_dps + rng.normal(0.0, 0.1, 3), 25.0,
                         speed_ms=speed_ms), DT)
        rest += f.at_rest
    return rest / n


@pytest.mark.parametrize("kind", ["compiled", "plain", "float32"])
@pytest.mark.parametrize("scale", [0.975, 1.025, 1.03])
def test_a_rest_is_taken_and_the_bias_learned_with_a_real_accelerometers_scale_error(kind: str,
                                                                                     scale: float) -> None:
    """Issue 23: a still sensor, 15 deg of roll, whose accelerometer reads 1 g with a 2.5-3 % scale error and whose
    gyro has a 0.5 deg/s z bias (the BMI160 allows 3), with noise: the rest is found within 2 s and after 10 s
    the bias is learned to 0.03 deg/s on each axis (the old detector compared each sample's |f| with 1 g within
    0.02 g: no rest, no bias)."""
    f = _path(kind)
    accel = scale * np.array([0.0, -math.sin(15 * DEG), -math.cos(15 * DEG)])
    share = _steady(f, accel, np.array([0.0, 0.0, 0.5]), 10.0, seed=7)
    assert f.at_rest and share > 0.8, share
    assert np.allclose(np.array(f.bias, dtype=float) * RAD, (0.0, 0.0, 0.5), atol=0.03), np.array(f.bias) * RAD


@pytest.mark.parametrize("kind", ["compiled", "float32"])
@pytest.mark.parametrize("lean_deg, yaw_rate_dps", [(30.0, 16.0), (20.0, 3.0)], ids=["town", "motorway"])
def test_a_steady_corner_is_not_a_rest(kind: str, lean_deg: float, yaw_rate_dps: float) -> None:
    """A steady balanced corner, no speed told (the IMU alone): constant rates (0, r sin lean, r cos lean) and
    1/cos(lean) g down the body z axis, with noise, 30 s: never a rest, no bias learned. Town: 30 deg at 20 m/s
    (16 deg/s, beyond any gyro bias); motorway: 20 deg at 3 deg/s (68 m/s), under the 3 deg/s a bias may be, but
    1.064 g, beyond what an accelerometer reads at rest."""
    f = _path(kind)
    lean, r = lean_deg * DEG, yaw_rate_dps
    share = _steady(f, np.array([0.0, 0.0, -1.0 / math.cos(lean)]),
                    np.array([0.0, r * math.sin(lean), r * math.cos(lean)]), 30.0, seed=8)
    assert share == 0.0 and np.allclose(np.array(f.bias, dtype=float), 0.0), (share, np.array(f.bias) * RAD)


def test_a_slow_corner_with_a_speed_is_not_a_rest() -> None:
    """Under 3 deg/s and 1.05 g (8 deg of lean at 2.5 deg/s, 32 m/s) a corner is, to an IMU, a rest with a bias;
    the speed tells them apart: with the wheel's 32 m/s no rest, no bias; without it the rest is taken (the limit
    stated in the module)."""
    lean, r = 8 * DEG, 2.5
    accel = np.array([0.0, 0.0, -1.0 / math.cos(lean)])
    gyro = np.array([0.0, r * math.sin(lean), r * math.cos(lean)])
    f = Ahrs(FIELD)
    assert _steady(f, accel, gyro, 20.0, seed=9, speed_ms=32.0) == 0.0 and np.allclose(f.bias, 0.0)
    assert _steady(Ahrs(FIELD), accel, gyro, 20.0, seed=9) > 0.5
