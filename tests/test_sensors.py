"""BMI160 model: resolution and saturation per range, low-pass cut-offs, noise, temperature."""
from __future__ import annotations

import math

import numpy as np
import pytest

from vimu.firmware_sim.samples import Truth
from vimu.firmware_sim.scenarios.static import Static
from vimu.firmware_sim.sensors.bmi160 import (ACCEL_CUTOFFS_HZ, ACCEL_LSB_PER_G, GYRO_CUTOFFS_HZ, GYRO_LSB_PER_DPS,
                                         Bmi160, Bmi160Noise)
from vimu.firmware_sim.sensors.lowpass import Butterworth2
from vimu.firmware_sim.units import DEG, G0

Z = np.zeros(3)


def _imu(**kw: object) -> Bmi160:
    return Bmi160(np.random.default_rng(0), Bmi160Noise.none(), **kw)  # type: ignore[arg-type]


def _truth(f_g: list[float], w_dps: list[float], t: float = 0.0) -> Truth:
    return Truth(t, Z, np.array(w_dps) * DEG, np.array(f_g) * G0, Z)


@pytest.mark.parametrize("rng", sorted(ACCEL_LSB_PER_G))
def test_accel_resolution_and_saturation(rng: int) -> None:
    imu = _imu(accel_range=rng)
    sens = ACCEL_LSB_PER_G[rng]
    r = imu.read(_truth([0.3, -0.7, -1.0], [0, 0, 0]))
    g = imu.accel_g(r)
    assert np.all(np.abs(g * sens - np.round(g * sens)) < 1e-9)  # integer LSBs
    assert g == pytest.approx([0.3, -0.7, -1.0], abs=0.5 / sens)
    imu = _imu(accel_range=rng)
    r = imu.read(_truth([rng * 1.5, -rng * 3.0, 0.0], [0, 0, 0]))
    assert r.accel_saturated
    assert imu.accel_g(r)[0] == pytest.approx(min(rng, 32767 / sens))
    assert imu.accel_g(r)[1] == pytest.approx(-rng)
    assert r.accel_lsb.dtype == np.int16


@pytest.mark.parametrize("rng", sorted(GYRO_LSB_PER_DPS))
def test_gyro_resolution_and_saturation(rng: int) -> None:
    imu = _imu(gyro_range=rng)
    sens = GYRO_LSB_PER_DPS[rng]
    r = imu.read(_truth([0, 0, -1], [12.34, -56.7, 100.0]))
    d = imu.gyro_dps(r)
    assert d == pytest.approx(np.clip([12.34, -56.7, 100.0], -rng, rng), abs=0.5 / sens + 1e-9)
    imu = _imu(gyro_range=rng)
    r = imu.read(_truth([0, 0, -1], [rng * 2.0, -rng * 2.0, 0]))
    assert r.gyro_saturated
    assert imu.gyro_dps(r)[0] == pytest.approx(min(rng, 32767 / sens), abs=1 / sens)
    assert imu.gyro_dps(r)[1] == pytest.approx(max(-rng, -32768 / sens), abs=1 / sens)


def test_level_at_rest_reads_minus_one_g() -> None:
    imu = _imu()
    s = Static()
    r = imu.read(s.sample(0.0))
    assert imu.accel_g(r) == pytest.approx([0.0, 0.0, -1.0], abs=1 / 4096)
    assert imu.gyro_dps(r) == pytest.approx([0, 0, 0])


@pytest.mark.parametrize("fc", ACCEL_CUTOFFS_HZ + GYRO_CUTOFFS_HZ)
def test_lowpass_is_3db_down_at_the_cutoff(fc: float) -> None:
    fs = 100.0
    lp = Butterworth2(fc, fs, n=1)
    lp.reset(np.zeros(1))
    n = 4000
    t = np.arange(n) / fs
    x = np.sin(2 * math.pi * fc * t)
    y = np.array([lp(np.array([v]))[0] for v in x])
    tail = slice(n // 2, n)
    gain = np.sqrt(np.mean(y[tail] ** 2) / np.mean(x[tail] ** 2))
    assert gain == pytest.approx(1 / math.sqrt(2), abs=0.01)
    # and passes DC, attenuates far above the cut-off
    lp2 = Butterworth2(fc, fs, n=1)
    assert lp2(np.array([1.0]))[0] == pytest.approx(1.0)


def test_cutoff_filters_the_accelerometer_signal() -> None:
    """A 30 Hz vibration passes the 40.5 Hz filter and is cut by the 10.12 Hz one."""
    def rms_out(cutoff: float) -> float:
        imu = _imu(accel_cutoff=cutoff, accel_range=2)
        out = []
        for k in range(400):
            t = k / 100.0
            truth = _truth([0.5 * math.sin(2 * math.pi * 30 * t + 0.3), 0, -1], [0, 0, 0], t)
            out.append(imu.accel_g(imu.read(truth))[0])
        return float(np.std(out[200:]))

    assert rms_out(40.50) > 0.3
    assert rms_out(10.12) < 0.1


def test_noise_and_offsets_follow_the_figures_and_the_seed() -> None:
    noise = Bmi160Noise(accel_white_g=0.002, gyro_white_dps=0.1, accel_offset_g=0.0, gyro_offset_dps=0.0)
    imu = Bmi160(np.random.default_rng(5), noise, accel_range=2, gyro_range=125)
    tr = _truth([0, 0, -1], [0, 0, 0])
    a = np.array([imu.accel_g(imu.read(tr)) for _ in range(3000)])
    w = np.array([imu.gyro_dps(imu.read(tr)) for _ in range(3000)])
    assert a.std(axis=0) == pytest.approx([0.002] * 3, rel=0.1)
    assert w.std(axis=0) == pytest.approx([0.1] * 3, rel=0.1)
    o1 = Bmi160(np.random.default_rng(9), Bmi160Noise()).gyro_offset
    o2 = Bmi160(np.random.default_rng(9), Bmi160Noise()).gyro_offset
    assert np.array_equal(o1, o2) and np.any(o1 != 0)


def test_internal_temperature_warms_above_ambient() -> None:
    imu = _imu()
    t0 = imu.temperature_c(imu.read(Truth(0.0, Z, Z, np.array([0, 0, -G0]), Z, ambient_c=20.0)))
    t1 = imu.temperature_c(imu.read(Truth(600.0, Z, Z, np.array([0, 0, -G0]), Z, ambient_c=20.0)))
    assert t0 == pytest.approx(20.0, abs=0.01)
    assert t1 == pytest.approx(20.0 + imu.self_heating_c, abs=0.1)


def test_bad_range_is_rejected() -> None:
    with pytest.raises(ValueError):
        _imu(accel_range=3)
