"""The read task's checks in PIL (issue 21, section 1): a gyro stuck, at full scale or unreadable in the host's
readings is flagged as the chips' would be (PilValid and AngleValid 0, the IMU_Health flag), by the node and by the
session's reference model alike, and the filter starts afresh once the rates are right again; a clean session, from
a noisy or an ideal host, never flags. Sessions against an in-process node on python-can's virtual bus (a listener
beside them keeps every frame), and the node offline fed a host's steps."""
from __future__ import annotations

import uuid
from dataclasses import dataclass
from pathlib import Path
from collections.abc import Callable, Iterator
from typing import Any

import can
import numpy as np
import pytest

from vimu.firmware_sim import scenarios
from vimu.firmware_sim.bus import BusChoice, open_bus
from vimu.firmware_sim.faults import KINDS, TARGETS, Fault
from vimu.firmware_sim.frames import Frames
from vimu.firmware_sim.node import STUCK_S, Node
from vimu.firmware_sim.sensors.bmi160 import Bmi160Noise
from vimu.firmware_sim.sensors.pil import MODES
from vimu.hil.pil import HostSensors, PilResult, PilSession
from vimu.tools.pytest_plugin import NodeHandle
from nodeutil import Harness, drain

F = Frames()
SENSOR_FLAGS = ("AccelStuck", "GyroStuck", "AccelSaturated", "GyroSaturated", "ErrSensorRead")
#: the flag of IMU_Health that says which check fired
FLAG = {"gyro-saturation": "GyroSaturated", "gyro-stuck": "GyroStuck", "read-error": "ErrSensorRead"}
RATE_HZ = 100


# --- the node's frames, cycle by cycle -----------------------------------------------------------------------------
@dataclass
class Cycle:
    """One PIL cycle as the node's frames tell it: the step echoed, its PIL_State flags, its IMU_Angles' AngleValid
    (sent before its PIL_State) and, if the 10 Hz status came in it, its IMU_Health (sent after)."""

    echo: int
    valid: int
    saturated: int
    angle_valid: int | None
    health: dict[str, Any] | None = None


def cycles(frames: list[can.Message]) -> list[Cycle]:
    """The PIL cycles in the order the node sent their frames (a listener's, or a sink's)."""
    names = {F.frame_id(n): n for n in ("IMU_Angles", "PIL_State", "IMU_Health")}
    out: list[Cycle] = []
    angle_valid = None
    for m in frames:
        name = names.get(m.arbitration_id)
        if name is None:
            continue
        s = F.decode(m, decode_choices=False).signals  # type: ignore[union-attr]
        if name == "IMU_Angles":
            angle_valid = int(s["AngleValid"])
        elif name == "PIL_State":
            out.append(Cycle(int(s["PilStepEcho"]), int(s["PilValid"]), int(s["PilInputSaturated"]), angle_valid))
            angle_valid = None
        elif out:
            out[-1].health = dict(s)
    return out


def healths(cs: list[Cycle], first: int, last: int) -> list[dict[str, Any]]:
    """The IMU_Health frames of the cycles that ran steps ``first`` to ``last``."""
    return [c.health for c in cs if c.health is not None and first <= c.echo <= last]


# --- the session against an in-process node -------------------------------------------------------------------
class CheckedSession(PilSession):
    """A PIL session that also keeps what its reference model said at each step: its angles valid, its readings
    saturated, its IMU_Health sensor flags."""

    ref_steps: dict[int, tuple[int, int, dict[str, int]]]
    ref: Node

    def reference(self) -> Node:
        ref = super().reference()
        self.ref, self.ref_steps = ref, {}
        run = ref.lockstep

        def lockstep(msg: can.Message) -> bool:
            ran = run(msg)
            if ran:
                health = ref.health(ref.clock.now_ns())
                self.ref_steps[ref._pil_last_counter or 0] = (int(ref.attitude.valid), int(ref.saturated),
                                                              {k: health[k] for k in SENSOR_FLAGS})
            return ran

        ref.lockstep = lockstep  # type: ignore[method-assign]
        return ref


@dataclass
class Bench:
    node: NodeHandle
    bus: can.BusABC
    tap: can.BusABC

    def run(self, pacing: str, steps: int, faults: tuple[Fault, ...] = (), **kw: Any
            ) -> tuple[CheckedSession, PilResult, list[Cycle]]:
        drain(self.tap)
        session = CheckedSession(self.bus, scenarios.make("ride"), "ekf-gps", pacing, faults=list(faults), **kw)
        result = session.run(steps=steps)
        return session, result, cycles(drain(self.tap))


@pytest.fixture
def bench(tmp_path: Path) -> Iterator[Bench]:
    choice = BusChoice("virtual", f"pil-checks-{uuid.uuid4().hex[:8]}", {}, "test")
    node = NodeHandle(choice, tmp_path, None, None, [])
    bus, tap = open_bus(choice), open_bus(choice)
    try:
        yield Bench(node, bus, tap)
    finally:
        tap.shutdown()
        bus.shutdown()
        node.stop()


def _last_step(end: int) -> int:
    """The last step a fault ending at step ``end`` acts on: a lockstep cycle runs at the end of its step's dt
    (step k at (k + 1) dt), so the cycle of step ``end - 1`` is at the fault's end already."""
    return end - 2


def _detect_steps(kind: str) -> int:
    """Steps from a fault's first to the first the node flags: at once at full scale, STUCK_S for a stuck gyro."""
    return int(round(STUCK_S * RATE_HZ)) if kind == "gyro-stuck" else 0


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["gyro-saturation", "gyro-stuck"])
def test_lockstep_flags_wrong_rates_in_step_with_the_reference_and_recovers(bench: Bench, kind: str) -> None:
    start, end = 300, 500  # the fault from 3 s for 2 s (a straight at constant speed on the ride)
    session, r, cs = bench.run("lockstep", 700, (Fault(kind, start / RATE_HZ, (end - start) / RATE_HZ),))
    assert r.answered == 700 and [c.echo for c in cs] == list(range(700))
    node = bench.node.node
    first_bad = start + _detect_steps(kind)
    bad = [c.echo for c in cs if not c.valid]
    assert bad == list(range(first_bad, _last_step(end) + 1))  # from detection to the fault's last step
    assert all(c.angle_valid == c.valid for c in cs)  # IMU_Angles.AngleValid says the same
    # the model in the loop flags the very same steps, and sees the same saturated readings
    assert [session.ref_steps[c.echo][:2] for c in cs] == [(c.valid, c.saturated) for c in cs]
    saturated = list(range(start, _last_step(end) + 1)) if kind == "gyro-saturation" else []
    assert [c.echo for c in cs if c.saturated] == saturated
    during = healths(cs, first_bad, _last_step(end))
    assert during and all(h[FLAG[kind]] for h in during)  # IMU_Health says which check fired
    stuck_or_failed = ("AccelStuck", "GyroStuck", "ErrSensorRead")  # (saturated: since the last status frame)
    for c in cs:
        if c.health is not None:
            assert {k: c.health[k] for k in stuck_or_failed} == {k: session.ref_steps[c.echo][2][k]
                                                                  for k in stuck_or_failed}
    assert not any(h[k] for h in healths(cs, 0, start - 1) for k in SENSOR_FLAGS)
    # recovery: the filter started afresh (node and model), its angles valid at once and on the truth
    assert node.restarts_after_fault == session.ref.restarts_after_fault == 1
    after = np.arange(end + 50, 700)
    assert np.max(np.abs(r.node[after, 0] - r.truth[after, 0])) < 2.0
    np.testing.assert_array_equal(r.node, r.ref.astype(np.float32).astype(float))


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["gyro-saturation", "gyro-stuck"])
def test_realtime_flags_wrong_rates_as_the_reference_does_and_recovers(bench: Bench, kind: str) -> None:
    """On the node's own tick the fault starts when its SIM_Fault arrives (the cycle after, on the next step);
    the states echo the steps used, so the node's invalid steps are the model's within the pacing's jitter."""
    start, end = 200, 350
    session, r, cs = bench.run("realtime", 500, (Fault(kind, start / RATE_HZ, (end - start) / RATE_HZ),))
    assert r.answered >= 450
    ref_bad = [k for k, (valid, _sat, _h) in sorted(session.ref_steps.items()) if not valid]
    first_bad = start + _detect_steps(kind)
    assert ref_bad == list(range(first_bad, _last_step(end) + 1))
    margin = 4  # steps: the fault starts and ends on the node's clock, the steps arrive with the host's jitter
    inside = [c for c in cs if first_bad + margin <= c.echo < end - margin]
    outside = [c for c in cs if c.echo < start - margin or c.echo >= end + margin]
    assert inside and not any(c.valid or c.angle_valid for c in inside)
    assert outside and all(c.valid and c.angle_valid for c in outside)
    during = healths(cs, first_bad + margin, end - margin)
    assert during and all(h[FLAG[kind]] for h in during)
    assert not any(h[k] for h in healths(cs, 0, start - margin) for k in SENSOR_FLAGS)
    assert bench.node.node.restarts_after_fault == session.ref.restarts_after_fault == 1


@pytest.mark.slow
@pytest.mark.parametrize("noise", ["noisy", "ideal"])
def test_a_clean_lockstep_session_never_flags(bench: Bench, noise: str) -> None:
    """15 s of the ride, its first braking and corner among them: an ideal host's gyro reads exactly 0 deg/s on
    the straight while the accelerometer changes (braking), which is no stuck gyro."""
    kw = {"noise": Bmi160Noise.none()} if noise == "ideal" else {}
    session, r, cs = bench.run("lockstep", 1500, **kw)
    assert r.answered == 1500 and all(c.valid and c.angle_valid for c in cs)
    flags = SENSOR_FLAGS if noise == "noisy" else tuple(k for k in SENSOR_FLAGS if k != "AccelStuck")
    hs = [c.health for c in cs if c.health is not None]
    assert hs and not any(h[k] for h in hs for k in flags)
    assert all(v[0] for v in session.ref_steps.values())
    assert bench.node.node.restarts_after_fault == session.ref.restarts_after_fault == 0


@pytest.mark.slow
def test_a_clean_realtime_session_never_flags(bench: Bench) -> None:
    _session, r, cs = bench.run("realtime", 300)
    assert r.answered >= 270 and cs and all(c.valid and c.angle_valid for c in cs)
    hs = [c.health for c in cs if c.health is not None]
    assert hs and not any(h[k] for h in hs for k in SENSOR_FLAGS)


# --- the node offline, fed a host's steps ------------------------------------------------------------------------
class Offline:
    """A node in pil-lockstep fed the steps of a host on the ride, its clock at half the steps' pace (a session
    twice as fast as real time: the checks must run on the steps' time, not the node's)."""

    def __init__(self) -> None:
        self.h = Harness()
        node = self.h.node
        node.config.raw["Mode"] = MODES["pil-lockstep"]
        node.config.raw["FilterType"] = 1  # ekf-gps
        node.apply_config()
        self.host = HostSensors(scenarios.make("ride"), node.config)
        self.k = 0

    def steps(self, n: int, edit: Callable[[list[can.Message]], list[can.Message]] | None = None) -> None:
        for _ in range(n):
            frames, _ = self.host.step(self.k)
            for m in edit(frames) if edit is not None else frames:
                self.h.node.receive(m, self.h.clock.now_ns())
            self.h.clock.advance_ns(5_000_000)
            self.k += 1

    def cycles(self) -> list[Cycle]:
        return cycles(self.h.sent)


def _gyro(value: int) -> Callable[[list[can.Message]], list[can.Message]]:
    """A step's frames with the gyro's registers replaced by ``value`` on every axis (the range kept)."""
    def edit(frames: list[can.Message]) -> list[can.Message]:
        out = []
        for m in frames:
            d = F.decode(m, decode_choices=False)
            if d is not None and d.name == "PIL_Gyro":
                m = F.encode("PIL_Gyro", {**d.signals, "PilGyroX": value, "PilGyroY": value, "PilGyroZ": value})
            out.append(m)
        return out
    return edit


def test_an_unreadable_pil_gyro_is_a_failed_read_and_then_wrong_rates() -> None:
    """A register of -32768 is no sample: the last one is used, the read counts as failed (SensorReadErrors,
    ErrSensorRead), and failing for STUCK_S the angles are not valid; valid samples again: a fresh start."""
    o = Offline()
    o.steps(100)
    o.steps(50, _gyro(-32768))
    o.steps(100)
    node = o.h.node
    assert node.sensor_read_errors == 50 and node.pil.counters.rejected == 50
    cs = o.cycles()
    assert [c.echo for c in cs if not c.valid] == list(range(100 + int(round(STUCK_S * RATE_HZ)), 150))
    during = healths(cs, 100, 149)
    assert during and all(h["ErrSensorRead"] for h in during)
    assert healths(cs, 150, 249)[-1]["SensorReadErrors"] == 50
    assert node.restarts_after_fault == 1 and cs[-1].valid


def test_pil_gyro_registers_at_full_scale_are_saturated_rates() -> None:
    """The host's gyro beyond its range (+32767: out of range, clipped): flagged saturated, the angles not valid
    from that step on, a fresh start after."""
    o = Offline()
    o.steps(100)
    o.steps(30, _gyro(32767))
    o.steps(70)
    cs = o.cycles()
    assert [c.echo for c in cs if not c.valid] == [c.echo for c in cs if c.saturated] == list(range(100, 130))
    assert all(h["GyroSaturated"] for h in healths(cs, 100, 129))
    assert o.h.node.restarts_after_fault == 1


def _sim_fault(kind: str, duration_s: float, target: str = "all") -> can.Message:
    return F.encode("SIM_Fault", {"FaultKind": KINDS[kind][0], "FaultTarget": TARGETS[target], "FaultAction": 0,
                                  "FaultDuration": duration_s, "FaultValue": float("nan")}, clamp=False)


def test_a_read_error_fault_in_pil_fails_the_reads_on_the_steps_time() -> None:
    o = Offline()
    o.steps(100)
    o.h.node.receive(_sim_fault("read-error", 0.5, "imu"), o.h.clock.now_ns())
    o.steps(250)
    cs = o.cycles()
    last = _last_step(150)
    assert o.h.node.sensor_read_errors == last - 100 + 1
    assert [c.echo for c in cs if not c.valid] == list(range(100 + int(round(STUCK_S * RATE_HZ)), last + 1))
    assert o.h.node.restarts_after_fault == 1
    # ErrSensorRead holds for 1 s of the steps' time after the last failed read (the node's clock ran half as far)
    assert all(h["ErrSensorRead"] for h in healths(cs, 100, last + 99))
    after = healths(cs, last + 101, 349)
    assert after and not any(h["ErrSensorRead"] for h in after)


def test_gps_lost_in_lockstep_on_the_steps_time() -> None:
    """No fix for 0.5 s of the steps' time is GpsLost, whatever the node's own clock did meanwhile."""
    o = Offline()
    o.steps(100)  # the host's fixes come on every tenth step: the last one before the outage is step 90
    o.h.node.receive(_sim_fault("gps-outage", 2.0), o.h.clock.now_ns())
    o.steps(200)
    cs = o.cycles()
    assert not any(h["GpsLost"] for h in healths(cs, 0, 90 + 45))  # within 0.5 s of the last fix
    during = healths(cs, 90 + 55, _last_step(300))
    assert during and all(h["GpsLost"] for h in during)
