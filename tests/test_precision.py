"""The filters in float32 (the MCU's single precision) and float64 (the host's), and the ``work()`` record."""
from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from vimu.firmware_sim import filters, scenarios

from vimu.analysis import simulation
from vimu.firmware_sim.config import Config
from vimu.firmware_sim.filters.ahrs import Ahrs, CompiledAhrs
from vimu.firmware_sim.filters.arith import F32, F64, arith
from vimu.firmware_sim.filters.base import Attitude, ImuSample, Work
from vimu.firmware_sim.filters.complementary import ComplementaryFilter
from vimu.firmware_sim.filters.ekf import Ekf
from vimu.firmware_sim.filters.ekf_mag import EkfMag
from vimu.firmware_sim.filters.supervisor import Supervised

DTYPES = (np.float32, np.float64)


def _stream(seconds: float, scenario: str = "ride", seed: int = 0) -> tuple[list[ImuSample], list[float]]:
    """A node's own samples (accelerometer, gyro, magnetometer, GPS, wheel speed) of ``scenario``, copied."""
    node = simulation.make_node(scenarios.make(scenario, seed=seed), "cf", seed=seed)
    samples: list[ImuSample] = []
    dts: list[float] = []
    prev: float | None = None
    for _ in range(int(round(seconds * 100))):
        node.scheduler.run_cycle()
        s = node.sample
        assert s is not None
        samples.append(ImuSample(s.t, np.array(s.accel_g), np.array(s.gyro_dps), s.temp_c,
                                 None if s.mag_ut is None else np.array(s.mag_ut),
                                 None if s.gps_vel is None else np.array(s.gps_vel), s.delay_s, s.speed_ms))
        dts.append(0.01 if prev is None else s.t - prev)
        prev = s.t
    return samples, dts


@pytest.fixture(scope="module")
def ride20() -> tuple[list[ImuSample], list[float]]:
    return _stream(20.0)


def _without_gps(samples: list[ImuSample], t0: float, t1: float) -> list[ImuSample]:
    """The GPS left out between t0 and t1 (an outage: the supervised EKF falls back after its timeout)."""
    return [ImuSample(s.t, s.accel_g, s.gyro_dps, s.temp_c, s.mag_ut, None if t0 <= s.t < t1 else s.gps_vel,
                      s.delay_s, s.speed_ms) for s in samples]


def _scalar_state(f: Any) -> list[Any]:
    """The scalars a cf or an ahrs carries from step to step."""
    if isinstance(f, ComplementaryFilter):
        assert f._x is not None
        return list(f._x)
    assert isinstance(f, Ahrs)
    if isinstance(f, CompiledAhrs):  # float64 with the compiled step: its state is one float64 array
        assert f._st.dtype == np.float64
        return [*f.q_gyr, *f.q_acc, f.delta, *f.bias, f._rest_t, f.accel_long, f.speed_ms]
    # its state list (quaternions, heading, bias, the low-pass's state and coefficients, the rest detector's means
    # and flags) as it is, not through the attributes
    return [*f._st, *f.q_gyr, *f.q_acc, f.delta, *f.bias, f._rest_t, f.accel_long, f.speed_ms]


def _assert_scalars(values: list[Any], dtype: type) -> None:
    """float32: numpy float32 scalars, every one (a Python float among them is a silent upcast to double);
    float64: Python floats (or float64 scalars)."""
    values = [v for v in values if v is not None]
    assert values
    if dtype is np.float32:
        assert {type(v) for v in values} == {np.float32}
    else:
        assert all(isinstance(v, float) for v in values)


# --- the arithmetic layer ---------------------------------------------------------------------------------------
def test_arith_float32_functions_return_float32_and_agree_with_math() -> None:
    x, y = np.float32(0.7), np.float32(-2.5)
    cases: list[tuple[Callable[..., Any], tuple[Any, ...], float]] = [
                          (F32.sin, (x,), math.sin(0.7)), (F32.cos, (x,), math.cos(0.7)),
                          (F32.tan, (x,), math.tan(0.7)), (F32.sqrt, (x,), math.sqrt(0.7)),
                          (F32.asin, (x,), math.asin(0.7)), (F32.atan2, (x, y), math.atan2(0.7, -2.5)),
                          (F32.hypot, (x, y), math.hypot(0.7, -2.5)), (F32.copysign, (x, y), -0.7),
                          (F32.remainder, (np.float32(7.0), 2 * math.pi), math.remainder(7.0, 2 * math.pi)),
                          (F32.remainder, (np.float32(-3.5), 2 * math.pi), math.remainder(-3.5, 2 * math.pi))]
    for fn, args, ref in cases:
        r = fn(*args)
        assert type(r) is np.float32
        assert float(r) == pytest.approx(ref, rel=3e-7, abs=3e-7)
    # a Python float with a float32 stays float32 (NEP 50): literals and module constants need no conversion
    assert type(x * 0.017453292519943295 + 1.0) is np.float32
    assert [type(v) for v in F32.vec(np.array([1.0, 2.0, 3.0]))] == [np.float32] * 3
    assert F64.vec(np.array([1.0, 2.0])) == [1.0, 2.0] and type(F64.sin(0.5)) is float
    assert arith("float32") is F32 and arith(np.float64) is F64 and arith(float) is F64
    with pytest.raises(ValueError):
        arith(np.float16)


# --- the state's dtype ------------------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("dtype", DTYPES, ids=lambda d: np.dtype(d).name)
@pytest.mark.parametrize("name", ["ekf-gps", "ekf-mag", "ekf-gps-mag"])
def test_ekf_state_and_covariance_in_the_chosen_precision(ride20: Any, name: str, dtype: type) -> None:
    """After steps with GPS and magnetometer updates, a GPS outage (fallback to the backup) and its end: x, P,
    the noise's Q buffer and the field are of ``dtype``, and so is every scalar of the backup (ahrs)."""
    samples, dts = ride20
    samples = _without_gps(samples, 8.0, 15.0)
    f = filters.make(filters.CODES[name], Config(), dtype=dtype)
    assert isinstance(f, Supervised) and isinstance(f.ekf, Ekf)
    fallbacks = []
    kinds: set[str] = set()
    for s, dt in zip(samples, dts):
        a = f.step(s, dt)
        fallbacks.append(a.fallback)
        w = f.work()
        kinds |= {k for k, _ in w.updates}
        assert type(a.roll) is float and type(a.yaw) is float  # the output is converted once, at the end
    e = f.ekf
    assert e.initialised and e.resets == 0
    for arr in (e.x, e.P, e._A, e._Q, e.m_ref):
        assert arr.dtype == dtype
    assert any(fallbacks)  # the backup was output at some point
    if e.use_gps:
        assert e.accepted["gps"] > 50 and {"gps", "course"} <= kinds
        assert not all(fallbacks[-300:])  # back on the EKF after the outage
    if e.use_mag:
        assert e.accepted["mag"] > 1000 and "mag" in kinds
    _assert_scalars(_scalar_state(f.backup), dtype)


@pytest.mark.parametrize("dtype", DTYPES, ids=lambda d: np.dtype(d).name)
@pytest.mark.parametrize("name", ["cf", "ahrs"])
def test_cf_and_ahrs_scalars_in_the_chosen_precision(ride20: Any, name: str, dtype: type) -> None:
    """Every scalar the filter carries is of ``dtype`` after a ride with its speed, a rest-free run, magnetometer
    samples; in float32 a single Python float among them would be a double computed somewhere."""
    samples, dts = ride20
    f = filters.make(filters.CODES[name], Config(), dtype=dtype)
    for s, dt in zip(samples, dts):
        f.step(s, dt)
    _assert_scalars(_scalar_state(f), dtype)
    if isinstance(f, Ahrs):
        assert f.speed_ms is not None and f.heading_known  # the speed and the heading paths ran
        f.set_yaw(30.0)
        f.reset(Attitude(10.0, -5.0, 40.0))
        f.step(samples[0], 0.01)
        f.step(samples[1], 0.01)
        _assert_scalars([*f.q_gyr, *f.q_acc, f.delta], dtype)
        assert f.attitude().yaw == pytest.approx(40.0, abs=1.0)


def _strict_f32() -> Any:
    """float32 arithmetic whose functions insist on float32 arguments: a Python float or a float64 reaching one is
    a value computed in double somewhere in the step (the second argument of remainder, the first of copysign
    are the constants 2 pi, 1e-6 and pi)."""
    import copy

    o = copy.copy(F32)

    def strict(fn: Callable[..., Any], checked: tuple[int, ...]) -> Callable[..., Any]:
        def call(*args: Any) -> Any:
            for i in checked:
                assert type(args[i]) is np.float32, (fn, args)
            return fn(*args)
        return call

    for name in ("sin", "cos", "tan", "sqrt", "asin"):
        setattr(o, name, strict(getattr(F32, name), (0,)))
    o.atan2 = strict(F32.atan2, (0, 1))
    o.hypot = strict(F32.hypot, (0, 1))
    o.remainder = strict(F32.remainder, (0,))
    o.copysign = strict(F32.copysign, (1,))
    return o


class _MathInDouble:
    """``math`` for the filter modules, refusing a float32 operand (``math.sin(x)`` of a float32 computes in double
    and returns a Python float); the tests (isfinite) and constants pass."""

    def __getattr__(self, name: str) -> Any:
        fn = getattr(math, name)
        if not callable(fn) or name in ("isfinite", "isnan", "isinf"):
            return fn

        def call(*args: Any) -> Any:
            assert not any(isinstance(a, np.float32) for a in args), (name, args)
            return fn(*args)
        return call


@pytest.mark.parametrize("name", list(filters.CODES))
def test_float32_step_passes_no_double_into_its_functions(ride20: Any, name: str,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """Every trigonometric function, root and remainder of a float32 step gets float32 operands, and no float32
    value goes through ``math`` (a check on the scalar code paths, which the arrays' dtypes cannot see: a double
    rounded back when stored)."""
    import vimu.firmware_sim.filters.ahrs as ahrs_module
    import vimu.firmware_sim.filters.complementary as cf_module
    import vimu.firmware_sim.filters.ekf as ekf_module
    import vimu.firmware_sim.filters.supervisor as sup_module

    for module in (ahrs_module, cf_module, ekf_module, sup_module):
        monkeypatch.setattr(module, "math", _MathInDouble(), raising=False)
    samples, dts = ride20
    samples = _without_gps(samples, 8.0, 15.0)
    f = filters.make(filters.CODES[name], Config(), dtype=np.float32)
    strict = _strict_f32()
    parts = [f.ekf, f.backup] if isinstance(f, Supervised) else [f]
    for part in parts:
        part._o = strict  # type: ignore[attr-defined]
    for s, dt in zip(samples, dts):
        f.step(s, dt)
    if isinstance(f, Supervised):
        assert f.ekf.initialised and f.fallbacks >= 1
        f.backup.set_yaw(20.0)


def test_node_and_simulate_pass_the_precision_to_the_filter() -> None:
    node = simulation.make_node(scenarios.make("static", seed=0), "ekf-gps", precision="float32")
    assert node.precision == "float32"
    assert isinstance(node.filter, Supervised) and node.filter.ekf.P.dtype == np.float32
    w = node.filter.work()
    assert w.precision == "float32" and w.backup is not None and w.backup.precision == "float32"
    node = simulation.make_node(scenarios.make("static", seed=0), "ahrs")
    assert node.precision == "float64" and node.filter.dtype is np.float64  # type: ignore[union-attr]


# --- float32 against float64 ------------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["sine", "ride", "stepper"])
def test_float32_deviates_from_float64_slightly(scenario: str) -> None:
    """The SIL outputs of float32 and float64 on the same readings differ (float32 is really computed), by
    little: under 0.03 deg RMS and 0.1 deg at most (measured over 60 s: 2e-6 to 4e-3 deg RMS for the EKFs and
    the CF, up to 8e-3 deg for ahrs on the stepper, bench/bench_precision.py), with the same fallbacks."""
    for name in filters.CODES:
        r = {p: simulation.simulate(scenarios.make(scenario, seed=0), name, 20.0, precision=p)
             for p in ("float64", "float32")}
        d = np.abs((r["float32"].est - r["float64"].est + 180.0) % 360.0 - 180.0)
        rms = np.sqrt(np.mean(d * d, axis=0))
        assert rms.max() > 1e-8, (scenario, name)
        assert rms.max() < 0.03 and d.max() < 0.1, (scenario, name, rms, d.max())
        assert (r["float32"].fallback == r["float64"].fallback).mean() > 0.99


@pytest.mark.slow
def test_float32_covariance_symmetric_positive_definite_over_a_long_ride() -> None:
    """Ten minutes of the ride in float32 (ekf-gps-mag: a magnetometer update every cycle, GPS velocity and
    course every tenth): P stays symmetric to float32 rounding and positive definite at every check (once a
    second), and stays close to the float64 twin's."""
    node = simulation.make_node(scenarios.make("ride", seed=0), "cf", seed=0)
    twins = {}
    for dtype in DTYPES:
        f = filters.make(filters.CODES["ekf-gps-mag"], Config(), dtype=dtype)
        assert isinstance(f, Supervised)
        twins[dtype] = f.ekf
    e32, e64 = twins[np.float32], twins[np.float64]
    prev = None
    checks = 0
    for k in range(60_000):
        node.scheduler.run_cycle()
        s = node.sample
        assert s is not None
        dt = 0.01 if prev is None else s.t - prev
        prev = s.t
        e32.advance(s, dt)
        e64.advance(s, dt)
        if k % 100 == 99 and e32.initialised:
            p = e32.P.astype(np.float64)
            assert e32.P.dtype == np.float32
            assert np.abs(p - p.T).max() <= 1e-6 * np.abs(p).max()
            assert np.linalg.eigvalsh(0.5 * (p + p.T))[0] > 0.0
            d32, d64 = np.diag(p), np.diag(e64.P)
            assert np.abs(d32 - d64).max() <= 0.02 * d64.max() and np.all(np.abs(d32 / d64 - 1) < 0.2)
            checks += 1
    assert checks > 590 and e32.resets == 0 and e32.accepted["gps"] > 5000 and e32.accepted["mag"] > 50_000


# --- work() -----------------------------------------------------------------------------------------------------
def test_work_reports_the_updates_of_the_last_step(ride20: Any) -> None:
    samples, dts = ride20
    f = filters.make(filters.CODES["ekf-gps-mag"], Config())
    assert isinstance(f, Supervised)
    seen: dict[tuple[tuple[str, int], ...], int] = {}
    for s, dt in zip(samples, dts):
        f.step(s, dt)
        w = f.work()
        assert isinstance(w, Work) and w.filter == "ekf-gps-mag" and w.n == 12 and not w.joseph
        assert w.precision == "float64" and w.backup is not None and w.backup.filter == "ahrs"
        assert w.backup.n == 4 and w.fallback == f.fallback
        if f.ekf.initialised and w.predicted:
            # a GPS fix brings the velocity (3) and course (1) updates, the magnetometer its own (3) every cycle
            ran = w.updates + w.gated
            assert (("gps", 3) in ran) == (s.gps_vel is not None)
            assert (("mag", 3) in ran or ("mag", 0) in w.gated) == (s.mag_ut is not None)
        seen[w.updates] = seen.get(w.updates, 0) + 1
    assert seen.get((("gps", 3), ("course", 1), ("mag", 3)), 0) > 100
    assert seen.get((("mag", 3),), 0) > 1000
    first = filters.make(filters.CODES["ekf-gps"], Config())
    first.step(samples[1], 0.01)  # no fix yet: the EKF waits, nothing predicted
    assert not first.work().predicted and first.work().updates == ()


def test_work_of_cf_ahrs_and_a_rejected_update(ride20: Any) -> None:
    samples, dts = ride20
    cf = filters.make(filters.CODES["cf"], Config())
    cf.step(samples[0], 0.01)
    assert cf.work() == Work("cf", 3, False)  # the first sample initialises
    cf.step(samples[1], 0.01)
    assert cf.work().predicted and cf.work().updates == ()
    ahrs = filters.make(filters.CODES["ahrs"], Config())
    for s, dt in zip(samples[:10], dts[:10]):
        ahrs.step(s, dt)
    assert ahrs.work().predicted and ahrs.work().updates == (("mag", 1),)
    bad = ImuSample(samples[10].t, samples[10].accel_g, samples[10].gyro_dps, 25.0, samples[10].mag_ut * 3.0)
    ahrs.step(bad, 0.01)
    assert ahrs.work().updates == () and ahrs.work().gated == (("mag", 0),)
    ekf = filters.make(filters.CODES["ekf-gps-mag"], Config())
    assert isinstance(ekf, Supervised)
    for s, dt in zip(samples[:300], dts[:300]):
        ekf.step(s, dt)
    fix = next(s for s in samples[300:] if s.gps_vel is not None)
    far = ImuSample(fix.t, fix.accel_g, fix.gyro_dps, 25.0, fix.mag_ut, fix.gps_vel + 30.0, fix.delay_s)
    ekf.step(far, 0.01)
    assert ("gps", 3) in ekf.work().gated and ("gps", 3) not in ekf.work().updates


@pytest.mark.parametrize("dtype", DTYPES, ids=lambda d: np.dtype(d).name)
def test_accel_angles_without_force_across_x_say_0_or_90_not_180(dtype: type) -> None:
    """Free fall (no specific force) and a force along x alone: the pitch is 0 and +-90 deg; rounding left the
    denominator of eq. 2.15 at -0.0 in float32 (sin(-pi) > 0 there), and atan2 said 180 deg."""
    from vimu.firmware_sim.filters.complementary import accel_angles

    o = arith(dtype)
    zero = o.f(0.0)
    assert float(accel_angles(zero, zero, zero, o=o)[1]) == 0.0
    assert float(accel_angles(o.f(1.0), zero, zero, o=o)[1]) == pytest.approx(math.pi / 2)
    assert float(accel_angles(o.f(-1.0), o.f(-0.0), zero, o=o)[1]) == pytest.approx(-math.pi / 2)
    cf = ComplementaryFilter(dtype=dtype)
    assert cf.step(ImuSample(0.0, np.zeros(3), np.zeros(3), 25.0), 0.01).pitch == 0.0


def test_forgetting_the_unobserved_velocity_leaves_ekf_mag_attitude_alone(ride20: Any,
                                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """ekf-mag measures no velocity: its velocity variance grows without bound (t^3; in float32 P stops being
    positive definite after about 12 h of the ride, bench/bench_precision.py --hours 24), and past (100 m/s)^2 the
    velocity is forgotten. With the bound at once (1e-6, every second) and never (inf) the attitude and gyro bias
    are the same to the last bit: nothing of them reads the velocity block; P stays symmetric positive definite."""
    import vimu.firmware_sim.filters.ekf as ekf_module

    samples, dts = ride20
    states = {}
    for bound in (math.inf, 1e-6):
        monkeypatch.setattr(ekf_module, "VELOCITY_VARIANCE_MAX", bound)
        e = EkfMag()
        for s, dt in zip(samples, dts):
            e.advance(s, dt)
        states[bound] = (e.x.copy(), e.P.copy(), e.velocity_resets)
    (x0, p0, n0), (x1, p1, n1) = states[math.inf], states[1e-6]
    assert n0 == 0 and n1 >= 15
    assert np.array_equal(x0[3:9], x1[3:9]) and np.array_equal(p0[3:9, 3:9], p1[3:9, 3:9])
    assert not np.array_equal(p0[0:3, 0:3], p1[0:3, 0:3])
    assert np.array_equal(p1, p1.T) and np.linalg.eigvalsh(p1)[0] > 0.0
