"""The compiled kernels (vimu.firmware_sim.kernels) against the code they stand for: the filters' numpy and scalar
steps, the sensor models' Python chains, on the same inputs side by side. Without numba these tests skip (the
numpy path is then the only one, and every other test runs it)."""
from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from vimu.firmware_sim import filters, kernels, scenarios

from vimu.analysis import simulation
from vimu.firmware_sim.config import Config
from vimu.firmware_sim.filters.ahrs import Ahrs, CompiledAhrs
from vimu.firmware_sim.filters.base import ImuSample
from vimu.firmware_sim.filters.ekf_batch import BatchEkf
from vimu.firmware_sim.filters.supervisor import Supervised
from vimu.firmware_sim.samples import Truth
from vimu.firmware_sim.sensors.bm1422 import Bm1422
from vimu.firmware_sim.sensors.bmi160 import Bmi160, Bmi160Noise

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(kernels.load() is None, reason="numba not installed or VIMU_JIT=0")


def _stream(seconds: float, seed: int = 3) -> tuple[list[ImuSample], list[float]]:
    """A node's own samples on the ride (test_precision's recorder)."""
    from test_precision import _stream as record

    return record(seconds, "ride", seed)


@pytest.fixture(scope="module")
def ride40() -> tuple[list[ImuSample], list[float]]:
    samples, dts = _stream(40.0)
    # a GPS 30 m/s off for 2.5 s (rejected, then de-weighted after a second of rejections) and a magnetometer
    # disturbed for 1.5 s (its magnitude off: skipped), then a GPS outage of 6 s (the EKF falls back)
    out = []
    for s in samples:
        gps, mag = s.gps_vel, s.mag_ut
        if gps is not None and 10.0 <= s.t < 12.5:
            gps = gps + np.array([30.0, 0.0, 0.0])
        if mag is not None and 14.0 <= s.t < 15.5:
            mag = mag * 1.6
        if 20.0 <= s.t < 26.0:
            gps = None
        out.append(ImuSample(s.t, s.accel_g, s.gyro_dps, s.temp_c, mag, gps, s.delay_s, s.speed_ms))
    return out, dts


def _run(f: Any, samples: list[ImuSample], dts: list[float]) -> tuple[np.ndarray, list[Any]]:
    out = []
    for s, dt in zip(samples, dts):
        a = f.step(s, dt)
        out.append((a.roll, a.pitch, a.yaw, a.fallback))
    return np.array([o[:3] for o in out]), [o[3] for o in out]


@pytest.mark.slow
@pytest.mark.parametrize("name", ["ekf-gps", "ekf-mag", "ekf-gps-mag"])
def test_the_compiled_ekf_step_is_the_numpy_step(ride40: Any, name: str) -> None:
    """Supervised EKF with its ahrs backup, compiled and numpy, on the same 40 s with a GPS fault (rejections,
    then the de-weighting), a magnetometer disturbance and an outage: the same outputs and fallbacks, the same
    counts of accepted, rejected and skipped updates, the same x and P to rounding."""
    samples, dts = ride40
    compiled = filters.make(filters.CODES[name], Config())
    with kernels.disabled():
        plain = filters.make(filters.CODES[name], Config())
    assert isinstance(compiled, Supervised) and isinstance(plain, Supervised)
    assert compiled.ekf._k is not None and plain.ekf._k is None
    assert type(compiled.backup) is CompiledAhrs and type(plain.backup) is Ahrs
    a1, fb1 = _run(compiled, samples, dts)
    a0, fb0 = _run(plain, samples, dts)
    e1, e0 = compiled.ekf, plain.ekf
    assert e1.accepted == e0.accepted and e1.rejected == e0.rejected and e1.skipped == e0.skipped
    assert fb1 == fb0 and any(fb1)
    if e1.use_gps:
        assert e1.rejected["gps"] >= 20 and e1.accepted["gps"] > 200  # the fault was seen, then taken de-weighted
    if e1.use_mag:
        assert e1.rejected["mag"] >= 150
    d = a1 - a0
    d[:, 2] = (d[:, 2] + 180.0) % 360.0 - 180.0
    assert np.abs(d).max() < 1e-9
    assert e1.x == pytest.approx(e0.x, rel=1e-9, abs=1e-12)
    assert e1.P == pytest.approx(e0.P, rel=1e-7, abs=1e-15)
    assert np.array_equal(e1.P, e1.P.T)  # the compiled prediction keeps P exactly symmetric


def test_the_compiled_ekf_takes_a_state_set_from_outside() -> None:
    """x and P assigned by a caller (any layout, a list) are taken: the step converts them once."""
    e = filters.make(1, Config())
    assert isinstance(e, Supervised)
    ekf = e.ekf
    s = ImuSample(0.0, np.array([0.0, 0.0, -1.0]), np.array([0.0, 0.0, 0.0]), 25.0, None, np.array([10.0, 0, 0]))
    ekf.advance(s, 0.01)
    ekf.P = np.asfortranarray(ekf.P * 2.0)
    ekf.x = list(ekf.x)  # type: ignore[assignment]
    ekf.advance(ImuSample(0.01, s.accel_g, s.gyro_dps, 25.0, None, None), 0.01)
    assert isinstance(ekf.x, np.ndarray) and ekf.P.flags.c_contiguous and np.all(np.isfinite(ekf.P))


def test_the_compiled_ahrs_is_the_scalar_ahrs(ride40: Any) -> None:
    """ahrs alone (with its rest, speed and heading paths) compiled and scalar: the same angles bit for bit, the
    same rest, bias, heading and disturbance counts; reset to a start attitude and set_yaw as well."""
    samples, dts = ride40
    field = (23.8, 1.5, 40.5)
    compiled = Ahrs(field)
    with kernels.disabled():
        plain = Ahrs(field)
    assert type(compiled) is CompiledAhrs and type(plain) is Ahrs
    a1, _ = _run(compiled, samples, dts)
    a0, _ = _run(plain, samples, dts)
    assert np.array_equal(a1, a0)
    assert compiled.mag_disturbed == plain.mag_disturbed > 0
    assert compiled.bias == plain.bias and compiled.q_gyr == plain.q_gyr and compiled.delta == plain.delta
    assert compiled.work() == plain.work()
    # a start attitude, a yaw set from outside, a sample at rest
    from vimu.firmware_sim.filters.base import Attitude

    for f in (compiled, plain):
        f.reset(Attitude(10.0, -5.0, 40.0))
        f.step(samples[0], 0.01)
        f.set_yaw(-20.0)
        for i in range(400):  # at rest (the ride's speed is held a second, then dropped)
            f.step(ImuSample(1.0 + 0.01 * i, np.array([0.0, 0.0, -1.0]), np.array([0.3, -0.2, 0.1]), 25.0, None,
                             None), 0.01)
    assert compiled.attitude() == plain.attitude()
    assert compiled.at_rest and plain.at_rest and compiled.bias == plain.bias


def _truths(n: int, seed: int = 5) -> list[Truth]:
    """Hard motion: specific force and rates beyond 2 g and 125 deg/s (saturation), warming ambient (drift)."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        t = k * 0.01
        out.append(Truth(t, np.array([0.3 * math.sin(t), 0.2 * math.cos(0.7 * t), 2.0 * math.sin(0.3 * t)]),
                         rng.normal(0.0, 1.5, 3), np.array([0.0, 0.0, -9.80665]) + rng.normal(0.0, 12.0, 3),
                         np.array([10.0, 1.0, 0.0]), 20.0 + 0.05 * t))
    return out


def test_the_compiled_bmi160_chain_is_bit_identical() -> None:
    """The BMI160 compiled and in Python, same seed: the same registers every sample, saturated ones too, before
    and after a reconfiguration (range and low-pass), with samples tracked but not read between."""
    truths = _truths(3000)
    c = Bmi160(np.random.default_rng(1), Bmi160Noise(), accel_range=2, gyro_range=125)
    with kernels.disabled():
        p = Bmi160(np.random.default_rng(1), Bmi160Noise(), accel_range=2, gyro_range=125)
    assert c._k is not None and p._k is None
    saturated = 0
    for i, tr in enumerate(truths):
        if i == 1500:
            c.configure(4, 250, 10.12, 39.9, 100.0)
            p.configure(4, 250, 10.12, 39.9, 100.0)
        if i % 7 == 3:
            c.track(tr)
            p.track(tr)
            continue
        rc, rp = c.read(tr), p.read(tr)
        assert np.array_equal(rc.lsb6, rp.lsb6) and rc.temp_lsb == rp.temp_lsb
        assert (rc.accel_saturated, rc.gyro_saturated) == (rp.accel_saturated, rp.gyro_saturated)
        saturated += rc.accel_saturated or rc.gyro_saturated
        phys, temp, sat = c.read_physical(tr)
        rp2 = p.read(tr)
        assert np.array_equal(phys, p.physical(rp2)) and temp == p.temperature_c(rp2)
        assert sat == (rp2.accel_saturated or rp2.gyro_saturated)
    assert saturated > 100


def test_the_compiled_bm1422_is_bit_identical() -> None:
    """The magnetometer compiled and in Python, with hard iron and a disturbance window: the same readings."""
    truths = _truths(2000)
    kw: dict[str, Any] = dict(hard_iron=np.array([-60.0, -40.0, -60.0]), disturbances=((5.0, 8.0, (30.0, 0.0, -5.0)),))
    c = Bm1422(np.random.default_rng(2), **kw)
    with kernels.disabled():
        p = Bm1422(np.random.default_rng(2), **kw)
    assert c._k is not None and p._k is None
    for tr in truths:
        assert np.array_equal(c.read(tr), p.read(tr))


@pytest.mark.slow
def test_the_compiled_batch_ekf_is_the_numpy_batch() -> None:
    """BatchEkf compiled (the scalar step on each filter) and numpy, N = 4 with different noise each, on the ride
    with a GPS fault: the same states to rounding and the same rejection counts and streaks."""
    samples, dts = _stream(20.0, seed=4)
    rng = np.random.default_rng(0)
    c = BatchEkf(4, use_gps=True, use_mag=True)
    with kernels.disabled():
        p = BatchEkf(4, use_gps=True, use_mag=True)
    assert c._k is not None and p._k is None
    for s, dt in zip(samples, dts):
        acc = s.accel_g + rng.normal(0.0, 0.002, (4, 3))
        gyr = s.gyro_dps + rng.normal(0.0, 0.1, (4, 3))
        gps = None if s.gps_vel is None else s.gps_vel + rng.normal(0.0, 0.1, (4, 3))
        if gps is not None and 8.0 <= s.t < 10.0:
            gps[1:3] += 25.0
        mag = None if s.mag_ut is None else s.mag_ut + rng.normal(0.0, 0.3, (4, 3))
        for b in (c, p):
            b.step(acc, gyr, dt, gps, mag)
    assert c.rejected == p.rejected and c.rejected["gps"] > 0
    assert all(np.array_equal(c.streak[k], p.streak[k]) for k in c.streak)
    assert c.x == pytest.approx(p.x, rel=1e-9, abs=1e-10)
    assert c.P == pytest.approx(p.P, rel=1e-7, abs=1e-14)


@pytest.mark.slow
def test_simulate_compiled_and_numpy_give_the_same_ride() -> None:
    """The node end to end (sensors, filter, lag compensation) with VIMU_JIT=0 in another process and compiled
    here: the same angles on the ride to 1e-9 deg."""
    here = simulation.simulate(scenarios.make("ride", seed=1), "ekf-gps-mag", 20.0, seed=1)
    code = ("import json, sys; from vimu.firmware_sim import kernels, scenarios; from vimu.analysis import simulation; "
            "assert kernels.load() is None; "
            "r = simulation.simulate(scenarios.make('ride', seed=1), 'ekf-gps-mag', 20.0, seed=1); "
            "json.dump(r.est.tolist(), sys.stdout)")
    env = dict(os.environ, VIMU_JIT="0", PYTHONPATH=str(ROOT))
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300,
                         check=True)
    import json

    there = np.array(json.loads(out.stdout))
    d = here.est - there
    d[:, 2] = (d[:, 2] + 180.0) % 360.0 - 180.0
    assert np.abs(d).max() < 1e-9


def test_the_cache_is_keyed_by_the_sources() -> None:
    """The cache directory is named after a hash of the kernels' sources and moves under NUMBA_CACHE_DIR."""
    d = kernels.cache_dir()
    assert len(os.path.basename(d)) == 16 and int(os.path.basename(d), 16) >= 0
    env = dict(os.environ, NUMBA_CACHE_DIR="/tmp/vimu-numba-test", PYTHONPATH=str(ROOT))
    out = subprocess.run([sys.executable, "-c", "from vimu.firmware_sim import kernels; print(kernels.cache_dir())"],
                         env=env, capture_output=True, text=True, timeout=60, check=True).stdout.strip()
    assert out == os.path.join("/tmp/vimu-numba-test", os.path.basename(d))


def test_a_read_only_input_compiles_nothing_new() -> None:
    """A scenario's shared read-only zero vector (static, thermal) reaches the kernels as a writeable copy: no
    second version compiled in the middle of a run (a stall of a second on a real-time node)."""
    k = kernels.load()
    assert k is not None
    before = {name: len(getattr(k, name).signatures) for name in ("bmi160_read", "bm1422_read", "bmi160_filter")}
    node = simulation.make_node(scenarios.make("static", seed=0), "ekf-gps-mag", seed=0)
    simulation.run(node, 2.0)
    node = simulation.make_node(scenarios.make("thermal", seed=0), "ahrs", seed=0)
    simulation.run(node, 2.0)
    after = {name: len(getattr(k, name).signatures) for name in before}
    assert after == before, (before, after)


def test_filters_and_sensors_switched_mid_run_go_on_as_if_compiled_from_the_start(ride40: Any) -> None:
    """What the kernels compiled in the background do to a running filter or sensor: ``use_kernels`` mid-run
    carries its state over, and the rest of the run is the run compiled from its start (the sensors and ahrs bit
    for bit, the supervised EKF to 1e-9 deg with the same update counts)."""
    k = kernels.load()
    samples, dts = ride40
    half = len(samples) // 2
    for name in ("ahrs", "ekf-gps-mag"):
        compiled = filters.make(filters.CODES[name], Config())
        with kernels.disabled():
            switched = filters.make(filters.CODES[name], Config())
        a0, _ = _run(switched, samples[:half], dts[:half])
        switched.use_kernels(k)
        a1, _ = _run(switched, samples[half:], dts[half:])
        ref, _ = _run(compiled, samples, dts)
        got = np.vstack((a0, a1))
        if name == "ahrs":
            assert type(switched) is CompiledAhrs and np.array_equal(got, ref)
            assert switched.bias == compiled.bias and switched.q_acc == compiled.q_acc
            continue
        assert isinstance(switched, Supervised) and switched.ekf._k is k and type(switched.backup) is CompiledAhrs
        d = got - ref
        d[:, 2] = (d[:, 2] + 180.0) % 360.0 - 180.0
        assert np.abs(d).max() < 1e-9
        assert switched.ekf.accepted == compiled.ekf.accepted and switched.ekf.rejected == compiled.ekf.rejected
    truths = _truths(2000)
    c = Bmi160(np.random.default_rng(1), Bmi160Noise(), accel_range=2, gyro_range=125)
    m = Bm1422(np.random.default_rng(2), hard_iron=np.array([-60.0, -40.0, -60.0]))
    with kernels.disabled():
        p = Bmi160(np.random.default_rng(1), Bmi160Noise(), accel_range=2, gyro_range=125)
        pm = Bm1422(np.random.default_rng(2), hard_iron=np.array([-60.0, -40.0, -60.0]))
    for i, tr in enumerate(truths):
        if i == 777:  # mid-stream: the low-pass primed, the drift under way, a noise block half used
            p.use_kernels(k)
            pm.use_kernels(k)
            assert p._k is k and pm._k is k
        if i % 7 == 3:
            c.track(tr)
            p.track(tr)
            continue
        assert np.array_equal(c.read(tr).lsb6, p.read(tr).lsb6)
        assert np.array_equal(m.read(tr), pm.read(tr))


def test_a_node_built_while_the_kernels_compile_switches_at_its_next_cycle(monkeypatch: pytest.MonkeyPatch) -> None:
    """While :func:`kernels.background` compiles, load() answers None: a node built then runs its numpy code;
    at the first cycle after the kernels are ready its filter and sensors switch, and its angles are those of a
    node compiled from the start (1e-9 deg)."""
    k = kernels.load()
    ref = simulation.make_node(scenarios.make("ride", seed=2), "ekf-gps-mag", seed=2)
    monkeypatch.setattr(kernels, "_deferred", True)
    monkeypatch.setattr(kernels, "_tried", False)
    assert kernels.load() is None and kernels.deferred()
    node = simulation.make_node(scenarios.make("ride", seed=2), "ekf-gps-mag", seed=2)
    f = node.filter
    assert isinstance(f, Supervised) and f.ekf._k is None and type(f.backup) is Ahrs and node.imu._k is None
    first = simulation.run(node, 5.0)
    assert f.ekf._k is None and node.imu._k is None  # still compiling: still numpy
    monkeypatch.setattr(kernels, "_tried", True)  # the background thread's end: the kernels loaded here
    monkeypatch.setattr(kernels, "_deferred", False)
    second = simulation.run(node, 5.0)
    assert f.ekf._k is k and type(f.backup) is CompiledAhrs and node.imu._k is k and node.board.mag._k is k
    whole = simulation.run(ref, 10.0)
    d = np.vstack((first.est, second.est)) - whole.est
    d[:, 2] = (d[:, 2] + 180.0) % 360.0 - 180.0
    assert np.abs(d).max() < 1e-9
