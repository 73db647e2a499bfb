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

from firmware_sim.config import Config
from firmware_sim.store import NvStore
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
    from firmware_sim.config import Config
    from firmware_sim.store import NvStore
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
