"""Fault injection (issue 12, section 1): the plan (``--fault SPEC``, a TOML file, the SIM_Fault frame) and what
the node does about each fault kind: the flag that shows it, the fallback taken, the recovery once it ends, nothing
persisted lost. In virtual time, the node's frames to a sink and decoded through the DBC."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from vimu.firmware_sim import scenarios

from vimu.analysis import simulation
from vimu.firmware_sim.clock import VirtualClock
from vimu.firmware_sim.errors import ConfigError
from vimu.firmware_sim.faults import KINDS, Fault, FaultPlan, load_toml, parse_spec
from vimu.firmware_sim.frames import Frames
from vimu.firmware_sim.node import Node
from vimu.firmware_sim.sensors.bmi160 import Bmi160Noise
from vimu.firmware_sim.store import NvStore
from nodeutil import drain
from vimu.tools import cli

F = Frames()


class Run:
    """A node in virtual time with its decoded frames, stamped with the node's time (s)."""

    def __init__(self, faults: list[Fault], filter_name: str = "ekf-gps", scenario: str = "ride", seed: int = 0,
                 node: Node | None = None) -> None:
        self.frames: list[tuple[float, str, dict[str, Any]]] = []
        self.node = node if node is not None else simulation.make_node(
            scenarios.make(scenario, seed=seed), filter_name, seed=seed, transmit=True,
            faults=FaultPlan(faults, seed=seed))
        self.node.sink = self._sink

    def _sink(self, msg: can.Message) -> None:
        d = F.decode(msg, decode_choices=False)
        if d is not None:
            self.frames.append(((self.node.clock.now_ns() - self.node.t0_ns) * 1e-9, d.name, d.signals))

    def run(self, seconds: float) -> Run:
        simulation.run(self.node, seconds)
        return self

    def signal(self, name: str, sig: str, t0: float = 0.0, t1: float = math.inf) -> list[tuple[float, Any]]:
        return [(t, s[sig]) for t, n, s in self.frames if n == name and t0 <= t < t1]

    def first(self, name: str, sig: str, value: Any, t0: float = 0.0) -> float | None:
        for t, v in self.signal(name, sig, t0):
            if v == value:
                return t
        return None


# --- the plan ----------------------------------------------------------------------------------------------------
def test_specs_parse_with_the_kinds_defaults() -> None:
    f = parse_spec("gyro-stuck@20+5:x=12.5")
    assert (f.kind, f.start_s, f.duration_s, f.target, f.value) == ("gyro-stuck", 20.0, 5.0, "x", 12.5)
    g = parse_spec("gps-degraded@3+2")
    assert g.value == KINDS["gps-degraded"][3] and g.target == "all"
    assert parse_spec("clock-stall@40=80").duration_s == 0.0
    assert parse_spec("read-error@1+1:mag").target == "mag"


@pytest.mark.parametrize("spec, why", [
    ("gyro-stuck", "not KIND@START"), ("warp-drive@1", "unknown fault kind"), ("gyro-stuck@-1", "start"),
    ("gyro-stuck@1+x", "duration 'x' is not a number"), ("gyro-stuck@1:imu", "target 'imu'"),
    ("read-error@1:x", "target 'x'"), ("rx-loss@1=2", "within 0..1"), ("gps-degraded@1=0.5", "within 1..1000"),
    ("clock-stall@1=0", "a stall of"), ("accel-bias@1=nan", "not a number"),
])
def test_bad_specs_say_why(spec: str, why: str) -> None:
    with pytest.raises(ConfigError, match=why):
        parse_spec(spec)


def test_a_toml_plan_and_its_errors(tmp_path: Path) -> None:
    good = tmp_path / "plan.toml"
    good.write_text('[[fault]]\nkind = "gps-outage"\nstart = 30\nduration = 10\n\n'
                    '[[fault]]\nkind = "gyro-bias"\nstart = 5.5\nduration = 60\ntarget = "z"\nvalue = 0.5\n')
    faults = load_toml(good)
    assert [(f.kind, f.start_s, f.duration_s, f.target, f.value) for f in faults] == [
        ("gps-outage", 30.0, 10.0, "all", None), ("gyro-bias", 5.5, 60.0, "z", 0.5)]
    for text, why in (('[[fault]]\nkind = "gps-outage"\n', "no 'start'"),
                      ('[[fault]]\nkind = "gps-outage"\nstart = "soon"\n', "not a number"),
                      ('[[fault]]\nkind = "gps-outage"\nstart = 1\nspeed = 3\n', "unknown key"),
                      ('[faults]\nx = 1\n', "unknown table"), ('[[fault]\n', "not TOML"),
                      ('[[fault]]\nkind = "nope"\nstart = 1\n', "fault 1: unknown fault kind")):
        bad = tmp_path / "bad.toml"
        bad.write_text(text)
        with pytest.raises(ConfigError, match=why):
            load_toml(bad)
    (tmp_path / "bin.toml").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(ConfigError, match="not a text file"):
        load_toml(tmp_path / "bin.toml")


@pytest.mark.parametrize("argv", [["--fault", "gyro-stuck@x"], ["--fault", "/nonexistent/plan.toml"]])
def test_the_cli_rejects_a_bad_fault_in_one_line(argv: list[str], tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["simulate", "--scenario", "static", "--filter", "cf", "--duration", "1", "--out",
                     str(tmp_path / "x.csv"), *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--fault" in err[0] and "Traceback" not in err[0]


def test_simulate_takes_a_fault_plan(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The same ride with a gyro stuck for 5 s: the angles differ from the fault-free run while it lasts."""
    out = [tmp_path / "a.csv", tmp_path / "b.csv"]
    for path, extra in zip(out, ([], ["--fault", "gyro-stuck@10+5:x=30"])):
        assert cli.main(["simulate", "--scenario", "ride", "--filter", "ekf-gps", "--duration", "20", "--out",
                         str(path), *extra]) == 0
    assert "fault gyro-stuck at 10 s for 5 s on x, 30 deg/s" in capsys.readouterr().err
    a, b = (np.genfromtxt(p, delimiter=",", names=True) for p in out)
    before, during = a["t"] < 10.0, (a["t"] > 10.5) & (a["t"] < 15.0)
    assert np.array_equal(a["roll_est"][before], b["roll_est"][before])
    assert np.max(np.abs(a["roll_est"][during] - b["roll_est"][during])) > 5.0


def test_one_cycle_faults_act_once_and_the_plan_empties() -> None:
    plan = FaultPlan([Fault("gyro-spike", 1.0), Fault("gps-outage", 0.5, 1.0)])
    seen = []
    for k in range(300):
        plan.cycle(k * 0.01)
        seen.append(plan.active_mask)
    spike = 1 << (KINDS["gyro-spike"][0] - 1)
    assert sum(1 for m in seen if m & spike) == 1
    assert plan.counters.started == 2 and plan.counters.ended == 2 and not plan.faults


# --- the node's answer, kind by kind --------------------------------------------------------------------------
def test_gps_outage_lost_then_fallback_then_back() -> None:
    """No fix: IMU_Health.GpsLost after 0.5 s; after ekf-timeout (5 s) without a correction the EKF's angles give way
    to the backup's (AngleFallback, FallbackActive); the first fixes after the outage bring the EKF back."""
    r = Run([Fault("gps-outage", 20.0, 10.0)]).run(36.0)
    lost = r.first("IMU_Health", "GpsLost", 1, 19.0)
    assert lost is not None and 20.4 <= lost <= 20.8
    fb = r.first("IMU_Angles", "AngleFallback", 1, 19.0)
    assert fb is not None and 24.5 <= fb <= 25.5
    back = r.first("IMU_Angles", "AngleFallback", 0, 30.0)
    assert back is not None and back < 31.0
    assert all(v == 0 for _, v in r.signal("IMU_Health", "GpsLost", 31.0))
    mask = [v for _, v in r.signal("SIM_FaultStatus", "FaultActiveMask", 21.0, 29.0)]
    assert mask and all(v == 1 << (KINDS["gps-outage"][0] - 1) for v in mask)


def test_gps_degraded_fixes_are_rejected_and_flagged() -> None:
    r = Run([Fault("gps-degraded", 20.0, 10.0, value=30.0)]).run(32.0)
    assert all(v == 0 for _, v in r.signal("IMU_Health", "GpsRejected", 6.0, 20.0))
    flagged = [v for _, v in r.signal("IMU_Health", "GpsRejected", 20.0, 30.0)]
    assert sum(flagged) > 0.5 * len(flagged)
    ekf = r.node.settings.ekf()
    assert ekf is not None and ekf.rejected["gps"] > 20


def test_a_mag_disturbance_is_flagged_and_rejected() -> None:
    """50 uT on every axis: the field's norm is off by more than 20 % (IMU_Mag.MagDisturbed) and the EKF rejects
    the magnetometer; the flag goes once the disturbance does."""
    r = Run([Fault("mag-disturbance", 10.0, 5.0, "all", 50.0)], filter_name="ekf-gps-mag").run(17.0)
    during = [v for _, v in r.signal("IMU_Mag", "MagDisturbed", 10.05, 15.0)]
    assert during and all(during)
    assert not any(v for _, v in r.signal("IMU_Mag", "MagDisturbed", 15.05, 17.0))
    ekf = r.node.settings.ekf()
    assert ekf is not None and ekf.rejected["mag"] > 50


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["gyro-stuck", "gyro-saturation", "read-error"])
def test_wrong_rates_make_the_angles_invalid_and_the_filter_start_afresh(kind: str) -> None:
    """A gyro stuck (at the ride's rate when it stuck), at full scale, or unreadable: within 0.3 s the angles are
    flagged not valid (and GyroStuck / GyroSaturated / ErrSensorRead show which); once the rates are right again the
    filter starts afresh (levelling in motion: the centripetal and braking accelerations taken out or waited for),
    its angles valid again at once and on the truth within 2 s."""
    r = Run([Fault(kind, 20.0, 5.0)], filter_name="ekf-gps-mag").run(26.0)
    invalid = r.first("IMU_Angles", "AngleValid", 0, 19.0)
    assert invalid is not None and 20.0 <= invalid <= 20.35
    assert all(v == 0 for _, v in r.signal("IMU_Angles", "AngleValid", 20.4, 25.0))
    flag = {"gyro-stuck": "GyroStuck", "gyro-saturation": "GyroSaturated", "read-error": "ErrSensorRead"}[kind]
    assert r.first("IMU_Health", flag, 1, 20.0) is not None
    valid = r.first("IMU_Angles", "AngleValid", 1, 25.0)
    assert valid is not None and valid < 26.0
    assert r.node.restarts_after_fault == 1
    res = simulation.run(r.node, 14.0)  # the estimate after the restart, against the truth
    assert res.true is not None
    err = np.abs(res.est[:, 0] - res.true[:, 0])
    assert np.max(err[res.t > 27.0]) < 2.0  # levelled in motion: the corner's lean, not upright
    if kind == "read-error":
        assert r.node.sensor_read_errors == 500  # one per cycle of 5 s, counted in IMU_Health
        counts = [v for _, v in r.signal("IMU_Health", "SensorReadErrors", 26.0)]
        assert counts and counts[-1] == 500


def test_at_rest_the_fresh_start_after_a_stuck_gyro_is_on_the_truth_at_once() -> None:
    r = Run([Fault("gyro-stuck", 5.0, 3.0, value=20.0)], filter_name="ekf-gps", scenario="static").run(8.1)
    assert r.node.restarts_after_fault == 1
    res = simulation.run(r.node, 2.0)
    assert res.true is not None
    assert np.max(np.abs(res.est[:, 0] - res.true[:, 0])[res.t > 8.5]) < 1.0


def test_an_accelerometer_stuck_or_saturated_is_flagged_only() -> None:
    r = Run([Fault("accel-stuck", 10.0, 2.0), Fault("accel-saturation", 15.0, 1.0, "z", -1.0)]).run(18.0)
    stuck = r.first("IMU_Health", "AccelStuck", 1, 9.0)
    assert stuck is not None and 10.25 <= stuck <= 10.45
    assert r.first("IMU_Health", "AccelSaturated", 1, 15.0) is not None
    assert all(v == 1 for _, v in r.signal("IMU_Angles", "AngleValid", 6.0, 18.0))
    assert not any(v for _, v in r.signal("IMU_Health", "AccelStuck", 12.2, 15.0))


def test_an_ideal_board_at_rest_is_not_taken_for_a_stuck_gyro() -> None:
    """No noise and no motion: every reading repeats; that is right, not a fault: the angles stay valid, and
    neither sensor reads stuck."""
    clock = VirtualClock()
    node = Node(clock, noise=Bmi160Noise.none())
    node.run(duration_s=2.0)
    assert node.attitude.valid and not node.checks.rates_bad
    health = node.health(clock.now_ns())
    assert health["AccelStuck"] == health["GyroStuck"] == 0


def test_an_ideal_board_braking_on_a_straight_is_not_taken_for_a_stuck_gyro() -> None:
    """No noise: going straight the gyro reads exactly 0 deg/s while the accelerometer's readings change as the
    ride brakes (from 10.7 s) and then corners: no stuck gyro, no fresh start, the angles valid throughout."""
    node = simulation.make_node(scenarios.make("ride"), "ekf-gps", noise=Bmi160Noise.none(), transmit=True)
    r = Run([], node=node).run(16.0)
    assert all(v == 1 for _, v in r.signal("IMU_Angles", "AngleValid"))
    assert not any(v for _, v in r.signal("IMU_Health", "GyroStuck"))
    assert node.restarts_after_fault == 0


def test_spikes_and_bias_steps_reach_the_filter() -> None:
    """One cycle of 500 deg/s of roll rate turns the roll by 5 deg; a gyro bias step of 2 deg/s makes the angles
    drift until the EKF's bias states take it up (the figures of bench/bench_faults.py)."""
    base = Run([]).run(25.0)
    spike = Run([Fault("gyro-spike", 20.0, 0.0, "x", 500.0)]).run(25.0)
    b, s = (np.array([v for _, v in x.signal("IMU_Angles", "Roll", 19.0)]) for x in (base, spike))
    assert abs(float(np.max(np.abs(s - b))) - 5.0) < 1.0
    bias = Run([Fault("gyro-bias", 20.0, 5.0, "x", 2.0)]).run(25.0)
    g0 = np.array([v for _, v in base.signal("IMU_Gyro", "GyroX", 20.5, 25.0)])
    g1 = np.array([v for _, v in bias.signal("IMU_Gyro", "GyroX", 20.5, 25.0)])
    assert abs(float(np.median(g1 - g0)) - 2.0) < 0.15


def test_a_temperature_step_reaches_the_die_and_its_reading() -> None:
    base = Run([]).run(12.0)
    hot = Run([Fault("temp-step", 10.0, 1.0, value=10.0)]).run(12.0)
    t0 = np.array([v for _, v in base.signal("IMU_Gyro", "Temperature", 10.1, 10.9)])
    t1 = np.array([v for _, v in hot.signal("IMU_Gyro", "Temperature", 10.1, 10.9)])
    assert abs(float(np.median(t1 - t0)) - 10.0) < 0.2
    after = np.array([v for _, v in hot.signal("IMU_Gyro", "Temperature", 11.1, 12.0)])
    assert abs(float(np.median(after - np.array([v for _, v in base.signal("IMU_Gyro", "Temperature", 11.1,
                                                                             12.0)])))) < 0.2


def test_a_clock_stall_is_a_host_stall_not_a_firmware_overrun() -> None:
    """80 ms of the host not running the firmware: that cycle overruns, counted as a host stall (SIM_HostStatus),
    not in OverrunCount; no burst of cycles after it; the cycle after runs at the next tick of the grid."""
    r = Run([Fault("clock-stall", 5.0, 0.0, value=80.0)], filter_name="cf", scenario="static").run(7.0)
    st = r.node.scheduler.stats
    assert st.host_stalls == 1 and st.overruns == 0
    assert r.signal("SIM_HostStatus", "HostStallMax", 5.2)[-1][1] == pytest.approx(80.0, abs=0.2)
    assert st.max_period_ns == pytest.approx(80e6, abs=1e6)  # the stalled cycle, then the next starts at once
    ts = [t for t, n, _ in r.frames if n == "IMU_Accel" and 4.5 <= t < 6.0]
    gaps = np.diff(ts)
    # the stalled cycle, the one its pending tick starts at once, then the grid again: no burst to catch up
    assert np.sum(gaps > 0.05) == 1 and np.sum(gaps < 0.009) == 1


def test_tx_fail_loses_frames_counts_them_and_frames_resume() -> None:
    r = Run([Fault("tx-fail", 5.0, 1.0)], filter_name="cf", scenario="static").run(8.0)
    assert not [t for t, n, _ in r.frames if 5.0 <= t < 6.0]  # nothing reached the bus
    counts = [v for _, v in r.signal("IMU_Health", "TxFailCount", 6.0)]
    assert counts and counts[0] == r.node.send_errors > 300
    assert r.signal("IMU_Status", "ErrSendFailed", 6.0, 6.15)[0][1] == 1
    assert r.signal("IMU_Status", "ErrSendFailed", 7.1)[-1][1] == 0
    assert len([1 for t, n, _ in r.frames if n == "IMU_Accel" and 6.0 <= t < 8.0]) == 200


def test_rx_loss_drops_received_frames_and_sim_fault_over_the_bus() -> None:
    """SIM_Fault injects rx-loss over the bus (as a PIL test does): the 0x0E5 requests after it get no answer
    until it ends; the status says the fault is active and counts the frames dropped; a clear ends it."""
    channel = "faults-rx"
    node_bus = can.Bus(interface="virtual", channel=channel)
    tool = can.Bus(interface="virtual", channel=channel)
    clock = VirtualClock()
    node = Node(clock, port=node_bus, noise=Bmi160Noise.none())
    try:
        from vimu.firmware_sim.protocol import COMMANDS, filler_values

        code = COMMANDS["Identify"]
        identify = F.encode("IMU_Config", {"Command": code, "Response": 0, "Write": 0, "ErrorCode": 0,
                                           **filler_values(code)}, scaling=False)

        def answers() -> int:
            return sum(1 for m in drain(tool) if m.arbitration_id == 0x0E5 and m.data[1] & 1)

        node.run(cycles=5)
        tool.send(F.encode("SIM_Fault", {"FaultKind": KINDS["rx-loss"][0], "FaultTarget": 0, "FaultAction": 0,
                                         "FaultDuration": 60.0, "FaultValue": math.nan}, clamp=False))
        node.run(cycles=3)
        answers()
        for _ in range(5):
            tool.send(identify)
            node.run(cycles=2)
        assert answers() == 0 and node.faults.counters.rx_dropped == 5
        assert node.faults.active_mask == 1 << (KINDS["rx-loss"][0] - 1)
        node.faults.clear()  # as a SIM_Fault clear would, which the fault itself would drop
        tool.send(identify)
        node.run(cycles=2)
        assert answers() == 1
        tool.send(can.Message(arbitration_id=0x7FD, data=bytes([99, 0, 0, 0, 0, 0, 0, 0]), is_extended_id=False))
        tool.send(can.Message(arbitration_id=0x7FD, data=bytes([1]), is_extended_id=False))
        errors = node.rx_errors
        node.run(cycles=2)
        assert node.rx_errors == errors + 2 and not node.faults.active  # bad SIM_Fault frames: counted, ignored
    finally:
        tool.shutdown()
        node_bus.shutdown()


def test_faults_leave_the_stored_configuration_alone(tmp_path: Path) -> None:
    """Every kind at once for a second, the node saved before: the store loads as it was."""
    store = NvStore(tmp_path / "nv.json")
    clock = VirtualClock()
    node = Node(clock, store=store, noise=Bmi160Noise.none(), sink=lambda m: None)
    node.config.set("rate", 50)
    node.apply_config()
    node.settings.save()
    before = store.path.read_bytes()
    for kind in KINDS:
        node.faults.add(Fault(kind, 1.0, 1.0 if kind not in ("clock-stall",) else 0.0))
    node.run(duration_s=3.0)
    assert store.path.read_bytes() == before and store.load().config.raw["OutputRate"] == 50
    assert node.faults.counters.started == len(KINDS) and not node.faults.active


def test_a_sim_fault_value_of_nan_or_0_is_the_kinds_default_but_a_sensor_stuck_at_0() -> None:
    from vimu.firmware_sim.faults import from_frame

    def frame(kind: str, value: float, target: int = 0) -> dict[str, Any]:
        return {"FaultKind": KINDS[kind][0], "FaultTarget": target, "FaultAction": 0, "FaultDuration": 250,
                "FaultValue": value}

    stall = from_frame(frame("clock-stall", 0.0), 3.0)
    assert stall is not None and stall.value == KINDS["clock-stall"][3] and stall.start_s == 3.0
    assert stall.duration_s == pytest.approx(2.5)
    degraded = from_frame(frame("gps-degraded", math.nan), 0.0)
    assert degraded is not None and degraded.value == KINDS["gps-degraded"][3]
    stuck = from_frame(frame("gyro-stuck", 0.0, 3), 0.0)
    assert stuck is not None and stuck.value == 0.0 and stuck.target == "z"
    held = from_frame(frame("gyro-stuck", math.nan), 0.0)
    assert held is not None and held.value is None  # stuck at its reading when the fault began
    assert from_frame({**frame("tx-fail", 0.0), "FaultAction": 1}, 0.0) is None
    with pytest.raises(ConfigError, match="unknown fault kind"):
        from_frame({**frame("tx-fail", 0.0), "FaultKind": 99}, 0.0)
    with pytest.raises(ConfigError, match="target"):
        from_frame(frame("read-error", 0.0, 1), 0.0)
    assert from_frame(frame("tx-fail", 0.0), 0.0).value is None  # type: ignore[union-attr]
