"""Non-volatile memory: missing, corrupt, killed mid-write."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from vimu.firmware_sim.config import Config
from vimu.firmware_sim.store import NvStore
from nodeutil import FRAMES, Harness

REPO = Path(__file__).resolve().parents[1]


def test_missing_gives_defaults(tmp_path: Path) -> None:
    r = NvStore(tmp_path / "none.json").load()
    assert r.status == "missing" and r.config.to_dict() == Config().to_dict()


def test_round_trip(tmp_path: Path) -> None:
    store = NvStore(tmp_path / "sub" / "ee.json")
    cfg = Config()
    cfg.set("accel-range", 16)
    cfg.tc_set("accel", 3, 1, 0, -1.5e-7)
    cfg.zero_gyro = [0.1, -0.2, 0.3]
    store.save(cfg)
    r = store.load()
    assert r.status == "ok" and r.config.to_dict() == cfg.to_dict() and r.config.crc16() == cfg.crc16()
    assert not list(store.path.parent.glob(".*tmp"))


def _corruptions(good: bytes) -> dict[str, bytes]:
    doc = json.loads(good)
    bad_crc = dict(doc, crc32=doc["crc32"] ^ 1)
    bad_version = dict(doc, format=99)
    bad_value = json.loads(good)
    bad_value["config"]["params"]["accel-range"] = 3
    import zlib

    body = json.dumps(bad_value["config"], sort_keys=True, separators=(",", ":")).encode()
    bad_value["crc32"] = zlib.crc32(body)  # a valid CRC over an invalid value
    return {
        "garbage": b"\x00\xffnot json",
        "truncated": good[: len(good) // 2],
        "empty": b"",
        "crc": json.dumps(bad_crc).encode(),
        "version": json.dumps(bad_version).encode(),
        "value": json.dumps(bad_value).encode(),
        "list": b"[1, 2, 3]",
    }


@pytest.mark.parametrize("kind", ["garbage", "truncated", "empty", "crc", "version", "value", "list"])
def test_corrupt_gives_defaults_and_keeps_the_file(tmp_path: Path, kind: str, caplog: pytest.LogCaptureFixture) -> None:
    store = NvStore(tmp_path / "ee.json")
    cfg = Config()
    cfg.set("gyro-range", 2000)
    store.save(cfg)
    blob = _corruptions(store.path.read_bytes())[kind]
    store.path.write_bytes(blob)
    r = store.load()
    assert r.status == "corrupt" and r.config.to_dict() == Config().to_dict()
    assert r.kept_aside is not None and r.kept_aside.read_bytes() == blob
    assert "corrupt" in caplog.text and str(r.kept_aside) in caplog.text
    assert not store.path.exists()
    # the node boots on defaults and says so in its status frame
    store.path.write_bytes(blob)
    h = Harness(store=store)
    h.cycles(12)
    st = [FRAMES.decode(m).signals for m in h.sent if m.arbitration_id == 0x103]
    assert st[-1]["ErrStoreCorrupt"] == 1
    assert len(list(tmp_path.glob("ee.json.corrupt-*"))) == 2  # both corrupt images kept, none overwritten


WRITER = textwrap.dedent("""
    import sys
    from vimu.firmware_sim.config import Config
    from vimu.firmware_sim.store import NvStore
    store = NvStore(sys.argv[1])
    a, b = Config(), Config()
    a.set("accel-range", 4)
    b.set("accel-range", 16)
    for i in range(5):  # widen the image so a write takes a while
        b.tc_set("gyro", i, 0, 0, 1e-3 * (i + 1))
    print("ready", flush=True)
    i = 0
    while True:
        store.save(a if i % 2 else b)
        i += 1
""")


@pytest.mark.slow
def test_kill_mid_write_never_loses_the_store(tmp_path: Path) -> None:
    path = tmp_path / "ee.json"
    seen = set()
    for trial in range(12):
        proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], cwd=REPO, stdout=subprocess.PIPE,
                                env={**os.environ, "PYTHONPATH": str(REPO)})
        assert proc.stdout is not None and proc.stdout.readline().strip() == b"ready"
        time.sleep(0.05 + 0.013 * trial)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        proc.stdout.close()
        r = NvStore(path).load()
        assert r.status == "ok", r.message
        seen.add(r.config.raw["AccelRange"])
    assert seen <= {4, 16}
    assert not list(tmp_path.glob("*.corrupt-*"))


def test_taking_the_store_removes_the_temporaries_of_saves_cut_short(tmp_path: Path) -> None:
    """A kill inside write_atomically leaves its temporary file (tests/test_storm.py counts them): the next node to
    take the store deletes it, and nothing else."""
    store = NvStore(tmp_path / "ee.json")
    store.save(Config())
    stale = tmp_path / ".ee.json.k3x9_a1b.tmp"
    stale.write_bytes(b'{"format": 1, "crc')
    others = [tmp_path / ".other.json.abc.tmp", tmp_path / "ee.json.tmp", tmp_path / ".ee.json.notes"]
    for p in others:
        p.write_text("keep")
    store.acquire()
    try:
        assert not stale.exists() and all(p.exists() for p in others)
        assert store.load().status == "ok"
    finally:
        store.release()


# --- one node, one EEPROM -----------------------------------------------------------------------------------------
def test_the_default_store_is_the_nodes_own(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    from vimu.firmware_sim.store import default_path

    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path))
    a = default_path("udp_multicast", "239.74.163.2")
    assert a == default_path("udp_multicast", "239.74.163.2") and a.parent == tmp_path / "vimu"
    others = {default_path("udp_multicast", "239.74.163.3"), default_path("socketcan", "vcan0"),
              default_path("socketcan", "vcan1"), default_path("socketcan", "vcan0", "left"),
              default_path("socketcan", "vcan0", "right"), default_path("pcan", "PCAN_USBBUS1")}
    assert a not in others and len(others) == 6
    assert default_path("socketcan", "vcan0").name == "eeprom-socketcan-vcan0.json"
    assert default_path("socketcan", "vcan0", "left").name == "eeprom-socketcan-vcan0-left.json"
    assert "/" not in default_path("serial", "/dev/ttyUSB0").name
    # an MCU build's store is its own: a host configuration and a dsPIC one of the same bus never meet
    assert default_path("socketcan", "vcan0", build="host") == default_path("socketcan", "vcan0")
    builds = {default_path("socketcan", "vcan0", build=b) for b in ("host", "dspic33ep", "dspic33ep-opt", "stm32g4")}
    assert len(builds) == 4
    assert default_path("socketcan", "vcan0", build="dspic33ep").name == "eeprom-socketcan-vcan0@dspic33ep.json"
    assert default_path("socketcan", "vcan0", "dspic33ep") != default_path("socketcan", "vcan0", build="dspic33ep")
    assert default_path("socketcan", "vcan0", "left", "stm32g4").name == "eeprom-socketcan-vcan0-left@stm32g4.json"


def test_vimu_run_says_which_builds_configuration_it_runs(tmp_path: Path) -> None:
    """The start line names the store, the node's build and whose configuration runs: an MCU build on a store of
    its own by default; on a host image given with --config-store, its own defaults (and it says so)."""
    env = {**os.environ, "PYTHONPATH": str(REPO), "XDG_DATA_HOME": str(tmp_path)}

    def run(*argv: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "vimu", "run", "-i", "virtual", "-c", "bench", "--quiet",
                               "--duration", "0.2", "--virtual-time", *argv], env=env, cwd=REPO,
                              capture_output=True, text=True, timeout=120)

    host = tmp_path / "vimu" / "eeprom-virtual-bench.json"
    saved = Config()
    saved.set("gyro-range", 2000)
    NvStore(host).save(saved)
    r = run()
    assert r.returncode == 0, r.stderr
    assert f"vimu run: configuration store {host} (host build): the saved configuration of the host build " \
           f"loaded" in r.stderr
    r = run("--mcu", "dspic33ep")
    own = tmp_path / "vimu" / "eeprom-virtual-bench@dspic33ep.json"
    assert r.returncode == 0, r.stderr
    assert f"vimu run: configuration store {own} (dspic33ep build): nothing saved yet: the dspic33ep build's " \
           f"defaults" in r.stderr
    r = run("--mcu", "dspic33ep", "--config-store", str(host))
    assert r.returncode == 0, r.stderr
    assert f"configuration store {host} (dspic33ep build): it holds the host build's configuration, not this " \
           f"build's: the dspic33ep build's defaults" in r.stderr
    assert NvStore(host).load().config.raw["GyroRange"] == 2000 and not own.exists()  # nothing written


def _node(env: dict[str, str], *argv: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "vimu", "run", "-i", "virtual", "--quiet", *argv], cwd=REPO,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.slow
def test_a_second_node_on_the_same_store_is_refused(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO), "XDG_DATA_HOME": str(tmp_path)}
    first = _node(env, "-c", "bench-a", "--duration", "30")
    try:
        end = time.monotonic() + 20
        lock = tmp_path / "vimu" / "eeprom-virtual-bench-a.json.lock"
        while not (lock.exists() and lock.read_text().strip()) and time.monotonic() < end:
            assert first.poll() is None, first.communicate()
            time.sleep(0.02)
        second = subprocess.run(first.args, env=env, cwd=REPO, capture_output=True, text=True, timeout=60)
        assert second.returncode == 2, second
        lines = second.stderr.strip().splitlines()
        assert len(lines) == 1 and "is in use by another node" in lines[0] and f"pid {first.pid}" in lines[0], lines
        assert "--node-id" in lines[0]
        # another node ID, or another bus: a store of its own, and it runs
        other = subprocess.run([*first.args[:-2], "--duration", "0.3", "--node-id", "b"], env=env, cwd=REPO,
                               capture_output=True, text=True, timeout=60)
        assert other.returncode == 0, other.stderr
        assert f"configuration store {tmp_path / 'vimu' / 'eeprom-virtual-bench-a-b.json'}" in other.stderr
    finally:
        first.send_signal(signal.SIGTERM)
        out, err = first.communicate(timeout=20)
    assert first.returncode == 0, err
    assert f"vimu run: configuration store {tmp_path / 'vimu' / 'eeprom-virtual-bench-a.json'}" in err
