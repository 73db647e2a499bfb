"""Hardware in the loop as in the thesis' lab (4.2.4, 4.3.4): the stepper rig and the GPS node as bus nodes, the IMU
node driven by the rig's frames, ``vimu hil`` and its report from a recording."""
from __future__ import annotations

import json
import math
import subprocess
import sys
import uuid
from pathlib import Path

import can
import numpy as np
import pytest
from can.interfaces.virtual import VirtualBus

from vimu.firmware_sim import filters

from vimu.analysis import simulation
from vimu.firmware_sim.clock import VirtualClock
from vimu.firmware_sim.frames import Frames
from vimu.firmware_sim.node import Node
from vimu.firmware_sim.scenarios.rig import HOLD_S, RigMotion
from vimu.firmware_sim.scenarios.stepper import StepListError, Stepper, read_steps
from vimu.firmware_sim.sensors.board import SensorBoard
from vimu.firmware_sim.sensors.gps import BusGps
from vimu.firmware_sim.units import DEG, RAD
from vimu.analysis import hil_report
from vimu.hil.rigs import (GPS_VELOCITY_ID, RIG_COMMAND_ID, RIG_STATE_ID, GpsNode, GpsWindows, StepperRig, command,
                           received, run_together)
from vimu.tools import cli

ROOT = Path(__file__).resolve().parents[1]
FRAMES = Frames()


def _bench(name: str, seed: int, seconds: float, mcu: str = "host", profile: Stepper | None = None
           ) -> tuple[np.ndarray, np.ndarray, Node, GpsNode]:
    """Rig, GPS node and IMU node on one virtual bus in virtual time: the IMU's roll and the rig's shaft angle at each
    of the IMU's cycles."""
    channel = f"hil-{uuid.uuid4().hex}"
    with can.Bus(interface="virtual", channel=channel) as br, can.Bus(interface="virtual", channel=channel) as bg, \
            can.Bus(interface="virtual", channel=channel) as bi:
        rig = StepperRig(br, VirtualClock(), [profile or Stepper(seed=seed)], autostart=True)
        gps = GpsNode(bg, VirtualClock(), seed=seed)
        board = SensorBoard.default(np.random.default_rng(seed))
        board.gps = BusGps()
        node = Node(VirtualClock(), port=bi, scenario=RigMotion(seed=seed), seed=seed, board=board, mcu=mcu)
        node.config.set("filter", filters.CODES[name])
        node.apply_config()
        est: list[float] = []
        truth: list[float] = []

        def on(i: int) -> None:
            if i == 2:
                t = (node.scheduler.cycle_start_ns - node.t0_ns) * 1e-9
                est.append(node.attitude.roll)
                truth.append(rig.profile.angle_rate(t)[0] * RAD)

        run_together([rig.scheduler, gps.scheduler, node.scheduler], seconds, on)
        return np.array(est), np.array(truth), node, gps


def _figures(err: np.ndarray) -> tuple[float, float]:
    return float(np.sqrt(np.mean(err ** 2))), float(np.max(np.abs(err)))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["ekf-gps", "ekf-mag", "cf"])
def test_hil_in_virtual_time_matches_simulate_within_the_frames_quantisation(name: str) -> None:
    """The IMU node on the rig's frames gives the figures `vimu simulate --scenario stepper` gives for the same
    filter and seed: roll error RMS and max within half the angle frame's 0.1 deg (the motion reaches the sensor
    models through RIG_State's 0.01 deg and 0.01 deg/s, the GPS through GPS_Velocity's 0.01 m/s, a cycle late)."""
    seconds = 60.0
    est, truth, node, gps = _bench(name, 0, seconds)
    assert node.scenario.frames >= len(est) - 1 and node.scenario.lost == 0  # type: ignore[attr-defined]
    assert isinstance(node.board.gps, BusGps) and node.board.gps.fixes == gps.gps.fixes >= 590
    skip = 500
    hil_rms, hil_max = _figures((est - truth)[skip:])
    st = Stepper(seed=0)
    sim = simulation.simulate(st, name, seconds, seed=0)
    sil = sim.est[:, 0] - np.array([st.sample(t).euler[0] * RAD for t in sim.t])
    sil_rms, sil_max = _figures(sil[skip:])
    assert abs(hil_rms - sil_rms) < 0.05 and abs(hil_max - sil_max) < 0.05, (hil_rms, sil_rms, hil_max, sil_max)
    assert hil_rms < 0.6


@pytest.mark.slow
def test_the_thesis_hil_ordering_magnetometer_setup_beats_gps_setup() -> None:
    """Thesis Figure 4.16 in virtual time: the GPS setup as built (the dsPIC33EP, its 6-state ekf-gps, ~28 Hz
    stretched cycles) against the magnetometer setup (ekf-mag on the STM32G4 at 100 Hz): the magnetometer setup
    has the smaller roll error on the rig, RMS and max."""
    gps_est, gps_truth, gps_node, _ = _bench("ekf-gps", 0, 60.0, mcu="dspic33ep")
    mag_est, mag_truth, mag_node, _ = _bench("ekf-mag", 0, 60.0, mcu="stm32g4")
    assert len(gps_est) < 0.35 * len(mag_est)  # the dsPIC's cycles stretch to ~35 ms
    g_rms, g_max = _figures((gps_est - gps_truth)[len(gps_est) // 12:])
    m_rms, m_max = _figures((mag_est - mag_truth)[len(mag_est) // 12:])
    assert m_rms < g_rms and m_max < g_max, (m_rms, g_rms, m_max, g_max)


def test_rig_obeys_its_commands_and_reports_done() -> None:
    """Stopped at start (level, not running); start runs the profile, stop holds the angle, rewind goes back to 0
    stopped, select changes the profile; a profile runs once and ends (RigDone) at rest; a short command frame is
    ignored."""
    channel = f"rig-{uuid.uuid4().hex}"
    steps = [(10.0, 20.0, 0.5), (0.0, 20.0, 0.2)]
    with can.Bus(interface="virtual", channel=channel) as br, can.Bus(interface="virtual", channel=channel) as tool:
        rig = StepperRig(br, VirtualClock(), [Stepper(steps=steps), Stepper(steps=[(-5.0, 10.0, 0.1)])])

        def ticks(n: int) -> dict[str, float]:
            for _ in range(n):
                rig.scheduler.run_cycle()
            last = None
            while (m := tool.recv(0.0)) is not None:
                if m.arbitration_id == RIG_STATE_ID:
                    last = m
            assert last is not None
            d = FRAMES.decode(last, decode_choices=False)
            assert d is not None
            return {k: float(v) for k, v in d.signals.items()}

        s = ticks(20)
        assert s["RigRunning"] == 0 and s["RigAngle"] == 0.0 and s["RigDone"] == 0
        tool.send(command("start"))
        s = ticks(40)
        assert s["RigRunning"] == 1 and 3.0 < s["RigAngle"] < 10.0 and s["RigRate"] > 15.0
        tool.send(command("stop"))
        held = ticks(2)["RigAngle"]
        s = ticks(30)
        assert s["RigRunning"] == 0 and s["RigAngle"] == held and s["RigRate"] == 0.0
        tool.send(can.Message(arbitration_id=0x6A1, data=b"", is_extended_id=False))  # too short: ignored
        tool.send(command("start"))
        s = ticks(int(rig.profile.duration * 100) + 50)
        assert s["RigDone"] == 1 and s["RigRunning"] == 0 and s["RigAngle"] == 0.0
        tool.send(command("select", 1))
        s = ticks(2)
        assert s["RigProfile"] == 1 and s["RigTime"] == 0.0 and s["RigRunning"] == 0
        tool.send(command("start"))
        s = ticks(150)
        assert s["RigAngle"] == pytest.approx(-4.95, abs=0.06)  # -5 deg in whole microsteps of 0.1125
        tool.send(command("rewind"))
        s = ticks(2)
        assert s["RigTime"] == 0.0 and s["RigRunning"] == 0
        assert rig.commands == 6  # the short frame not among them


def test_gps_node_draws_the_boards_fixes_and_flags_its_windows() -> None:
    """The GPS node's fixes are the board's GPS model's of the same seed (quantised to 0.01 m/s), at 10 Hz; an
    outage gives frames without a fix, a degraded window fixes flagged 2 with the noise times its factor."""
    channel = f"gps-{uuid.uuid4().hex}"
    with can.Bus(interface="virtual", channel=channel) as bg, can.Bus(interface="virtual", channel=channel) as spy:
        node = GpsNode(bg, VirtualClock(), seed=7,
                       windows=GpsWindows(outages=[(2.0, 3.0)], degraded=[(4.0, 9.0, 10.0)]))
        for _ in range(1000):
            node.scheduler.run_cycle()
        frames = [FRAMES.decode(m, decode_choices=False) for m in iter(lambda: spy.recv(0.0), None)
                  if m.arbitration_id == GPS_VELOCITY_ID]
    sig = [f.signals for f in frames if f is not None]
    assert len(sig) == 100 and [s["GpsCounter"] for s in sig] == [k % 256 for k in range(100)]
    fix = np.array([int(s["GpsFix"]) for s in sig])
    assert (fix[20:30] == 0).all() and (fix[40:90] == 2).all() and (fix[:20] == 1).all()
    board = SensorBoard.default(np.random.default_rng(7)).gps
    assert board is not None
    from vimu.firmware_sim.samples import Truth

    ref = [board.read(Truth(k * 0.1, np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3))) for k in range(20)]
    got = [np.array([s["GpsVelN"], s["GpsVelE"], s["GpsVelD"]]) for s in sig[:20]]
    assert all(np.allclose(a, b, atol=0.0051) for a, b in zip(ref, got))  # type: ignore[arg-type]
    calm = np.std([s["GpsVelN"] for s in sig[:20]])
    rough = np.std([s["GpsVelN"] for s in sig[40:90]])
    assert rough > 4 * calm


class KernelFilteredBus(VirtualBus):
    """python-can's virtual bus as SocketCAN looks to its user: the filters applied below ``recv`` (the kernel's)."""

    def _apply_filters(self, filters: can.typechecking.CanFilters | None) -> None:
        self._is_filtered = bool(filters)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        while True:
            msg, _ = super()._recv_internal(timeout)
            if msg is None or not self._is_filtered or self._matches_filters(msg):
                return msg, self._is_filtered


def test_the_rig_and_the_gps_node_receive_only_their_frames() -> None:
    """Where the bus filters below python-can (SocketCAN's kernel) the rig takes only RIG_Command from it and the GPS
    node only RIG_State: the IMU node's 550 frames a second on a real bus never reach them. On the other buses no
    filter (python-can's recv(0) would stop at a foreign frame): each still finds its frame behind foreign ones. A
    GPS node on a scenario of its own reads nothing and filters nothing."""
    channel = f"hil-{uuid.uuid4().hex}"
    imu = FRAMES.encode("IMU_Accel", {"AccelX": 0.0, "AccelY": 0.0, "AccelZ": -1.0})
    state = FRAMES.encode("RIG_State", {"RigAngle": 1.0, "RigRate": 0.0, "RigTime": 0.0, "RigCounter": 1,
                                        "RigRunning": 1, "RigDone": 0, "RigProfile": 0})
    for bus_class in (KernelFilteredBus, VirtualBus):
        with bus_class(channel=channel) as br, bus_class(channel=channel) as bg, VirtualBus(channel=channel) as other:
            StepperRig(br, VirtualClock(), [Stepper(seed=1)])
            GpsNode(bg, VirtualClock(), seed=1)
            for msg in (imu, imu, state, command("start")):
                other.send(msg)
            rig_ids = [m.arbitration_id for m in received(br)]
            gps_ids = [m.arbitration_id for m in received(bg)]
        if bus_class is KernelFilteredBus:
            assert rig_ids == [RIG_COMMAND_ID] and gps_ids == [RIG_STATE_ID]
        else:
            assert br.filters is None and bg.filters is None
            assert RIG_COMMAND_ID in rig_ids and RIG_STATE_ID in gps_ids
    with KernelFilteredBus(channel=channel) as bs:
        GpsNode(bs, VirtualClock(), source=Stepper(seed=1), seed=1)
        assert bs.filters is None


def test_rig_motion_carries_the_reports_forward_and_holds() -> None:
    """From reports of a constant acceleration the motion between them is exact (angle and the mean rate over a
    period); after HOLD_S without a report the shaft is at rest; before any report it is level."""
    m = RigMotion()
    assert m.sample(1.0).euler[0] == 0.0 and m.sample(1.0).specific_force[2] == pytest.approx(-9.80665)
    acc = 100.0 * DEG  # rad/s^2

    def phi(t: float) -> float:
        return 0.5 * acc * t * t

    for k in range(1, 4):  # reports at 10, 20, 30 ms: the angle and the mean rate over the period before
        t = 0.01 * k
        m.feed(phi(t), (phi(t) - phi(t - 0.01)) / 0.01, t, counter=k)
    t = 0.04
    assert m.sample(t).euler[0] == pytest.approx(phi(t), abs=1e-12)
    mean = m.sample_mean(0.03, 0.04, 2)
    assert mean.omega[0] == pytest.approx((phi(0.04) - phi(0.03)) / 0.01, rel=1e-9)
    assert m.sample(0.03 + HOLD_S + 0.5).omega[0] == 0.0
    m.feed(0.0, 0.0, 0.05, counter=7)
    assert m.lost == 3 and m.frames == 4


def test_step_lists_are_read_and_bad_ones_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    good = tmp_path / "steps.txt"
    good.write_text("# a settle, a step, back\n0, 10, 2\n15 30 1.5  # up\n0 30 1\n")
    assert read_steps(str(good)) == [(0.0, 10.0, 2.0), (15.0, 30.0, 1.5), (0.0, 30.0, 1.0)]
    st = Stepper(steps=read_steps(str(good)))
    assert st.repeats and st.sample(2.0).euler[0] == 0.0 and st.sample(4.0).euler[0] * RAD == pytest.approx(14.9625)
    for text, where in (("10 20\n", ":1:"), ("0 10 1\n400 10 1\n", ":2:"), ("5 0 1\n", ":1:"), ("", "no steps"),
                        ("a b c\n", ":1:")):
        bad = tmp_path / "bad.txt"
        bad.write_text(text)
        with pytest.raises(StepListError, match=where):
            read_steps(str(bad))
        assert cli.main(["rig", "--profile", str(bad), "-i", "virtual", "-c", "x"]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "Traceback" not in err
    assert cli.main(["simulate", "--scenario", "stepper", "--profile", str(tmp_path / "none.txt"), "--out",
                     str(tmp_path / "o.csv")]) == 2


def test_the_imu_node_counts_a_bad_rig_frame_and_goes_on() -> None:
    channel = f"hilbad-{uuid.uuid4().hex}"
    with can.Bus(interface="virtual", channel=channel) as bi, can.Bus(interface="virtual", channel=channel) as tool:
        board = SensorBoard.default(np.random.default_rng(0))
        board.gps = BusGps()
        node = Node(VirtualClock(), port=bi, scenario=RigMotion(), seed=0, board=board)
        node.run(cycles=5)
        tool.send(can.Message(arbitration_id=RIG_STATE_ID, data=b"\x01\x02", is_extended_id=False))
        tool.send(can.Message(arbitration_id=GPS_VELOCITY_ID, data=b"\x01", is_extended_id=False))
        tool.send(FRAMES.encode("RIG_State", {"RigAngle": 5.0, "RigRate": 0.0, "RigTime": 0.0, "RigCounter": 0,
                                              "RigRunning": 1, "RigDone": 0, "RigProfile": 0}))
        node.run(cycles=1500)  # the shaft held at 5 deg (no more frames): the filter gets there
        assert node.rx_errors == 2 and node.scenario.frames == 1  # type: ignore[attr-defined]
        assert node.attitude.roll == pytest.approx(5.0, abs=0.5)


def _synthetic_recording(path: Path, n: int = 3000) -> Path:
    """A HIL recording whose IMU roll is the rig's angle 30 ms late plus 0.2 deg, angle frames 1000 and 1001 lost."""
    msgs = []
    base = 1000.0
    for k in range(n):
        t = base + k * 0.01
        ang = 20.0 * math.sin(0.5 * (k * 0.01))
        msgs.append(can.Message(timestamp=t, arbitration_id=RIG_STATE_ID, is_extended_id=False, data=FRAMES.encode_data(
            "RIG_State", {"RigAngle": ang, "RigRate": 10.0 * math.cos(0.5 * k * 0.01), "RigTime": k * 0.01,
                          "RigCounter": k % 256, "RigRunning": 1, "RigDone": 0, "RigProfile": 0})))
        if k in (1000, 1001):
            continue
        imu = 20.0 * math.sin(0.5 * (k * 0.01 - 0.03)) + 0.2
        msgs.append(can.Message(timestamp=t + 0.001, arbitration_id=FRAMES.frame_id("IMU_Angles"), is_extended_id=False,
                                data=FRAMES.encode_data("IMU_Angles", {
                                    "Roll": imu, "Pitch": 0.0, "Yaw": 0.0, "AngleFilter": 2, "AngleValid": 1,
                                    "AngleFallback": 0, "AngleInputLate": 0, "AngleSpeedAided": 0,
                                    "AngleCounter": k % 256})))
    with can.Logger(str(path)) as w:
        for m in msgs:
            w.on_message_received(m)
    return path


def test_analysis_finds_the_latency_and_the_lost_frames(tmp_path: Path) -> None:
    """A synthetic recording: the IMU's roll is the rig's angle 30 ms late plus 0.2 deg, two angle frames lost:
    the report says 30 ms, RMS and max of what is left, 2 lost; python-can's writer and reader for .trc and .asc."""
    for suffix in (".trc", ".asc"):
        path = _synthetic_recording(tmp_path / f"rec{suffix}")
        r = hil_report.analyze_file(path, settle_s=1.0)
        assert r.latency_ms == pytest.approx(30.0, abs=2.0)
        assert r.lost == {"rig": 0, "imu": 2, "gps": 0}
        assert 0.25 < r.rms_deg < 0.6 and r.max_deg < 0.6 and r.filter == "ekf-mag"


def test_analyze_writes_beside_the_recording_and_keeps_the_runs_own_report(tmp_path: Path,
                                                                          capsys: pytest.CaptureFixture[str]) -> None:
    """Issue 20: ``vimu hil --analyze hil-out/hil-ekf-mag.trc`` overwrote the run's hil-out/hil.png and its report.
    Without --out it writes beside the recording, named after it; with --out where told, as a run does."""
    pytest.importorskip("matplotlib")
    run = tmp_path / "hil-out"
    run.mkdir()
    rec = _synthetic_recording(run / "hil-ekf-mag.trc")
    other = _synthetic_recording(tmp_path / "lab.asc")
    (run / "hil.png").write_bytes(b"the run's plot")
    (run / "hil-report.json").write_text("the run's report")
    assert cli.main(["hil", "--analyze", str(rec), "--settle", "1"]) == 0
    out = capsys.readouterr().out
    assert (run / "hil.png").read_bytes() == b"the run's plot"
    assert (run / "hil-report.json").read_text() == "the run's report"
    report = json.loads((run / "hil-ekf-mag-report.json").read_text())
    assert report["reports"][0]["lost"] == {"rig": 0, "imu": 2, "gps": 0}
    assert (run / "hil-ekf-mag.png").stat().st_size > 10_000
    assert f"plot: {run / 'hil-ekf-mag.png'}" in out and f"report: {run / 'hil-ekf-mag-report.json'}" in out
    # two recordings: beside the first, named after both; --out DIR: DIR/hil.png as a run writes it
    assert cli.main(["hil", "--analyze", str(rec), str(other), "--settle", "1", "--no-plot"]) == 0
    assert len(json.loads((run / "hil-ekf-mag+lab-report.json").read_text())["reports"]) == 2
    assert cli.main(["hil", "--analyze", str(rec), "--settle", "1", "-o", str(tmp_path / "again")]) == 0
    assert (tmp_path / "again" / "hil.png").exists() and (tmp_path / "again" / "hil-report.json").exists()
    assert (run / "hil.png").read_bytes() == b"the run's plot"


def test_analyze_rejects_what_is_not_a_hil_recording(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    junk = tmp_path / "junk.trc"
    junk.write_bytes(b"\x00\xff garbage\n" * 20)
    empty = tmp_path / "empty.asc"
    with can.Logger(str(empty)) as w:
        w.on_message_received(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False, timestamp=1.0))
    for path in (junk, empty, tmp_path / "missing.trc"):
        assert cli.main(["hil", "--analyze", str(path), "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "Traceback" not in err, err


@pytest.mark.slow
@pytest.mark.crossprocess
def test_vimu_hil_runs_three_processes_and_reports_from_the_recording(tmp_path: Path) -> None:
    """`vimu hil` on a private host-local udp_multicast group: rig, GPS node and IMU node as three processes, the
    bus recorded to .trc, the report (roll error, latency, frames lost, the PNG) from the recording; `--analyze` of
    the same recording gives the same figures."""
    steps = tmp_path / "steps.txt"
    steps.write_text("20 25 2\n-20 25 2\n0 25 1\n")
    group = f"239.74.{np.random.default_rng().integers(100, 250)}.{np.random.default_rng().integers(1, 250)}"
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "vimu", "hil", "--profile", str(steps), "--filter", "ekf-mag", "--settle", "3",
           "--out", str(out), "--json", "-i", "udp_multicast", "-c", group]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rep = json.loads(proc.stdout)["reports"][0]
    assert rep["filter"] == "ekf-mag" and rep["rig_frames"] > 900 and rep["imu_frames"] > 900
    assert rep["gps_frames"] > 90 and sum(rep["lost"].values()) <= 5
    assert rep["rms_deg"] < 1.0 and rep["max_deg"] < 2.0 and -20.0 <= rep["latency_ms"] <= 40.0
    assert rep["rig_range_deg"][0] == pytest.approx(-20.025, abs=0.02)
    assert (out / "hil.png").stat().st_size > 10_000 and (out / "hil-report.json").exists()
    again = subprocess.run([sys.executable, "-m", "vimu", "hil", "--analyze", str(out / "hil-ekf-mag.trc"),
                            "--settle", "3", "--json", "--out", str(tmp_path / "again")],
                           capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert again.returncode == 0, again.stderr
    rep2 = json.loads(again.stdout)["reports"][0]
    for key in ("rms_deg", "max_deg", "p99_deg", "latency_ms", "rig_frames", "imu_frames", "lost"):
        assert rep2[key] == rep[key]


@pytest.mark.slow
@pytest.mark.crossprocess
def test_vimu_hil_join_records_what_is_on_the_bus(tmp_path: Path) -> None:
    """`vimu hil --join` starts nothing: the rig, the GPS node and the IMU node started by hand (as real devices would
    be on the bus), it records, starts the rig, reports, and stops the rig at the end."""
    steps = tmp_path / "steps.txt"
    steps.write_text("15 30 1\n0 30 1\n")
    rng = np.random.default_rng()
    group = f"239.74.{rng.integers(100, 250)}.{rng.integers(1, 250)}"
    bus = ["-i", "udp_multicast", "-c", group]
    base = [sys.executable, "-m", "vimu"]
    procs = [subprocess.Popen(base + ["rig", "--profile", str(steps), *bus], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, cwd=ROOT),
             subprocess.Popen(base + ["gps", *bus], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT),
             subprocess.Popen(base + ["run", "--hil", "--quiet", "--filter", "cf", "--config-store",
                                      str(tmp_path / "store.json"), *bus], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, cwd=ROOT)]
    try:
        proc = subprocess.run(base + ["hil", "--join", "--settle", "2", "--duration", "6", "--filter", "cf", "--json",
                                      "--no-plot", "--out", str(tmp_path / "out"), *bus], capture_output=True,
                              text=True, timeout=180, cwd=ROOT)
        assert proc.returncode == 0, proc.stderr[-3000:]
        rep = json.loads(proc.stdout)["reports"][0]
        assert rep["filter"] == "cf" and rep["rig_range_deg"][1] == pytest.approx(14.9625, abs=0.02)
        assert rep["rms_deg"] < 1.5 and rep["imu_frames"] > 500
        assert all(p.poll() is None for p in procs)  # joined, not started: they still run
    finally:
        for p in procs:
            p.send_signal(2)
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()



@pytest.mark.slow
@pytest.mark.crossprocess
def test_vimu_hil_id_filter_records_those_ids_and_the_reports(tmp_path: Path) -> None:
    """`vimu hil --id-filter 100` records IMU_Accel and the frames its report reads (RIG_State, GPS_Velocity,
    IMU_Angles), nothing else of the IMU node's; a bad filter is one line and exit 2, before anything starts."""
    steps = tmp_path / "steps.txt"
    steps.write_text("15 30 1\n0 30 1\n")
    rng = np.random.default_rng()
    group = f"239.74.{rng.integers(100, 250)}.{rng.integers(1, 250)}"
    out = tmp_path / "out"
    base = [sys.executable, "-m", "vimu", "hil", "--profile", str(steps), "--filter", "cf", "--settle", "1",
            "--out", str(out), "--no-plot", "--json", "-i", "udp_multicast", "-c", group]
    bad = subprocess.run(base + ["--id-filter", "10G"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1 and "--id-filter" in bad.stderr
    assert not out.exists() or not any(out.glob("*.log"))
    proc = subprocess.run(base + ["--id-filter", "100"], capture_output=True, text=True, timeout=240, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rep = json.loads(proc.stdout)["reports"][0]
    assert rep["imu_frames"] > 100 and rep["rig_frames"] > 100
    ids = {m.arbitration_id for m in can.LogReader(str(out / "hil-cf.trc"))}
    assert ids == {0x100, 0x102, RIG_STATE_ID, GPS_VELOCITY_ID}, sorted(hex(i) for i in ids)


def test_frames_too_short_for_the_dbc_are_skipped_by_the_report_the_gps_node_and_the_recorder(tmp_path: Path) -> None:
    """cantools' DecodeError (the one thing a decode raises) is caught where the host side decodes: the report, the
    GPS node following the rig, the recorder skip a short frame and go on."""
    from vimu.hil import recorder

    path = _synthetic_recording(tmp_path / "rec.asc", n=1500)
    clean = hil_report.analyze_file(path, settle_s=1.0)
    messages = list(can.LogReader(str(path)))
    short = [can.Message(timestamp=messages[0].timestamp + 2.0 + i * 1e-4, arbitration_id=fid, data=b"\x01",
                         is_extended_id=False) for i, fid in enumerate((RIG_STATE_ID, GPS_VELOCITY_ID,
                                                                        FRAMES.frame_id("IMU_Angles")))]
    damaged = hil_report.analyze(sorted(messages + short, key=lambda m: m.timestamp))
    assert damaged.lost == clean.lost and damaged.rms_deg == pytest.approx(clean.rms_deg, rel=0.05)
    channel = f"gps-{uuid.uuid4().hex}"
    with can.Bus(interface="virtual", channel=channel) as bg, can.Bus(interface="virtual", channel=channel) as tool:
        node = GpsNode(bg, VirtualClock(), seed=1)
        tool.send(can.Message(arbitration_id=RIG_STATE_ID, data=b"\x01\x02", is_extended_id=False))
        tool.send(FRAMES.encode("RIG_State", {"RigAngle": 5.0, "RigRate": 0.0, "RigTime": 0.0, "RigCounter": 0,
                                              "RigRunning": 1, "RigDone": 0, "RigProfile": 0}))
        node.scheduler.run_cycle()
        assert node.motion.frames == 1  # type: ignore[union-attr]
        for m in (short[2], FRAMES.encode("IMU_Angles", {"Roll": 1.0, "Pitch": 0.0, "Yaw": 0.0, "AngleFilter": 0,
                                                         "AngleValid": 1, "AngleFallback": 0, "AngleSpeedAided": 0,
                                                         "AngleInputLate": 0, "AngleCounter": 0})):
            tool.send(m)
        got = recorder.collect(bg, FRAMES, ["IMU_Angles"], 0.3)
    assert [s["Roll"] for _, s in got["IMU_Angles"]] == [1.0]
