"""The soak in CI (issue 12, section 3): a 10 min slice of virtual time and a short slice of real time on the
virtual bus, through the code of ``bench/soak.py`` (its 1 h real and 24 h virtual runs are the bench's). RSS
growth is the bench's figure, not asserted here (too noisy on a short run); nothing here asserts speed."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from typing import Any

import can
import pytest

from vimu.firmware_sim import protocol
from vimu.firmware_sim.protocol import ConfigServer

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]


def _load_soak() -> Any:
    if "vimu_bench_soak" in sys.modules:
        return sys.modules["vimu_bench_soak"]
    spec = importlib.util.spec_from_file_location("vimu_bench_soak", REPO / "bench" / "soak.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


soak = _load_soak()
SLICE_H = 10 / 60
COUNTED = ("IMU_Angles", "IMU_Mag", "IMU_MagRaw", "IMU_Status")


@pytest.fixture(scope="module")
def ten_minutes() -> dict[str, Any]:
    return soak.run_virtual(SLICE_H, get_every_s=30.0, lock_every_s=90.0, first_lock_s=20.0, rss_every_s=60.0)


def test_ten_virtual_minutes_keep_the_grid(ten_minutes: dict[str, Any]) -> None:
    r = ten_minutes
    assert r["cycles"] == 60_000
    assert abs(r["mean_period_error_us"]) <= 1.0 and r["off_grid_ticks"] == 0 and r["dropped_ticks"] == 0
    assert r["overruns"] == 0 and r["checks"]["grid"]


def test_ten_virtual_minutes_counters_wrap_without_a_gap(ten_minutes: dict[str, Any]) -> None:
    frames = ten_minutes["frames"]
    assert frames["IMU_Angles"]["count"] == ten_minutes["cycles"]
    for name in COUNTED:
        f = frames[name]
        assert f["counter_gaps"] == 0 and f["counter_repeats"] == 0, (name, f)
        assert f["first_counter"] == 1
        # the values run 1, 2, ... modulo the width: they wrap once per modulus frames, and end where the count says
        assert f["counter_wraps"] == f["count"] // f["modulus"] > 0, (name, f)
        assert f["last_counter"] == f["count"] % f["modulus"], (name, f)
    assert frames["IMU_Status"]["modulus"] == 64 and frames["IMU_Angles"]["modulus"] == 256
    assert frames["IMU_Status"]["count"] == 6000
    assert ten_minutes["checks"]["counters"]


def test_ten_virtual_minutes_state_finite(ten_minutes: dict[str, Any]) -> None:
    r = ten_minutes
    assert r["finite_checks"] >= 600 and r["nonfinite_checks"] == 0 and r["filter_resets"] == 0
    assert r["angles_nonfinite"] == 0 and r["checks"]["finite"]


def test_ten_virtual_minutes_lock_timeout_right_to_the_end(ten_minutes: dict[str, Any]) -> None:
    r = ten_minutes
    timeout = protocol.LOCK_TIMEOUT_S
    assert r["lock_checks"] >= 5 and r["lock_ok"] == r["lock_checks"], r["first_lock_failure"]
    # from the status frames (10 Hz): locked again within one status period after the timeout
    assert timeout <= r["lock_measured_min_s"] and r["lock_measured_max_s"] <= timeout + 0.1 + 0.011
    last = r["lock_last"]
    assert last["ok"] and last["refused"] == "Locked"
    assert r["unlock_rises"] == r["unlock_falls"] == r["lock_checks"]
    assert r["last_status"]["ConfigUnlocked"] == 0 and r["checks"]["lock"]


def test_ten_virtual_minutes_status_frames_right(ten_minutes: dict[str, Any]) -> None:
    r = ten_minutes
    assert r["status_frames"] == 6000 and r["status_bad"] == 0 and r["last_status_ok"]
    assert r["last_status"]["ActiveFilter"] == 3 and r["last_status"]["OverrunCount"] == 0
    assert r["config_crc_changes"] == 0 and r["decode_errors"] == 0 and r["unknown_frames"] == 0
    assert r["gets"] > 0 and r["get_failures"] == 0 and r["checks"]["status"] and r["checks"]["config"]


def test_the_monitor_sees_a_gap_a_repeat_and_a_wrap() -> None:
    """The checker itself: a lost frame and a repeated one are found, 255 -> 0 and 63 -> 0 are wraps."""
    from vimu.firmware_sim.frames import Frames

    f = Frames()
    m = soak.Monitor(expect_filter=3)

    def angles(counter: int) -> can.Message:
        return f.encode("IMU_Angles", {"Roll": 0.0, "Pitch": 0.0, "Yaw": 0.0, "AngleFilter": 3, "AngleValid": 1,
                                       "AngleFallback": 0, "AngleSpeedAided": 0, "AngleInputLate": 0,
                                       "AngleCounter": counter})

    for k, c in enumerate([254, 255, 0, 1, 3, 3, 4]):
        m.feed(angles(c), k * 0.01)
    tr = m.figures()["frames"]["IMU_Angles"]
    assert (tr["counter_wraps"], tr["counter_gaps"], tr["counter_lost"], tr["counter_repeats"]) == (1, 1, 1, 1)
    status = {"CycleTimeLast": 10.0, "CycleTimeMax": 10.0, "OverrunCount": 0, "ActiveFilter": 3,
              "FallbackActive": 0, "ErrSendFailed": 0, "ErrStoreCorrupt": 0, "ErrStoreWrite": 0,
              "ConfigUnlocked": 0, "Mode": 0}
    for k, c in enumerate([62, 63, 0]):
        m.feed(f.encode("IMU_Status", {**status, "FrameCounter": c}), k * 0.1)
    m.feed(f.encode("IMU_Status", {**status, "FrameCounter": 1, "ErrSendFailed": 1}), 0.3)
    st = m.figures()
    assert st["frames"]["IMU_Status"]["counter_wraps"] == 1 and st["frames"]["IMU_Status"]["counter_gaps"] == 0
    assert st["status_bad"] == 1 and not st["last_status_ok"]


def test_a_wrong_lock_timeout_is_caught(monkeypatch: pytest.MonkeyPatch) -> None:
    """A node that locks itself after 20 s instead of 30 s fails the soak's lock check."""
    def touch(self: ConfigServer, now_ns: int) -> None:
        self.unlocked_until_ns = now_ns + 20_000_000_000

    monkeypatch.setattr(ConfigServer, "_touch", touch)
    r = soak.run_virtual(100 / 3600, get_every_s=1000.0, lock_every_s=1000.0, first_lock_s=5.0, rss_every_s=60.0)
    assert r["lock_checks"] == 1 and r["lock_ok"] == 0 and not r["checks"]["lock"]
    assert abs(r["lock_measured_min_s"] - 20.0) <= 0.11


def test_real_time_slice_on_the_virtual_bus(monkeypatch: pytest.MonkeyPatch) -> None:
    """20 s of real time, node and client threads on python-can's virtual bus; the lock timeout shortened to 4 s
    (the node and the client both read protocol.LOCK_TIMEOUT_S) so that the slice holds several checks."""
    monkeypatch.setattr(protocol, "LOCK_TIMEOUT_S", 4.0)
    r = soak.run_real(20 / 3600, get_every_s=2.0, lock_every_s=1.0, first_lock_s=1.0, rss_every_s=1.0,
                      lock_tolerance_s=0.3, channel="vimu-soak-test")
    assert not r["errors"]
    assert abs(r["cycle_p50_us"] - 10_000) <= 200, r["cycle_p50_us"]
    frames = r["frames"]
    assert r["cycles"] > 1000 and frames["IMU_Angles"]["count"] == r["cycles"]  # none lost on the way
    for name in COUNTED:
        f = frames[name]
        assert f["counter_gaps"] == 0 and f["counter_repeats"] == 0, (name, f)
        assert f["counter_wraps"] == (f["first_counter"] + f["count"] - 1) // f["modulus"], (name, f)
    assert r["checks"]["counters"] and r["checks"]["finite"]
    assert r["lock_checks"] >= 2 and r["lock_ok"] == r["lock_checks"], r["first_lock_failure"]
    assert r["lock_last"]["ok"] and r["lock_last"]["refused"] == "Locked"
    assert all(abs(x - 4.0) <= 0.3 for x in (r["lock_measured_min_s"], r["lock_measured_max_s"]))
    assert r["status_bad"] == 0 and r["last_status_ok"] and r["last_status"]["ConfigUnlocked"] == 0
    assert r["gets"] > 0 and r["get_failures"] == 0
