"""The node in one process, the test client in another, over udp_multicast with hop_limit=0 (host-local)."""
from __future__ import annotations

import json
import os
import random
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path
from collections.abc import Iterator

import can
import pytest

from vimu.firmware_sim.bus import choose, open_bus
from vimu.firmware_sim.store import NvStore
from vimu.hil.client import ConfigClient
from vimu.firmware_sim.errors import NackError
from nodeutil import FRAMES

pytestmark = pytest.mark.crossprocess
REPO = Path(__file__).resolve().parents[1]


def _group() -> str:
    """A multicast group of its own for one test (administratively scoped 239/8; with hop_limit=0 host-local), drawn
    from 20,000 so that concurrent test runs on this machine do not meet."""
    return f"239.74.{random.randint(164, 243)}.{random.randint(1, 250)}"


def wait_for_line(path: Path, needle: str, proc: subprocess.Popen, timeout: float = 20.0) -> str:
    """The first line of the log file ``path`` holding ``needle``, once the process wrote it (AssertionError after
    ``timeout`` seconds or when the process ended first)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        for line in path.read_text().splitlines():
            if needle in line:
                return line + "\n"
        if proc.poll() is not None:
            raise AssertionError(f"the process ended ({proc.returncode}) before {needle!r}: {path.read_text()}")
        time.sleep(0.02)
    raise AssertionError(f"no {needle!r} within {timeout} s: {path.read_text()}")


#: what ``vimu run`` says once its check for another node on the bus passed (0.4 s after the banner): it runs
READY = "vimu run: no other node seen on this bus"


class NodeProcess:
    """``python -m vimu run`` on a group of its own; its stderr (the banner, the log) in a file beside the
    store. Ready when the banner says which bus and store it uses and the check for another node passed (``ready``:
    the line to wait for)."""

    def __init__(self, group: str, store: Path, *extra: str, log_dir: Path | None = None,
                 ready: str = READY) -> None:
        self.group = group
        env = {**os.environ, "PYTHONPATH": str(REPO)}
        self.log_path = (log_dir or store.parent.parent) / f"{store.parent.name}-{store.stem}.log"
        self.log = open(self.log_path, "w")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "vimu", "run", "-i", "udp_multicast", "-c", group, "--config-store", str(store),
             "--quiet", *extra], cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=self.log, text=True)
        assert self.proc.stdout is not None
        self.banner = wait_for_line(self.log_path, "vimu run: bus ", self.proc)
        wait_for_line(self.log_path, "vimu run: configuration store ", self.proc)
        wait_for_line(self.log_path, ready, self.proc)

    def stop(self, sig: int = signal.SIGTERM) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        rc = self.proc.wait(timeout=10)
        assert self.proc.stdout is not None
        self.proc.stdout.close()
        self.log.close()
        return rc


@pytest.fixture
def group() -> str:
    return _group()


@pytest.fixture
def node(group: str, tmp_path: Path) -> Iterator[NodeProcess]:
    n = NodeProcess(group, tmp_path / "ee.json")
    yield n
    n.stop(signal.SIGKILL)


@pytest.fixture
def client_bus(group: str) -> Iterator[can.BusABC]:
    with open_bus(choose("udp_multicast", group)) as b:  # hop_limit=0, and deaf to other groups on the port
        yield b


def _collect(bus: can.BusABC, seconds: float) -> dict[int, list[can.Message]]:
    out: dict[int, list[can.Message]] = {}
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        m = bus.recv(0.05)
        if m is not None:
            out.setdefault(m.arbitration_id, []).append(m)
    return out


def test_node_banner_and_frames_every_10_ms(node: NodeProcess, client_bus: can.BusABC) -> None:
    assert node.banner.startswith(f"vimu run: bus udp_multicast channel {node.group} hop_limit=0")
    time.sleep(0.5)
    while client_bus.recv(0) is not None:  # what queued while the node started
        pass
    out = _collect(client_bus, 2.0)
    for fid in (0x100, 0x101, 0x102):
        stamps = [m.timestamp for m in out[fid]]
        periods = [b - a for a, b in zip(stamps, stamps[1:])]
        assert len(periods) > 150
        assert statistics.median(periods) == pytest.approx(0.010, abs=0.0005), hex(fid)
    accel = FRAMES.decode(out[0x100][-1])
    assert accel is not None and accel.signals["AccelZ"] == pytest.approx(-1.0, abs=0.03)
    assert 15 <= len(out[0x103]) <= 25 and len(out[0x104]) == pytest.approx(len(out[0x103]), abs=1)


def test_config_client_round_trip_and_base_move(node: NodeProcess, client_bus: can.BusABC, tmp_path: Path) -> None:
    c = ConfigClient(client_bus, timeout=1.0)
    assert c.get("accel-range") == 8
    assert c.set("accel-range", "4g") == 4
    assert c.get("accel-range") == 4
    with pytest.raises(NackError) as exc:
        c.set_raw("accel-range", 3)
    assert exc.value.reason == "OutOfRange"
    c.set("can-id", "0x200")
    time.sleep(0.1)
    out = _collect(client_bus, 0.5)
    assert 0x200 in out and 0x202 in out and 0x100 not in out
    c.unlock()
    c.save()
    assert node.stop() == 0  # SIGTERM: clean exit
    stored = NvStore(tmp_path / "ee.json").load()
    assert stored.status == "ok" and stored.config.raw["CanBaseId"] == 0x200 and stored.config.raw["AccelRange"] == 4


def _vimu(group: str, *args: str, timeout: float = 30) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "vimu", "config", "-i", "udp_multicast", "-c", group, *args],
                          capture_output=True, text=True, env=env, timeout=timeout, cwd=REPO)


@pytest.mark.slow
def test_vimu_config_cli(node: NodeProcess) -> None:
    g = node.group
    r = _vimu(g, "set", "accel-range", "4g")
    assert r.returncode == 0 and r.stdout.strip() == "accel-range = 4g", r.stderr
    assert f"bus udp_multicast channel {g}" in r.stderr
    r = _vimu(g, "get", "accel-range")
    assert r.stdout.strip() == "accel-range = 4g"
    for name, value, text in [("gyro-range", "250", "250dps"), ("bitrate", "500k", "500k"),
                              ("accel-cutoff", "20.25", "20.25Hz"), ("gyro-cutoff", "20.8", "20.8Hz"),
                              ("filter", "cf", "cf"), ("rate", "100", "100 Hz"), ("can-id", "0x100", "0x100")]:
        r = _vimu(g, "set", name, value)
        assert r.returncode == 0, r.stderr
        assert r.stdout.startswith(f"{name} = {text}")
    r = _vimu(g, "set", "filter", "ekf-gps")
    assert r.returncode == 0 and r.stdout.startswith("filter = ekf-gps")
    r = _vimu(g, "set", "accel-range", "3g")  # refused before sending
    assert r.returncode == 2 and "not one of 2g, 4g, 8g, 16g" in r.stderr
    for op in ("unlock", "save", "defaults", "reset"):
        r = _vimu(g, op)
        assert r.returncode == 0 and r.stdout.strip() == f"{op}: ACK", r.stderr
    # Save stored 4g, Defaults put 8g in RAM only, Reset reloaded the store: 4g again
    r = _vimu(g, "--json", "get", "accel-range")
    assert json.loads(r.stdout) == {"op": "get", "name": "accel-range", "raw": 4, "value": 4, "text": "4g"}


def test_no_node_is_a_clear_timeout(group: str) -> None:
    r = _vimu(group, "--timeout", "0.3", "get", "rate")
    assert r.returncode == 3  # no node answered, as in every tool
    assert "no response to OutputRate on 0x0E5 within 0.3 s" in r.stderr


def test_kill_at_any_moment_keeps_the_store(group: str, tmp_path: Path, client_bus: can.BusABC) -> None:
    store = tmp_path / "ee.json"
    n = NodeProcess(group, store)
    c = ConfigClient(client_bus)
    c.set("gyro-range", "2000")
    c.save()
    c.set("gyro-range", "500")  # unsaved
    assert n.stop(signal.SIGKILL) != 0
    r = NvStore(store).load()
    assert r.status == "ok" and r.config.raw["GyroRange"] == 2000
    n2 = NodeProcess(group, store)
    try:
        assert ConfigClient(client_bus).get("gyro-range") == 2000
    finally:
        n2.stop()


@pytest.mark.slow
def test_zero_pin_from_the_cli_zeroes_the_offsets(group: str, tmp_path: Path, client_bus: can.BusABC) -> None:
    node = NodeProcess(group, tmp_path / "ee.json", "--seed", "2")  # a device with gyro offsets of 0.32 deg/s

    def mean_abs_gyro() -> float:
        """Norm of the mean gyro reading at rest: the offset."""
        while client_bus.recv(0) is not None:
            pass
        frames = _collect(client_bus, 0.5).get(0x101, [])
        assert len(frames) > 30
        vals = [FRAMES.decode(m).signals for m in frames]
        means = [sum(v[k] for v in vals) / len(vals) for k in ("GyroX", "GyroY", "GyroZ")]
        return sum(m * m for m in means) ** 0.5

    try:
        time.sleep(0.6)  # 32 samples for the zero
        before = mean_abs_gyro()
        r = _vimu(node.group, "zero-pin")
        assert r.returncode == 0 and "zero input grounded" in r.stdout, r.stderr
        time.sleep(0.1)
        after = mean_abs_gyro()
    finally:
        node.stop()
    assert before == pytest.approx(0.324, abs=0.03)
    assert after < 0.05


@pytest.mark.slow
def test_a_nack_from_the_node_is_printed_in_words(group: str, tmp_path: Path) -> None:
    # a store on a file system nobody can write, root included (an EEPROM that fails): the node runs on it,
    # unlocked, and answers Save with StoreFailed
    node = NodeProcess(group, Path("/proc/vimu-readonly-ee.json"), log_dir=tmp_path)
    try:
        r = _vimu(group, "save")
        assert r.returncode == 1 and "NACK 8 (StoreFailed)" in r.stderr, r.stderr
    finally:
        node.stop()


@pytest.mark.slow
def test_two_boards_sensor_and_estimator_in_two_processes(group: str, tmp_path: Path,
                                                          client_bus: can.BusABC) -> None:
    """The thesis' two-board setup (3.6) as two processes coupled only through CAN: the sensor board's readings
    every 10 ms, the estimator's angles on its own base ID every 10 ms, valid; no angle frame from the sensor."""
    (tmp_path / "s").mkdir()
    (tmp_path / "e").mkdir()
    sensor = NodeProcess(group, tmp_path / "s" / "ee.json", "--role", "sensor", "--scenario", "sine")
    estimator = NodeProcess(group, tmp_path / "e" / "ee.json", "--role", "estimator", "--set", "can-id=0x200",
                            "--set", "filter=ahrs")
    try:
        time.sleep(1.0)
        frames = _collect(client_bus, 3.0)
    finally:
        assert estimator.stop() == 0 and sensor.stop() == 0
    assert 0x102 not in frames and 0x100 in frames and 0x105 in frames
    angles = frames.get(0x202, [])
    assert len(angles) > 200, sorted(frames)
    periods = [b.timestamp - a.timestamp for a, b in zip(angles, angles[1:])]
    assert statistics.median(periods) == pytest.approx(0.010, abs=0.002)
    from vimu.firmware_sim.frames import Frames

    at_200 = Frames(0x200)
    valid = [at_200.decode(m).signals["AngleValid"] for m in angles]  # type: ignore[union-attr]
    assert sum(valid) >= 0.95 * len(valid)
    final = [ln for ln in estimator.log_path.read_text().splitlines() if "stopped after" in ln]
    assert final and "from the sensor board: frames" in final[-1], estimator.log_path.read_text()
