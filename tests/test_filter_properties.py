"""Every filter on random finite input (hypothesis; a fixed set of examples in CI, `VIMU_HYPOTHESIS_RANDOM=1
VIMU_HYPOTHESIS_EXAMPLES=N` to search afresh): rates to +-2000 deg/s, specific force to +-16 g, fields to
+-1200 uT, GPS velocities to +-100 m/s, wheel speeds, dt jitter, dropouts of each aiding sensor. The outputs stay
finite and canonical (roll and yaw within +-180 deg, pitch within +-90 deg), and nothing raises."""
from __future__ import annotations

import math
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vimu.firmware_sim import filters
from vimu.firmware_sim.config import Config
from vimu.firmware_sim.filters.base import ImuSample

finite = st.floats(allow_nan=False, allow_infinity=False)


def vec(limit: float) -> st.SearchStrategy[tuple[float, float, float]]:
    f = st.floats(-limit, limit, allow_nan=False, allow_infinity=False)
    return st.tuples(f, f, f)


step = st.fixed_dictionaries({
    "accel": vec(16.0),
    "gyro": vec(2000.0),
    "mag": st.none() | vec(1200.0),
    "gps": st.none() | vec(100.0),
    "speed": st.none() | st.floats(0.0, 100.0),
    "dt": st.floats(0.001, 0.05),
})
# runs of a repeated step (a sensor stuck, a rest) as well as noise: each drawn step is held for 1-50 cycles
runs = st.lists(st.tuples(step, st.integers(1, 50)), min_size=1, max_size=40)


@settings(max_examples=int(os.environ.get("VIMU_HYPOTHESIS_EXAMPLES", "150")), deadline=None, database=None,
          derandomize=os.environ.get("VIMU_HYPOTHESIS_RANDOM") != "1", suppress_health_check=[HealthCheck.too_slow])
@given(code=st.sampled_from(sorted(filters.CODES.values())), seq=runs, start_still=st.integers(0, 300))
def test_every_filter_stays_finite_and_canonical_on_any_finite_input(code: int, seq: list, start_still: int) -> None:
    _drive(filters.make(code, Config()), seq, start_still, 1e-9)


def _drive(f: filters.Filter, seq: list, start_still: int, tol: float) -> None:
    """A start at rest (initialised filters), then the drawn steps: every output finite and canonical to ``tol``."""
    t = 0.0
    level = {"accel": (0.0, 0.0, -1.0), "gyro": (0.0, 0.0, 0.0), "mag": (23.8, 1.5, 40.5), "gps": (0.0, 0.0, 0.0),
             "speed": None, "dt": 0.01}
    for s, repeat in [(level, start_still)] + seq:
        for _ in range(repeat):
            t += s["dt"]
            sample = ImuSample(t, np.array(s["accel"]), np.array(s["gyro"]), 25.0,
                               None if s["mag"] is None else np.array(s["mag"]),
                               None if s["gps"] is None else np.array(s["gps"]), 0.0, s["speed"])
            a = f.step(sample, s["dt"])
            assert math.isfinite(a.roll) and math.isfinite(a.pitch) and math.isfinite(a.yaw), (f.name, a)
            assert abs(a.roll) <= 180.0 + tol and abs(a.yaw) <= 180.0 + tol and abs(a.pitch) <= 90.0 + tol, a
            assert isinstance(a.valid, bool)


# absurd inputs overflow float32 (its range ends at 3.4e38): the EKF then starts again (counted), numpy says so
@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning",
                            "ignore:invalid value encountered:RuntimeWarning")
@settings(max_examples=int(os.environ.get("VIMU_HYPOTHESIS_EXAMPLES", "60")), deadline=None, database=None,
          derandomize=os.environ.get("VIMU_HYPOTHESIS_RANDOM") != "1", suppress_health_check=[HealthCheck.too_slow])
@given(code=st.sampled_from(sorted(filters.CODES.values())), seq=runs, start_still=st.integers(0, 300))
def test_every_filter_in_float32_stays_finite_and_canonical_on_any_finite_input(code: int, seq: list,
                                                                                 start_still: int) -> None:
    """The same in float32 (the MCU's arithmetic): pi and pi/2 in float32 are a little more than their double
    values, so the bounds hold to 2e-5 deg; the state stays float32."""
    f = filters.make(code, Config(), dtype=np.float32)
    _drive(f, seq, start_still, 2e-5)
    ekf = getattr(f, "ekf", None)
    if ekf is not None:
        assert ekf.x.dtype == np.float32 and ekf.P.dtype == np.float32
