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
