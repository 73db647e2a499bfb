"""Two nodes with the same base ID, or both answering 0x0E5, on one bus (issue 12, section 2): the second one's
check at start (``vimu.firmware_sim.presence``) sees the first, and ``vimu run`` exits 2 before it sends anything but
its Identify request, unless ``--allow-duplicate``. In-process on python-can's virtual bus (a node in a thread), then
``python -m vimu run`` in processes of their own on a private udp_multicast group (hop_limit=0)."""
from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path
from collections.abc import Iterator

import can
import pytest

from vimu.firmware_sim import FIRMWARE_VERSION
from vimu.firmware_sim.bus import choose, open_bus
from vimu.firmware_sim.clock import Clock, RealClock
from vimu.firmware_sim.frames import CONFIG_ID, Frames
from vimu.firmware_sim.node import Node
from vimu.firmware_sim.presence import LISTEN_S, at_start, identify_request, probe
from vimu.firmware_sim.protocol import COMMANDS
from vimu.firmware_sim.sensors.bmi160 import Bmi160Noise
from nodeutil import drain
from test_crossprocess import REPO, NodeProcess, _group

IDENTIFY = COMMANDS["Identify"]


class Running:
    """A node on the virtual bus ``channel``, in real time in a thread (as another board on the bus)."""

    def __init__(self, channel: str, role: str = "board", base: int = 0x100) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.node = Node(RealClock(), port=self.bus, role=role, noise=Bmi160Noise.none())
        self.node.config.set_raw("can-id", base)
        self.node.apply_config()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self.node.run, kwargs={"should_stop": self._stop.is_set}, daemon=True)
        self._thread.start()
        end = time.monotonic() + 10
        while self.node.frames_sent < 10 and time.monotonic() < end:  # it sends: its status frame too
            time.sleep(0.01)
        assert self.node.frames_sent >= 10

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(10)
        self.bus.shutdown()


@pytest.fixture
def channel() -> str:
    return f"presence-{uuid.uuid4().hex}"


@pytest.fixture
def spy(channel: str) -> Iterator[can.BusABC]:
    with can.Bus(interface="virtual", channel=channel) as b:
        yield b




def test_a_node_at_the_same_base_is_found_with_its_identify_answer(channel: str, spy: can.BusABC) -> None:
    first = Running(channel)
    try:
        with can.Bus(interface="virtual", channel=channel) as bus:
            drain(spy)
            t0 = time.monotonic()
            result = probe(bus, Frames(0x100))
            took = time.monotonic() - t0
    finally:
        first.stop()
    assert LISTEN_S <= took < LISTEN_S + 0.2 and result.listened_s == pytest.approx(LISTEN_S, abs=0.1)
    seen = {c.frame_id: c for c in result.clashes}
    # 0.4 s: about 40 data frames on each of 0x100-0x102, 4 status frames on 0x103 and 0x104 (the magnetometer's too)
    assert set(seen) >= {0x100, 0x101, 0x102, 0x103, 0x104, 0x107, CONFIG_ID}, sorted(seen)
    assert seen[0x100].count > 20 and 2 <= seen[0x103].count <= 6 and seen[0x103].name == "IMU_Status"
    answer = seen[CONFIG_ID]
    assert answer.count == 1 and answer.identify is not None
    assert (answer.identify["FwMajor"], answer.identify["FwMinor"], answer.identify["FwPatch"]) == FIRMWARE_VERSION
    assert answer.identify["HwRevision"] == 1  # host
    assert "IMU_Status 0x103 seen" in result.summary() and "Identify answered: firmware 0.1.0 on host" in \
        result.summary()
    assert result.headline() == "another node is on this bus at base 0x100, answering 0x0E5"
    # what the probe sent: one Identify request, nothing else (the rest on the bus is the first node's)
    requests = [m for m in drain(spy) if m.arbitration_id == CONFIG_ID and not m.data[1] & 0x01]
    assert [bytes(m.data) for m in requests] == [bytes(identify_request(Frames()).data)]
    assert requests[0].data[0] == IDENTIFY


def test_a_node_at_another_base_is_found_only_as_a_0x0e5_answerer(channel: str) -> None:
    first = Running(channel)
    try:
        with can.Bus(interface="virtual", channel=channel) as bus:
            answered = probe(bus, Frames(0x200))
            quiet = probe(bus, Frames(0x200), identify=False)  # the estimator's probe: its own IDs only
    finally:
        first.stop()
    assert [c.frame_id for c in answered.clashes] == [CONFIG_ID] and not answered.same_base
    assert answered.headline() == "another node on this bus answers 0x0E5"
    assert quiet.clashes == [] and not quiet.identify_sent
    assert quiet.summary() == "nothing on 0x200-0x209 in 0.4 s"


def test_the_estimator_does_not_answer_0x0e5(channel: str, spy: can.BusABC) -> None:
    estimator = Running(channel, role="estimator", base=0x200)
    try:
        with can.Bus(interface="virtual", channel=channel) as bus:
            other = probe(bus, Frames(0x300))
            same = probe(bus, Frames(0x200))
            drain(spy)
            # a request straight to it: no answer within 0.3 s (30 of its cycles)
            bus.send(identify_request(Frames()))
            time.sleep(0.3)
            answers = [m for m in drain(spy) if m.arbitration_id == CONFIG_ID and m.data[1] & 0x01]
    finally:
        estimator.stop()
    assert other.clashes == [] and other.identify_sent
    assert other.summary() == "nothing on 0x300-0x309, no answer to Identify on 0x0E5 in 0.4 s"
    # idle without a sensor board, the estimator still sends its status frames at its base
    assert {c.frame_id for c in same.clashes} >= {0x203, 0x204} and same.config_answers is None
    assert answers == [] and estimator.node.server.requests == 0


def test_our_own_request_handed_back_is_not_anyone_elses(channel: str) -> None:
    """A bus that hands the sender its frames back (here a virtual one with receive_own_messages; udp_multicast
    always does, the cross-process tests below cover it): the probe's Identify request is neither a clash nor held
    for the node; the same request from another bus after it is someone else's, held (the node answers it once it
    runs)."""
    with can.Bus(interface="virtual", channel=channel, receive_own_messages=True) as bus, \
            can.Bus(interface="virtual", channel=channel) as other:
        timer = threading.Timer(0.1, lambda: other.send(identify_request(Frames())))
        timer.start()
        result = probe(bus, Frames(0x100), listen_s=0.3)
        timer.join()
    assert result.clashes == [] and result.identify_sent
    assert [bytes(m.data) for m in result.held] == [bytes(identify_request(Frames()).data)]


def test_a_request_sent_before_ours_is_held_and_our_own_is_not(channel: str) -> None:
    """Another node's Identify request already queued when the probe starts (it started first) came before ours:
    it is held for the node to answer, and our own, handed back after it, is ours (it used to be the other way round:
    the first request like ours was taken for ours, and the node answered its own request once it ran)."""
    with can.Bus(interface="virtual", channel=channel, receive_own_messages=True) as bus, \
            can.Bus(interface="virtual", channel=channel) as other:
        sent_theirs = time.time()
        other.send(identify_request(Frames()))
        time.sleep(0.05)
        result = probe(bus, Frames(0x100), listen_s=0.2)
    assert result.identify_sent and result.clashes == []
    assert len(result.held) == 1 and result.held[0].timestamp < sent_theirs + 0.03  # theirs, not ours
    assert result.requests == 1


@pytest.mark.slow
def test_a_bus_full_of_frames_still_gets_the_probes_request(channel: str, spy: can.BusABC) -> None:
    """What the bus queued before the probe is read first, but for at most DRAIN_MAX_S: on a bus that queued more
    than a window reads (here 60,000 foreign frames) the request still goes out, and is said to."""
    from vimu.firmware_sim.presence import MAX_FRAMES

    with can.Bus(interface="virtual", channel=channel) as bus, can.Bus(interface="virtual", channel=channel) as other:
        foreign = can.Message(arbitration_id=0x300, data=bytes(8), is_extended_id=False)
        for _ in range(MAX_FRAMES + 10_000):
            other.send(foreign)
        drain(spy)
        result = probe(bus, Frames(0x200), listen_s=0.4)
    requests = [m for m in drain(spy) if m.arbitration_id == CONFIG_ID]
    assert result.identify_sent and len(requests) == 1 and requests[0].data[0] == IDENTIFY


def test_a_node_that_started_first_is_heard_after_our_window_would_have_ended(
        channel: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Two nodes started together: the first one's request came before ours, and it answers ours only after its own
    window (plus the time to its first cycle). Our window lasts until then, so the first node is found: it serves
    0x0E5. Without that, a node that probed a few ms after another missed its answer, and both served 0x0E5."""
    monkeypatch.setattr("vimu.firmware_sim.presence.GRACE_S", 1.0, raising=False)  # room for a loaded host
    with can.Bus(interface="virtual", channel=channel) as bus, can.Bus(interface="virtual", channel=channel) as first:
        first.send(identify_request(Frames()))  # its probe, 0.05 s before ours
        time.sleep(0.05)
        answer = Frames().encode("IMU_Config", {"Command": IDENTIFY, "Response": 1, "Write": 0, "ErrorCode": 0,
                                                "ProtocolVersion": 1, "FwMajor": 0, "FwMinor": 1, "FwPatch": 0,
                                                "HwRevision": 1}, scaling=False)
        timer = threading.Timer(0.7, lambda: first.send(answer))  # its window (0.4 s) ended, then its first cycle
        timer.start()
        t0 = time.monotonic()
        result = probe(bus, Frames(0x200), listen_s=0.4)
        took = time.monotonic() - t0
        timer.join()
    assert result.config_answers is not None and 0.65 < took < 1.6
    assert result.requests == 1


class _Starting:
    def __init__(self, base: int = 0x100, role: str = "board") -> None:
        self.frames = Frames(base)
        self.role = role
        self.clock: Clock = RealClock()
        self.t0_ns = 0
        self.injected: list[can.Message] = []

        self.serves_config = role != "estimator"

    def inject(self, msg: can.Message) -> None:
        self.injected.append(msg)

    def stop_serving_config(self) -> None:
        self.serves_config = False


def test_at_start_refuses_with_one_line_and_allows_a_duplicate_when_told(channel: str,
                                                                         capsys: pytest.CaptureFixture[str]) -> None:
    first = Running(channel)
    try:
        with can.Bus(interface="virtual", channel=channel) as bus:
            refused = at_start("vimu run", bus, _Starting(), "socketcan")
            err = capsys.readouterr().err
            allowed = _Starting()
            assert at_start("vimu run", bus, allowed, "socketcan", allow_duplicate=True)
            warn = capsys.readouterr().err
            assert at_start("vimu run", bus, _Starting(0x300, "estimator"), "socketcan")
            alone = capsys.readouterr().err
            skipped = _Starting()
            assert at_start("vimu run", bus, skipped, "virtual") and capsys.readouterr().err == ""
    finally:
        first.stop()
    assert not refused
    assert err.count("\n") == 1 and err.startswith("vimu run: error: another node is on this bus at base 0x100, "
                                                  "answering 0x0E5 (IMU_Status 0x103 seen ")
    assert err.rstrip().endswith("in 0.4 s); 0x0E5 is one node's per bus, so another base ID is not enough: run this "
                                 "one on a bus of its own (-c vcan1), as the estimator on that node's readings "
                                 "(--role estimator --set can-id=0x200), or --allow-duplicate"), err
    assert warn.startswith("vimu run: warning: another node is on this bus at base 0x100") and \
        warn.rstrip().endswith("starting anyway (--allow-duplicate), without serving 0x0E5") and allowed.t0_ns > 0
    assert not allowed.serves_config  # 0x0E5 stays the first node's
    assert alone == "vimu run: no other node seen on this bus: nothing on 0x300-0x309 in 0.4 s\n"
    assert skipped.t0_ns == 0  # the virtual bus: not probed (vimu run is alone on it in its process)


def test_a_board_refused_by_a_node_started_with_it_is_told_how_to_start_a_fleet(
        channel: str, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr("vimu.firmware_sim.presence.GRACE_S", 1.0, raising=False)
    with can.Bus(interface="virtual", channel=channel) as bus, can.Bus(interface="virtual", channel=channel) as first:
        first.send(identify_request(Frames()))  # the node that started first: its probe
        answer = Frames().encode("IMU_Config", {"Command": IDENTIFY, "Response": 1, "Write": 0, "ErrorCode": 0,
                                                "ProtocolVersion": 1, "FwMajor": 0, "FwMinor": 1, "FwPatch": 0,
                                                "HwRevision": 1}, scaling=False)
        timer = threading.Timer(0.5, lambda: first.send(answer))
        timer.start()
        refused = not at_start("vimu run", bus, _Starting(0x200), "socketcan")
        timer.join()
    err = capsys.readouterr().err
    assert refused and err.count("\n") == 1
    assert err.startswith("vimu run: error: another node on this bus answers 0x0E5")
    assert err.rstrip().endswith("(nodes started together: the first to probe serves 0x0E5; for a fleet on one bus "
                                 "give each node a base ID of its own and --allow-duplicate: all start, the first "
                                 "serving 0x0E5)"), err


def test_a_request_that_came_during_the_probe_is_answered_once_the_node_runs(channel: str, spy: can.BusABC,
                                                                            capsys: pytest.CaptureFixture[str]) -> None:
    """A client's request in the window is held for the node: every request still gets its answer."""
    with can.Bus(interface="virtual", channel=channel) as bus, can.Bus(interface="virtual", channel=channel) as client:
        node = Node(RealClock(), port=bus, noise=Bmi160Noise.none())
        timer = threading.Timer(0.1, lambda: client.send(identify_request(Frames())))
        timer.start()
        assert at_start("vimu run", bus, node, "socketcan")
        timer.join()
        assert capsys.readouterr().err.startswith("vimu run: no other node seen on this bus")
        before = [m for m in drain(client) if m.arbitration_id == CONFIG_ID]
        node.run(cycles=2)
        after = [m for m in drain(client) if m.arbitration_id == CONFIG_ID]
    assert [m.data[1] & 0x01 for m in before] == [0]  # the probe's own request (a node answers nothing yet)
    assert len(after) == 1 and after[0].data[0] == IDENTIFY and after[0].data[1] & 0x01
    assert node.server.requests == 1


# --- python -m vimu run in processes of their own --------------------------------------------------------------------
class Group:
    """A private udp_multicast group (hop_limit=0) and a bus on it, to watch what the nodes send."""

    def __init__(self) -> None:
        self.name = _group()
        self.bus = open_bus(choose("udp_multicast", self.name))


@pytest.fixture
def group() -> Iterator[Group]:
    g = Group()
    yield g
    g.bus.shutdown()


def _second(group: Group, store: Path, *extra: str, duration: str = "1"
            ) -> tuple[subprocess.CompletedProcess[str], list[can.Message]]:
    """``python -m vimu run`` on the group (``--duration``), and the frames on the bus while it ran."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    bus = group.bus
    argv = [sys.executable, "-m", "vimu", "run", "-i", "udp_multicast", "-c", group.name,
            "--config-store", str(store), "--quiet", "--duration", duration, *extra]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=REPO)
    drain(bus)
    frames = []
    end = time.monotonic() + 60
    while proc.poll() is None and time.monotonic() < end:
        m = bus.recv(0.02)
        if m is not None:
            frames.append(m)
    out, err = proc.communicate(timeout=10)
    return subprocess.CompletedProcess(argv, proc.returncode, out, err), frames + drain(bus)


def _first(group: Group, tmp_path: Path, name: str, *extra: str) -> NodeProcess:
    (tmp_path / name).mkdir()
    return NodeProcess(group.name, tmp_path / name / "ee.json", *extra, log_dir=tmp_path)


@pytest.mark.slow
@pytest.mark.crossprocess
def test_a_second_node_on_the_same_base_exits_2_and_sends_nothing_but_the_probe(group: Group, tmp_path: Path) -> None:
    """The first node is the sensor board (no angle frames): an IMU_Angles on 0x102 could only be the second's."""
    first = _first(group, tmp_path, "a", "--role", "sensor")
    try:
        same, frames = _second(group, tmp_path / "b.json", duration="5")
        # another base, but a board: it serves 0x0E5 as the first one does
        other, _ = _second(group, tmp_path / "c.json", "--set", "can-id=0x200", duration="5")
        assert first.proc.poll() is None
    finally:
        first.stop()
    assert same.returncode == 2 and same.stdout == "", same.stderr
    lines = same.stderr.strip().splitlines()
    assert [ln for ln in lines if "error" in ln] == [lines[-1]] and lines[-1].startswith(
        "vimu run: error: another node is on this bus at base 0x100, answering 0x0E5 (IMU_Status 0x103 seen "), lines
    assert lines[-1].endswith("Identify answered: firmware 0.1.0 on host; in 0.4 s); 0x0E5 is one node's per bus, so "
                              "another base ID is not enough: run this one on a bus of its own (-c 239.74.163.9), as "
                              "the estimator on that node's readings (--role estimator --set can-id=0x200), or "
                              "--allow-duplicate"), lines[-1]
    assert not [m for m in frames if m.arbitration_id == 0x102], "the second node sent angles"
    assert len([m for m in frames if m.arbitration_id == 0x100]) > 20  # the first one's, meanwhile
    requests = [m for m in frames if m.arbitration_id == CONFIG_ID and not m.data[1] & 0x01]
    assert len(requests) == 1 and requests[0].data[0] == IDENTIFY
    assert other.returncode == 2, other.stderr
    assert other.stderr.strip().splitlines()[-1].startswith(
        "vimu run: error: another node on this bus answers 0x0E5 (Identify answered: firmware 0.1.0 on host; in ")


@pytest.mark.slow
@pytest.mark.crossprocess
def test_allow_duplicate_starts_anyway_and_the_estimator_at_its_own_base_starts(group: Group, tmp_path: Path) -> None:
    first = _first(group, tmp_path, "a", "--role", "sensor")
    try:
        dup, frames = _second(group, tmp_path / "b.json", "--allow-duplicate")
        estimator, est_frames = _second(group, tmp_path / "c.json", "--role", "estimator", "--set", "can-id=0x200")
        # the sensor board started after the estimator: the estimator does not answer its Identify
        late = _first(group, tmp_path, "d", "--role", "estimator", "--set", "can-id=0x200")
        first.stop()
        sensor, sensor_frames = _second(group, tmp_path / "e.json", "--role", "sensor")
        assert late.stop() == 0
    finally:
        first.stop()
    assert dup.returncode == 0, dup.stderr
    assert "vimu run: warning: another node is on this bus at base 0x100" in dup.stderr
    assert "starting anyway (--allow-duplicate)" in dup.stderr and "stopped after" in dup.stderr
    assert len([m for m in frames if m.arbitration_id == 0x102]) > 50, "no angles from the duplicate board"
    assert estimator.returncode == 0, estimator.stderr
    assert "vimu run: no other node seen on this bus: nothing on 0x200-0x209 in 0.4 s\n" in estimator.stderr
    assert len([m for m in est_frames if m.arbitration_id == 0x202]) > 50, "no angles from the estimator"
    assert sensor.returncode == 0, sensor.stderr
    assert "no other node seen on this bus: nothing on 0x100-0x109, no answer to Identify on 0x0E5" in sensor.stderr
    # its own request, handed back by udp_multicast, was not held for it to answer: no answer on 0x0E5 at all
    assert not [m for m in sensor_frames if m.arbitration_id == CONFIG_ID and m.data[1] & 0x01]
    assert len([m for m in sensor_frames if m.arbitration_id == CONFIG_ID]) == 1


@pytest.mark.slow
@pytest.mark.crossprocess
def test_every_option_the_refusal_suggests_starts_the_node(group: Group, tmp_path: Path) -> None:
    """Issue 20: the refusal suggested --set can-id=0x200, which the 0x0E5 check then refused too (the first node
    serves 0x0E5, one node's per bus). Every suggestion of the error line now starts: each is run as written (the
    other bus: a group of the test's own instead of the example), and the old one is refused."""
    import re

    first = _first(group, tmp_path, "a")  # a board at 0x100, serving 0x0E5
    other = Group()
    try:
        refused, _ = _second(group, tmp_path / "b.json", duration="5")
        line = refused.stderr.strip().splitlines()[-1]
        assert refused.returncode == 2 and "another base ID is not enough" in line, refused.stderr
        tail = line.split("another base ID is not enough: ", 1)[1]
        suggested = re.findall(r"\((-c [^)]+|--role estimator[^)]*)\)", tail) + re.findall(r"--allow-duplicate", tail)
        assert len(suggested) == 3 and suggested[0] == "-c 239.74.163.9", tail
        runs = {}
        for k, option in enumerate(suggested):  # -c: a group of its own, as the example says, but the test's
            runs[option] = (_second(other, tmp_path / f"{k}.json") if option.startswith("-c ") else
                            _second(group, tmp_path / f"{k}.json", *option.split()))
        old, _ = _second(group, tmp_path / "old.json", "--set", "can-id=0x200", duration="5")
        assert first.proc.poll() is None
    finally:
        first.stop()
        other.bus.shutdown()
    for option, (proc, frames) in runs.items():
        assert proc.returncode == 0 and "stopped after" in proc.stderr, (option, proc.stderr)
        angles = 0x202 if "estimator" in option else 0x102
        assert len([m for m in frames if m.arbitration_id == angles]) > 20, option
    assert old.returncode == 2 and "another node on this bus answers 0x0E5" in old.stderr


@pytest.mark.slow
@pytest.mark.crossprocess
def test_a_fleet_started_together_with_allow_duplicate_comes_up_with_one_0x0e5_server(group: Group,
                                                                                      tmp_path: Path) -> None:
    """Four boards on one bus, each at a base ID of its own, started at the same moment with --allow-duplicate: all
    come up, and 0x0E5 stays one node's (the first to probe): a client's Identify gets one answer, not four."""
    n = 4
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    procs = [subprocess.Popen([sys.executable, "-m", "vimu", "run", "-i", "udp_multicast", "-c", group.name,
                               "--config-store", str(tmp_path / f"{k}.json"), "--quiet", "--set",
                               f"can-id=0x{k + 1}00", "--allow-duplicate"], stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, text=True, env=env, cwd=REPO) for k in range(n)]
    try:
        angles = {0x102 + 0x100 * k for k in range(n)}
        seen: set[int] = set()
        end = time.monotonic() + 90
        while seen != angles and time.monotonic() < end and all(p.poll() is None for p in procs):
            m = group.bus.recv(0.05)
            if m is not None and m.arbitration_id in angles:
                seen.add(m.arbitration_id)
        assert seen == angles, f"angles only from {sorted(hex(i) for i in seen)}"
        time.sleep(0.5)  # every node past its start
        drain(group.bus)
        group.bus.send(identify_request(Frames()))
        time.sleep(0.5)
        answers = [m for m in drain(group.bus) if m.arbitration_id == CONFIG_ID and m.data[1] & 0x01]
    finally:
        for p in procs:
            p.terminate()
        errs = [p.communicate(timeout=30)[1] for p in procs]
    assert [p.returncode for p in procs] == [0] * n, errs
    assert len(answers) == 1 and answers[0].data[0] == IDENTIFY, answers
    assert sum("starting anyway (--allow-duplicate), without serving 0x0E5" in e for e in errs) == n - 1, errs
