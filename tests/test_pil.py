"""Processor in the loop: the node on PIL frames (lockstep and real time), its answer to bad PIL input, and the host
session against the in-process reference."""
from __future__ import annotations

import subprocess
import uuid
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from vimu.firmware_sim import scenarios
from vimu.firmware_sim.config import Config
from vimu.firmware_sim.frames import Frames
from vimu.firmware_sim.sensors.bmi160 import Bmi160Noise
from vimu.firmware_sim.sensors.pil import FALLBACK, LOCKSTEP, MODES, NORMAL, VALID
from vimu.firmware_sim.store import NvStore
from vimu.hil.pil import HostSensors, PhaseLock, PilError, PilSession, realtime_states
from vimu.hil.pilresult import PilResult
from nodeutil import Harness

FRAMES = Frames()


# --- the node, offline: frames in, one cycle per step -------------------------------------------------------------
def pil_node(mode: str = "pil-lockstep", **kw: Any) -> Harness:
    h = Harness(**kw)
    h.node.config.raw["Mode"] = MODES[mode]
    h.node.config.raw["FilterType"] = 1  # ekf-gps
    h.node.apply_config()
    return h


def host_for(h: Harness, scenario: str = "sine", seed: int = 0) -> HostSensors:
    return HostSensors(scenarios.make(scenario, seed=seed), h.node.config, seed=seed, noise=Bmi160Noise.none())


def feed(h: Harness, frames: list[can.Message]) -> None:
    for m in frames:
        h.node.receive(m, h.clock.now_ns())


def states(h: Harness) -> list[dict[str, Any]]:
    out = []
    for m in h.sent:
        d = FRAMES.decode(m, decode_choices=False) if m.arbitration_id >= 0x7F0 else None
        if d is not None and d.name == "PIL_State":
            out.append(d.signals)
    return out


def test_one_cycle_per_step_with_the_steps_dt() -> None:
    h = pil_node()
    host = host_for(h)
    frames, _ = host.step(0)
    feed(h, frames[:-1])  # inputs without their step: no cycle
    assert h.node.scheduler.stats.cycles == 0 and not states(h)
    feed(h, frames[-1:])
    assert h.node.scheduler.stats.cycles == 1
    for k in range(1, 50):
        feed(h, host.step(k)[0])
    assert h.node.scheduler.stats.cycles == 50 and h.node.pil_time_ns == 50 * 10_000_000
    st = states(h)
    assert [s["PilStepEcho"] for s in st] == list(range(50))
    assert all(s["PilInputsFresh"] & 3 == 3 and s["PilInputStale"] == 0 for s in st)
    assert any(s["PilInputsFresh"] & 8 for s in st)  # the GPS on its 10 Hz steps
    assert h.node.sample is not None and h.node.sample.t == pytest.approx(0.5)
    assert h.node.pil.counters.lost == h.node.pil.counters.repeated == h.node.pil.counters.rejected == 0


def test_the_readings_are_the_registers_the_host_sent() -> None:
    h = pil_node()
    host = host_for(h, "ride")
    frames, _ = host.step(0)
    feed(h, frames)
    accel = FRAMES.decode(frames[0]).signals
    s = h.node.sample
    assert s is not None
    np.testing.assert_array_equal(s.accel_g, np.array([accel["PilAccelX"], accel["PilAccelY"], accel["PilAccelZ"]])
                                  / 4096.0)  # 8 g range: 4096 LSB/g, the driver's conversion


def test_step_counter_jumps_and_repeats() -> None:
    h = pil_node()
    host = host_for(h)
    for k in (0, 1, 2):
        feed(h, host.step(k)[0])
    feed(h, host.step(2)[0][-1:])  # the same step again: not run twice, its answer sent again
    assert h.node.pil.counters.repeated == 1 and h.node.scheduler.stats.cycles == 3
    assert [s["PilStepEcho"] for s in states(h)] == [0, 1, 2, 2]
    feed(h, host.step(6)[0])  # 3, 4, 5 never came
    assert h.node.pil.counters.lost == 3 and states(h)[-1]["PilStepLost"] == 1
    feed(h, host.step(7)[0])
    assert states(h)[-1]["PilStepLost"] == 0 and h.node.scheduler.stats.cycles == 5


def test_bad_pil_input_is_counted_and_never_stops_the_node() -> None:
    h = pil_node()
    host = host_for(h)
    feed(h, host.step(0)[0])
    c = h.node.pil.counters
    accel_id = FRAMES.frame_id("PIL_Accel")
    frames, _ = host.step(1)
    bad = [can.Message(arbitration_id=accel_id, data=b"\x01\x02\x03", is_extended_id=False),  # wrong DLC
           FRAMES.encode("PIL_Accel", {"PilAccelX": -32768, "PilAccelY": 0, "PilAccelZ": -4096,  # no valid sample
                                       "PilAccelRange": 8, "PilAccelStep": 1}),
           FRAMES.encode("PIL_Accel", {"PilAccelX": 0, "PilAccelY": 0, "PilAccelZ": -2048,  # at another range
                                       "PilAccelRange": 16, "PilAccelStep": 1}),
           can.Message(arbitration_id=FRAMES.frame_id("PIL_Step"), data=b"\x02", is_extended_id=False)]
    feed(h, bad)
    assert c.rejected == 4 and h.node.scheduler.stats.cycles == 1
    feed(h, frames[1:])  # the step without its accelerometer: run with the last one, flagged stale and late
    st = states(h)[-1]
    assert st["PilStepEcho"] == 1 and st["PilInputStale"] == 1 and st["PilInputsFresh"] & 1 == 0
    assert c.late == 1 and h.node.scheduler.stats.cycles == 2
    # a saturated sample is used and flagged
    sat = FRAMES.encode("PIL_Gyro", {"PilGyroX": 32767, "PilGyroY": 0, "PilGyroZ": 0, "PilGyroRange": 1,
                                     "PilGyroStep": 2})
    frames, _ = host.step(2)
    feed(h, [frames[0], sat, *frames[2:]])
    assert states(h)[-1]["PilInputSaturated"] == 1
    assert h.node.sample is not None and h.node.sample.gyro_dps[0] == pytest.approx(32767 / 131.2)
    # the status frame counts them; the node went on
    h.sent.clear()
    h.clock.advance_ns(200_000_000)
    feed(h, host.step(3)[0])
    status = [FRAMES.decode(m) for m in h.sent if m.arbitration_id == FRAMES.frame_id("PIL_Status")]
    assert status and status[-1].signals["PilFramesRejected"] == 4 and status[-1].signals["PilInputsLate"] == 1
    imu_status = [FRAMES.decode(m) for m in h.sent if m.arbitration_id == 0x103]
    assert imu_status[-1].signals["Mode"] == "pil-lockstep"


def test_gps_without_a_fix_and_invalid_gps() -> None:
    h = pil_node()
    host = host_for(h)
    feed(h, host.step(0)[0])  # step 0 carries a fix
    no_fix = FRAMES.encode("PIL_Gps", {"PilVelN": 0.0, "PilVelE": 0.0, "PilVelD": 0.0, "PilGpsValid": 0,
                                       "PilGpsStep": 10})
    frames, _ = host.step(10)
    frames = [m for m in frames if m.arbitration_id != FRAMES.frame_id("PIL_Gps")]
    for k in range(1, 10):
        feed(h, host.step(k)[0])
    feed(h, [no_fix, *frames])
    assert states(h)[-1]["PilInputsFresh"] & 8 == 0 and h.node.pil.counters.rejected == 0
    invalid = FRAMES.encode("PIL_Gps", {"PilVelN": -327.68, "PilVelE": 0.0, "PilVelD": 0.0, "PilGpsValid": 1,
                                        "PilGpsStep": 11})
    feed(h, [invalid])
    assert h.node.pil.counters.rejected == 1


def test_pil_frames_in_normal_mode_are_ignored_and_counted() -> None:
    h = Harness()
    host = HostSensors(scenarios.make("sine"), h.node.config, noise=Bmi160Noise.none())
    sent = [m for k in range(3) for m in host.step(k)[0]]
    for m in sent:
        h.node.inject(m)
    h.cycles(15)
    c = h.node.pil.counters
    assert c.ignored == len(sent) >= 9
    assert c.steps == 0 and not states(h) and h.node.mode == NORMAL
    status = [FRAMES.decode(m) for m in h.sent if m.arbitration_id == FRAMES.frame_id("PIL_Status")]
    assert status and status[-1].signals["PilFramesRejected"] == c.ignored  # visible in vimu monitor


def test_the_mode_is_not_saved_and_a_reset_returns_to_normal(tmp_path: Path) -> None:
    h = Harness(store=NvStore(tmp_path / "ee.json"))
    h.unlock()
    assert h.request("Mode", write=True, Mode=1)["error"] == "Ack" and h.node.mode == LOCKSTEP
    assert h.request("AccelRange", write=True, AccelRange=4)["error"] == "Ack"
    assert h.request("Save")["error"] == "Ack"
    saved = NvStore(tmp_path / "ee.json").load().config
    assert saved.raw["Mode"] == 0 and saved.raw["AccelRange"] == 4
    assert h.request("Reset")["error"] == "Ack"  # answered between steps, the reboot at once
    assert h.node.mode == NORMAL and h.node.config.raw["AccelRange"] == 4
    assert h.request("Mode", write=True, Mode=3)["error"] != "Ack"


def test_realtime_uses_the_newest_inputs_on_its_own_tick() -> None:
    h = pil_node("pil-realtime")
    host = host_for(h)
    h.cycles(3)  # no step yet: the filter waits (not late: the stream has not begun), no PIL state sent
    assert h.node.pil.counters.late == 0 and not states(h) and h.node.sample is None
    feed(h, host.step(0)[0])
    feed(h, host.step(1)[0])  # two steps before the next tick: the first is superseded
    h.cycles(1)
    assert h.node.pil.counters.skipped == 1 and states(h)[-1]["PilStepEcho"] == 1
    h.cycles(1)  # no new step: late, the same readings again
    assert h.node.pil.counters.late == 1 and states(h)[-1]["PilInputStale"] == 1


# --- the session, against a node in another process (the plugin's fixtures: udp_multicast, a group of its own) ---
@pytest.mark.slow
@pytest.mark.crossprocess
@pytest.mark.parametrize("filt,scenario", [("ekf-gps", "sine"), ("ekf-gps-mag", "ride"), ("cf", "stepper")])
def test_lockstep_node_is_the_reference_to_the_last_float32_bit(filt: str, scenario: str, vimu_pil: Any,
                                                                  vimu_client: Any) -> None:
    r = vimu_pil(scenario=scenario, filter=filt, seed=2).run(steps=800)
    assert vimu_client.get("mode") == 0  # the session leaves the node as it found it
    assert r.sent == r.answered == 800 and r.lost == 0 and r.late == 0
    # the only difference: the state frames carry float32 (the reference is the same code on the same frames)
    np.testing.assert_array_equal(r.node, r.ref.astype(np.float32).astype(float))
    dev = r.deviation()
    assert 0 < max(v["max"] for v in dev.values()) < 1e-5
    r.assert_deviation()  # within the float32 bound
    acc = r.accuracy()
    assert acc is not None and acc["roll"]["rms"] < (1.0 if filt != "cf" else 2.0)
    r.assert_accuracy(rms_deg=1.0 if filt != "cf" else 2.0, angles=["roll"])
    assert np.all(np.isfinite(r.filter_ms)) and np.median(r.filter_ms) > 0
    # per step the node's flags, the same as the reference's: valid, the EKF's backup (ekf-backup: ahrs) at first
    np.testing.assert_array_equal(r.flags, r.ref_flags)
    assert r.valid.all() and not r.stale.any() and not r.saturated.any() and not r.step_lost.any()
    if filt == "cf":
        assert not r.fallback.any() and set(r.active) == {"cf"}
    else:
        assert r.fallback[0] and not r.fallback[-1] and r.active[0] == r.backup == "ahrs" and r.active[-1] == filt


@pytest.mark.slow
@pytest.mark.crossprocess
@pytest.mark.vimu_node(args=["--mcu", "stm32g4"])
def test_lockstep_on_an_emulated_mcu_is_the_reference_to_the_last_float32_bit(vimu_pil: Any) -> None:
    """The STM32G4's float32 arithmetic on the node and in the reference (which leaves the emulated task times out:
    they are the node's figure, in PIL_Filter)."""
    session = vimu_pil(scenario="ride", filter="ekf-gps", seed=1)
    r = session.run(steps=600)
    assert session.node_mcu == session.mcu == "stm32g4"
    assert r.sent == r.answered == 600 and r.lost == 0
    np.testing.assert_array_equal(r.node, r.ref.astype(np.float32).astype(float))
    assert 0 < max(v["max"] for v in r.deviation().values()) < 1e-5


@pytest.mark.slow
@pytest.mark.crossprocess
def test_faults_in_a_lockstep_session_reach_the_node_and_the_reference_alike(vimu_pil: Any) -> None:
    """``vimu pil --fault``: each fault goes to the node as a SIM_Fault frame before the step of its start, and to the
    reference model the same way: both apply it from the same step (the node's answer stays the model's to the last
    float32 bit), and it changes the run."""
    from vimu.firmware_sim.faults import Fault

    faults = [Fault("gyro-stuck", 2.0, 1.0, "x", 40.0), Fault("gps-outage", 3.0, 2.0)]
    free = vimu_pil(scenario="ride", filter="ekf-gps").run(steps=600)
    r = vimu_pil(scenario="ride", filter="ekf-gps", faults=faults).run(steps=600)
    assert r.sent == r.answered == 600 and r.lost == 0
    np.testing.assert_array_equal(r.node, r.ref.astype(np.float32).astype(float))
    before, during = r.t < 2.0, (r.t > 2.2) & (r.t < 3.0)
    np.testing.assert_array_equal(r.node[before], free.node[before])
    assert np.max(np.abs(r.node[during, 0] - free.node[during, 0])) > 5.0


@pytest.mark.slow
@pytest.mark.crossprocess
def test_lockstep_max_rate_holds_the_steps_back_and_changes_nothing_else(vimu_pil: Any) -> None:
    free = vimu_pil(scenario="sine", filter="ekf-gps").run(steps=300)
    capped = vimu_pil(scenario="sine", filter="ekf-gps", max_rate=400.0).run(steps=300)
    assert capped.answered == capped.sent == 300 and capped.lost == 0
    assert capped.steps_per_s <= 400.0 * 1.05  # never faster than the cap (slower is the host's business)
    np.testing.assert_array_equal(capped.node, free.node)  # the pacing does not change a lockstep result


@pytest.mark.slow
@pytest.mark.crossprocess
@pytest.mark.vimu_pil(pacing="realtime")
def test_realtime_session_counts_late_inputs_and_stays_close(vimu_pil: Any) -> None:
    r = vimu_pil(scenario="sine", filter="ekf-gps").run(3.0)
    assert r.pacing == "realtime" and r.sent == 300 and r.answered >= 270
    # the run's late cycles; the node's own counter also has its cycles after the last step, before normal mode.
    # Most steps arrive in time: a quarter late is a broken pacing, not a busy host (idle 0-5 of 300, 22 at load 12)
    assert r.late <= r.node_status.get("PilInputsLate", r.late) and r.late <= r.sent // 4
    assert r.late == len(r.late_steps) and r.lost == r.sent - r.answered
    # the node runs on its own tick: its dt jitters and a late cycle reuses a reading; close, not equal: within
    # the bound the session derives from its late and lost steps (issue 21: a fixed one failed on a busy host)
    r.assert_deviation()
    assert r.deviation_bound()["roll"] > 0 and r.valid[r.has_answer][-100:].all()


def test_no_node_is_a_clear_error_within_two_seconds() -> None:
    import time

    with can.Bus(interface="virtual", channel=f"pil-none-{uuid.uuid4().hex[:8]}") as bus:
        t0 = time.monotonic()
        with pytest.raises(PilError, match="no node answers"):
            PilSession(bus, scenarios.make("sine"), "cf").run(1.0)
        assert time.monotonic() - t0 < 2.5


@pytest.mark.slow
@pytest.mark.crossprocess
def test_a_node_that_stops_answering_is_an_error_not_a_hang(vimu_node: Any, vimu_bus: can.BusABC,
                                                            vimu_client: Any) -> None:
    import time

    session = PilSession(vimu_bus, scenarios.make("sine"), "cf", timeout=0.5)
    session.start()
    vimu_client.set("mode", "normal")  # the node leaves PIL behind the session's back
    t0 = time.monotonic()
    with pytest.raises(PilError, match="did not answer"):
        session._lockstep(HostSensors(session.source, session.config or Config()), 100, None)
    assert time.monotonic() - t0 < 2.0


def _vimu_pil(choice: Any, *argv: str) -> subprocess.CompletedProcess[str]:
    import os
    import sys

    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    env["PYTHONPATH"] = str(Path(__file__).resolve().parents[1])
    return subprocess.run([sys.executable, "-m", "vimu", "pil", "-i", choice.interface, "-c", str(choice.channel),
                           *argv], capture_output=True, text=True, env=env, timeout=120)


@pytest.mark.slow
@pytest.mark.crossprocess
@pytest.mark.vimu_node()
def test_vimu_pil_against_a_node_in_another_process(vimu_node: Any, vimu_bus_choice: Any, tmp_path: Path) -> None:
    import json

    out = tmp_path / "run"
    r = _vimu_pil(vimu_bus_choice, "--scenario", "sine", "--filter", "ekf-gps", "--duration", "8", "--out", str(out),
                  "--json")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["steps_answered"] == 800 and doc["within_tolerance"] and doc["tolerance_deg"] == 1e-3
    assert doc["deviation_deg"]["roll"]["max"] < 1e-5 and doc["accuracy_deg"]["roll"]["rms"] < 1.0
    assert (out / "pil.png").stat().st_size > 10_000 and json.loads((out / "pil.json").read_text()) == doc
    rows = (out / "pil.csv").read_text().splitlines()
    assert len(rows) == 801 and rows[0].startswith("step,t,roll_node")
    # the same run with a tolerance below what float32 leaves: exit 1, said in words
    r = _vimu_pil(vimu_bus_choice, "--scenario", "sine", "--filter", "ekf-gps", "--duration", "2",
                  "--tolerance", "1e-9")
    assert r.returncode == 1 and "OUTSIDE the tolerance of 1e-09 deg" in r.stdout, r.stdout + r.stderr


@pytest.mark.slow
@pytest.mark.crossprocess
@pytest.mark.vimu_node(filter="ekf-gps")
@pytest.mark.parametrize("sig,name,code", [(2, "Ctrl-C", 130), (15, "SIGTERM", 143)], ids=["SIGINT", "SIGTERM"])
def test_vimu_pil_interrupted_says_so_and_exits_130_or_143(vimu_node: Any, vimu_bus: can.BusABC, vimu_bus_choice: Any,
                                                           vimu_client: Any, sig: int, name: str, code: int) -> None:
    """Issue 20: an interrupted ``vimu pil`` printed nothing and exited 1, its "deviation too large". Now one line
    saying what stopped it, how far it got and that the node is back in normal mode; 128 + the signal. Without
    --filter the session takes the node's own (ekf-gps here)."""
    import os
    import re
    import sys
    import time

    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    env["PYTHONPATH"] = str(Path(__file__).resolve().parents[1])
    proc = subprocess.Popen([sys.executable, "-m", "vimu", "pil", "-i", vimu_bus_choice.interface, "-c",
                             str(vimu_bus_choice.channel), "--scenario", "sine", "--max-rate", "200"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    step_id = Frames().frame_id("PIL_Step")
    steps, end = 0, time.monotonic() + 60
    while steps < 50 and time.monotonic() < end and proc.poll() is None:  # the session is stepping the node
        m = vimu_bus.recv(0.1)
        steps += m is not None and m.arbitration_id == step_id
    assert steps == 50 and proc.poll() is None
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == code, err
    assert out == "" and re.fullmatch(rf"vimu pil: interrupted \({name}\) after \d+ of 6000 steps answered: no "
                                      rf"verdict; the node is back in normal mode", err.strip().splitlines()[-1]), err
    assert vimu_client.get_raw("mode") == NORMAL and vimu_client.get("filter") == 1  # ekf-gps, as it had


@pytest.mark.slow
@pytest.mark.crossprocess
def test_vimu_pil_without_a_node_or_with_bad_input(tmp_path: Path) -> None:
    import time
    from types import SimpleNamespace

    nobody = SimpleNamespace(interface="udp_multicast", channel=f"239.74.{163 + 81}.{uuid.uuid4().int % 250 + 1}")
    t0 = time.monotonic()
    r = _vimu_pil(nobody, "--scenario", "sine", "--filter", "cf")
    assert r.returncode == 3 and "no node answers" in r.stderr and time.monotonic() - t0 < 10.0
    assert r.stderr.strip().splitlines()[-1].startswith("vimu pil: error:")
    for argv in (["--scenario", "sine", "--filter", "cf", "--duration", "-1"],
                 ["--scenario", "sine", "--filter", "nope"],
                 ["--scenario", "sine", "--filter", "cf", "--out", str(tmp_path / "no" / "dir")]):
        r = _vimu_pil(nobody, *argv)
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) <= 2, r.stderr


def test_a_lockstep_step_without_any_reading_is_answered_not_valid() -> None:
    h = pil_node()
    host = host_for(h)
    frames, _ = host.step(0)
    feed(h, frames[2:])  # the first step without accelerometer and gyroscope: no readings at all
    st = states(h)
    assert len(st) == 1 and st[0]["PilStepEcho"] == 0 and st[0]["PilValid"] == 0 and st[0]["PilInputStale"] == 1
    feed(h, host.step(1)[0])
    assert states(h)[-1]["PilInputStale"] == 0 and h.node.pil.counters.late == 1


def test_entering_pil_sends_no_state_before_the_first_step() -> None:
    """The cycle whose CAN task switches the mode ran on the sensors: it must not answer as if it were step 0."""
    h = Harness()
    h.cycles(5)
    h.unlock()
    for mode in ("pil-lockstep", "pil-realtime"):
        h.sent.clear()
        assert h.request("Mode", write=True, Mode=MODES[mode])["error"] == "Ack"
        h.cycles(3)
        assert not states(h), mode
        assert h.request("Mode", write=True, Mode=0)["error"] == "Ack"


# --- real-time bookkeeping on the host ----------------------------------------------------------------------------
def _states(echoes: list[int]) -> list[tuple[int, float, float, float, float, int]]:
    return [(e & 0xFFFF, float(i), 0.0, 0.0, 0.1, i % 4) for i, e in enumerate(echoes)]


def test_realtime_states_count_the_runs_late_cycles_not_the_tail() -> None:
    n = 6
    node, ms = np.full((n, 3), np.nan), np.full(n, np.nan)
    # step 2 came late (cycle 3 ran on step 1 again), step 4 was superseded (cycle 5 took step 5); after the
    # last step the node ticks on: those cycles are not the run's
    flags, cycles = np.zeros(n, np.uint8), []
    answered, late = realtime_states(_states([0, 1, 1, 2, 3, 5, 5, 5, 5]), n, node, ms, flags, cycles)
    assert (answered, late) == (5, 1)
    assert node[1, 0] == 1.0  # the first cycle that used step 1, not the late one
    assert node[2, 0] == 3.0 and np.isnan(node[4, 0]) and node[5, 0] == 5.0
    assert flags.tolist() == [0, 1, 3, 0, 0, 1]  # each step's flags from the cycle its state came from
    assert cycles == [0, 1, 1, 2, 3, 5]  # the run's cycles: not the tail after the last step


def test_realtime_states_unwrap_the_16_bit_echo() -> None:
    n = 70_000
    echoes = list(range(65_530, 65_540)) + [65_539]
    node, ms = np.full((n, 3), np.nan), np.full(n, np.nan)
    answered, late = realtime_states(_states(echoes), n, node, ms)
    assert (answered, late) == (10, 1)
    assert np.isfinite(node[65_539, 0]) and np.isnan(node[3, 0])  # 65,536 + 3 is not step 3


def test_phase_lock_moves_the_sends_half_a_period_from_the_nodes_tick() -> None:
    p = 0.010
    for tick_after_send in (0.0003, 0.0049, 0.0099, 0.0):  # incl. a tick right at the sends (scatters both ends)
        lock = PhaseLock(p)
        offset = 0.0
        rng = np.random.default_rng(1)
        for k in range(400):
            # the node answers tick_after_send after the host's send k, jittered; the host's grid moves by offset
            lock.note((k * p + tick_after_send - offset + rng.normal(0, 0.0003)) % (1000 * p))
            if k % 10 == 9:
                offset += lock.correction()
        lock2 = PhaseLock(p)
        for k in range(20):
            lock2.note(k * p + tick_after_send - offset)
        err = lock2.error()
        assert err is not None and abs(err) < 0.0005, (tick_after_send, err)


# --- the node's session counters ------------------------------------------------------------------------------------
def test_a_node_entering_pil_starts_its_session_counters_at_zero() -> None:
    """Issue 21: after a real-time session every later lockstep session on the same node reported its late inputs
    (the counters carried over). Entering a PIL mode starts them at 0, as on a fresh node."""
    h = pil_node("pil-realtime")
    host = host_for(h)
    feed(h, host.step(0)[0])
    h.cycles(5)  # no new step: late cycles
    h.node.inject(FRAMES.encode("PIL_Accel", {"PilAccelX": -32768, "PilAccelY": 0, "PilAccelZ": 0,
                                              "PilAccelRange": 8, "PilAccelStep": 1}))  # rejected
    h.cycles(1)
    c = h.node.pil.counters
    assert c.late >= 5 and c.rejected == 1
    h.node.config.raw["Mode"] = MODES["normal"]
    h.node.apply_config()
    assert h.node.pil.counters.late >= 5  # normal mode keeps them (vimu run's status line shows the last session)
    h.node.config.raw["Mode"] = MODES["pil-lockstep"]
    h.node.apply_config()
    for k in range(3):
        feed(h, host.step(k)[0])
    c = h.node.pil.counters
    assert (c.late, c.lost, c.repeated, c.rejected, c.ignored, c.steps) == (0, 0, 0, 0, 0, 3)
    h.sent.clear()
    h.clock.advance_ns(200_000_000)
    feed(h, host.step(3)[0])
    status = [FRAMES.decode(m) for m in h.sent if m.arbitration_id == FRAMES.frame_id("PIL_Status")]
    assert status and status[-1].signals["PilInputsLate"] == 0 and status[-1].signals["PilFramesRejected"] == 0


def test_the_offline_reference_reads_its_flags_as_the_node_sends_them() -> None:
    """Node.pil_flags() (how the host reads its reference's flags) is what the node's PIL_State carries, step by
    step: valid, fallback (the EKF's first second), stale (a step without its accelerometer), saturated."""
    from vimu.firmware_sim.sensors.pil import FLAG_BITS, state_bits

    h = pil_node()
    host = host_for(h)
    seen = set()
    for k in range(120):
        frames, _ = host.step(k)
        if k == 50:
            frames = frames[1:]  # no accelerometer: stale
        if k == 60:
            frames[1] = FRAMES.encode("PIL_Gyro", {"PilGyroX": 32767, "PilGyroY": 0, "PilGyroZ": 0,
                                                   "PilGyroRange": 1, "PilGyroStep": k & 0xFF})
        feed(h, frames)
        bits = state_bits(states(h)[-1])
        assert h.node.pil_flags() == bits, k
        seen.add(bits)
    union = 0
    for b in seen:
        union |= b
    assert union == FLAG_BITS["valid"] | FLAG_BITS["fallback"] | FLAG_BITS["stale"] | FLAG_BITS["saturated"]


# --- the result: what a PIL test asserts on (no bus: a result as a session returns it) ----------------------------
def _result(pacing: str = "lockstep", n: int = 1000, **kw: Any) -> PilResult:
    """A sine of 30 deg at 0.5 Hz in roll (94 deg/s at most), the node the reference in float32, the truth the
    reference; valid, fallback the first second."""
    t = (np.arange(n) + 1) * 0.01
    ref = np.stack((30.0 * np.sin(np.pi * t), 5.0 * np.sin(t), 170.0 + 0.0 * t), axis=1)
    flags = np.where(t <= 1.0, VALID | FALLBACK, VALID).astype(np.uint8)
    args: dict[str, Any] = dict(flags=flags, ref_flags=flags.copy(), backup="cf")
    args.update(kw)
    return PilResult("ekf-gps", pacing, t, ref.astype(np.float32).astype(float), ref, ref.copy(), np.full(n, 0.05),
                     n, n, 0, 0, **args)


def test_the_result_carries_the_flags_and_the_active_filter_per_step() -> None:
    r = _result()
    r.node[10] = np.nan  # no answer
    r.flags[10] = 0
    assert r.valid.dtype == bool and r.valid.sum() == 999 and r.ref_valid.all()
    assert r.fallback[:100].sum() == 99 and not r.fallback[100:].any() and not r.stale.any()
    assert r.active[0] == "cf" and r.active[10] == "" and r.active[500] == "ekf-gps"


def test_assert_deviation_in_lockstep_holds_the_node_to_float32(tmp_path: Path) -> None:
    r = _result()
    r.assert_deviation()  # the node is the reference rounded to float32
    b = r.deviation_bound()
    assert 0 < b["roll"] <= 30.0 * 2 ** -23 and b["yaw"] == pytest.approx(170.0 * 2 ** -23)
    r.node[437, 0] += 4 * b["roll"]  # four float32 steps: more than the state frames leave
    with pytest.raises(AssertionError, match=r"^roll deviates [0-9.e-]+ deg from the reference at t=4\.38 s "
                                             r"\(bound [0-9.e-]+ deg, one float32 step; rms"):
        r.assert_deviation()


def test_a_failed_assertion_names_the_angle_the_worst_step_and_its_files(tmp_path: Path) -> None:
    """Issue 21: a failure read ``assert 0.553454565924909 < 0.05``. Now one paragraph: each angle out of bounds
    with the time and value of its worst step, the bound, the RMS, then the PNG and the CSV saved in the test's
    tmp_path (the plugin's: the report hook attaches them)."""
    r = _result()
    r.node[533, 0] += 2.58
    r.node[200, 1] += 0.7
    with pytest.raises(AssertionError) as e:
        r.assert_deviation(max_deg=0.5)
    png, data = tmp_path / "pil-deviation.png", tmp_path / "pil-deviation.csv"
    assert str(e.value) == (
        "roll deviates 2.58 deg from the reference at t=5.34 s (bound 0.5 deg; rms 0.0816 deg over 1000 steps); "
        "pitch deviates 0.7 deg from the reference at t=2.01 s (bound 0.5 deg; rms 0.0221 deg over 1000 steps); "
        f"plots: {png}, data: {data}")
    assert png.stat().st_size > 10_000
    rows = data.read_text().splitlines()
    assert len(rows) == 1001 and rows[0].endswith(",valid,fallback,stale,saturated,filter")
    assert rows[1].endswith(",1,1,0,0,cf") and rows[500].endswith(",1,0,0,0,ekf-gps")
    assert float(rows[534].split(",")[2]) - float(rows[534].split(",")[5]) == pytest.approx(2.58, abs=1e-5)
    r.assert_deviation(max_deg=3.0)  # within a bound: no files
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pil-deviation.csv", "pil-deviation.png"]


def test_assert_accuracy_against_the_truth_after_the_convergence(tmp_path: Path) -> None:
    r = _result()
    r.node[100:300, 0] += 3.0  # before t=5 s: the filter's convergence, not counted
    r.node[600:, 0] += 0.4  # a bias in the last 4 s
    r.assert_accuracy(max_deg=0.5)
    r.assert_accuracy(max_deg=3.5, after_s=0.0)
    with pytest.raises(AssertionError, match=r"^roll deviates 0\.357 deg rms from the truth over 501 steps from t=5 s "
                                             r"\(bound 0\.2 deg; max 0\.4 deg at t=\d+\.\d\d s, bound 0\.5 deg\); "
                                             r"plots: \S+pil-accuracy\.png, data: \S+pil-accuracy\.csv$"):
        r.assert_accuracy(max_deg=0.5, rms_deg=0.2)
    r.assert_accuracy(max_deg=0.5, rms_deg=0.2, angles=("pitch", "yaw"))
    with pytest.raises(ValueError, match="needs a bound"):
        r.assert_accuracy()
    with pytest.raises(ValueError, match="not 'heading'"):
        r.assert_accuracy(max_deg=1.0, angles=("roll", "heading"))


def test_without_matplotlib_the_message_says_so_and_the_csv_is_written(tmp_path: Path,
                                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    import sys

    monkeypatch.setitem(sys.modules, "matplotlib.figure", None)  # import matplotlib.figure: ImportError
    r = _result()
    r.node[700, 2] += 1.0
    with pytest.raises(AssertionError) as e:
        r.assert_deviation()
    data = tmp_path / "pil-deviation.csv"
    assert str(e.value).endswith(f"; data: {data} (no plot: matplotlib is not installed; pip install 'vimu[plot]')")
    assert str(e.value).startswith("yaw deviates 1 deg from the reference at t=7.01 s (bound 2.03e-05 deg, one float32")
    assert data.exists() and not (tmp_path / "pil-deviation.png").exists()


def _held(ref: np.ndarray, cycles: list[int]) -> np.ndarray:
    """A node that integrates the reference's change of the step each cycle ran on, as a real-time node on late
    and skipped steps does (its state per step: the first cycle on it; NaN for a step no cycle ran on)."""
    change = np.diff(ref, axis=0, prepend=ref[:1])
    node = np.full_like(ref, np.nan)
    angle = ref[0] - change[0]
    for k in cycles:
        angle = angle + change[k]
        if np.isnan(node[k, 0]):
            node[k] = angle
    return node


def test_the_realtime_bound_is_derived_from_the_late_and_lost_steps() -> None:
    """A late cycle on step 300 (the readings of 300 again) leaves the node rate x dt off until the skipped step
    500 takes it back (the rate is the same there); a burst (step 604 held four cycles, 605-608 skipped) leaves
    the curvature's error. The bound holds the node that does just that; a node two steps behind with no late or
    lost step to explain it is beyond the bound of its session, unless its host stalled it that long."""
    n = 1000
    t = (np.arange(n) + 1) * 0.01
    ref = np.stack((30.0 * np.sin(np.pi * t), 5.0 * np.sin(t), 20.0 * t), axis=1)
    cycles = [*range(0, 301), *range(300, 500), *range(501, 605), 604, 604, 604, 604, *range(609, n)]
    node = _held(ref, cycles)
    lost = int(np.isnan(node[:, 0]).sum())
    r = PilResult("cf", "realtime", t, node, ref, ref * np.nan, np.full(n, 0.05), n, n - lost, lost, 5,
                  cycle_steps=np.array(cycles))
    assert r.lost == 5 and r.late_steps.tolist() == [300, 604, 604, 604, 604]
    dev, b = r.deviation(), r.deviation_bound()
    assert dev["roll"]["max"] == pytest.approx(0.94, abs=0.01)  # rate x dt at the late step: 94 deg/s x 10 ms
    r.assert_deviation()
    assert all(dev[a]["max"] <= b[a] < dev[a]["max"] + 3 * 0.95 for a in ("roll", "pitch", "yaw"))
    behind = ref.copy()
    behind[300:500] = ref[298:498]  # two steps behind with no late step, no lost step: nothing explains it
    calm = PilResult("cf", "realtime", t, behind, ref, ref * np.nan, np.full(n, 0.05), n, n, 0, 0,
                     cycle_steps=np.arange(n))
    assert calm.deviation_bound()["roll"] == pytest.approx(0.94, abs=0.01)  # a step at 94 deg/s: its tick's jitter
    stalled = PilResult("cf", "realtime", t, behind, ref, ref * np.nan, np.full(n, 0.05), n, n, 0, 0,
                        cycle_steps=np.arange(n), node_stalls_s=np.array([0.02]))
    stalled.assert_deviation()  # the node's host held it two steps' time: that explains it
    assert stalled.deviation_bound()["roll"] == pytest.approx(3 * 0.94, abs=0.03)
    with pytest.raises(AssertionError, match=r"^roll deviates 1\.88 deg from the reference at t=\d\.\d\d s "
                                             r"\(bound 0\.942 deg, derived from the session's 0 lost and 0 late "
                                             r"steps; rms"):
        calm.assert_deviation(angles=["roll"])
