"""The command line on a real SocketCAN vcan0 (the VM suite, marker ``vcan``): ``vimu monitor`` and ``vimu config``
against the node on vcan0, and candump checks ``vimu send``. Run by ``.ci/vcan-tests``."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from test_vcan import REPO, Candump, StartFn, start, stop_both, vcan0  # noqa: F401  (fixtures)

pytestmark = pytest.mark.vcan
CLI_TIMEOUT_S = 120.0


def vimu(*args: str) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}  # the embedded default: vcan0
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH", "")) if p)
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    return subprocess.run([sys.executable, "-m", "tools.cli", *args], capture_output=True, text=True, env=env,
                          cwd=REPO, timeout=CLI_TIMEOUT_S)


def test_monitor_and_config_against_the_node_on_vcan0(start: StartFn) -> None:
    dump, node = start(["100:7FF"])
    r = vimu("monitor", "--duration", "3", "--json")
    assert r.returncode == 0, r.stderr
    assert "socketcan channel vcan0" in r.stderr
    rows = {row["id"]: row for row in json.loads(r.stdout)}
    for fid, name in ((0x100, "IMU_Accel"), (0x101, "IMU_Gyro"), (0x102, "IMU_Angles")):
        assert rows[fid]["name"] == name
        assert rows[fid]["cycle_ms"] == pytest.approx(10.0, abs=1.0), rows[fid]
    assert rows[0x100]["signals"]["AccelZ"] == pytest.approx(-1.0, abs=0.05)
    r = vimu("config", "get", "accel-range")
    assert r.returncode == 0 and r.stdout.strip() == "accel-range = 8g", r.stderr
    r = vimu("config", "set", "accel-range", "4g")
    assert r.returncode == 0 and r.stdout.strip() == "accel-range = 4g", r.stderr
    assert vimu("config", "get", "accel-range").stdout.strip() == "accel-range = 4g"
    stop_both(dump, node)


def test_candump_sees_what_vimu_send_sends(vcan0: str, tmp_path) -> None:  # type: ignore[no-untyped-def]
    dump = Candump(tmp_path / "candump.log", ["123:7FF", "12345678:1FFFFFFF"])
    try:
        r = vimu("send", "123#DE.AD.BE.EF")
        assert r.returncode == 0, r.stderr
        r = vimu("send", "12345678#0102")
        assert r.returncode == 0, r.stderr
        f1 = dump.wait_for("123#DEADBEEF", lambda f: f.can_id == 0x123, 10.0)
        assert f1.data == bytes.fromhex("DEADBEEF")
    finally:
        frames = dump.stop()
    assert [f.can_id for f in frames if f.can_id == 0x123] == [0x123]


def test_vimu_pil_against_the_node_on_vcan0(start: StartFn, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """``vimu pil`` (lockstep, then real time) against the node in another process, both on vcan0 by default."""
    dump, node = start(["100:7FF"])
    import importlib.util

    if importlib.util.find_spec("matplotlib") is None:  # the VM image has no plot extra: --out says so, sends nothing
        r = vimu("pil", "--scenario", "sine", "--filter", "ekf-gps", "--out", str(tmp_path / "pil"))
        assert r.returncode == 2 and "needs matplotlib" in r.stderr, r.stdout + r.stderr
    r = vimu("pil", "--scenario", "sine", "--filter", "ekf-gps", "--duration", "3", "--json")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "socketcan channel vcan0" in r.stderr
    rep = json.loads(r.stdout)
    print("vimu pil lockstep on vcan0:", rep["steps_per_s"], "steps/s, deviation", rep["deviation_deg"])
    assert rep["steps_sent"] == rep["steps_answered"] == 300 and rep["steps_lost"] == 0
    assert 0 < max(v["max"] for v in rep["deviation_deg"].values()) < 1e-5
    # real time in the emulated VM: the node and the host each need several ms per step; inputs come late, the
    # report says so, the node keeps running
    r = vimu("pil", "--scenario", "sine", "--filter", "cf", "--realtime", "--duration", "3", "--tolerance", "30",
             "--json")
    assert r.returncode == 0, r.stdout + r.stderr
    rep = json.loads(r.stdout)
    print("vimu pil real time on vcan0:", rep["inputs_late"], "late of", rep["steps_sent"])
    assert rep["steps_sent"] == 300 and rep["steps_answered"] > 150
    assert vimu("config", "get", "mode").stdout.strip() == "mode = normal"
    stop_both(dump, node)


def test_vimu_hil_three_processes_on_vcan0(vcan0: str, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """The thesis' HIL bench on a real SocketCAN bus: `vimu hil` starts the rig, the GPS node and the IMU node as
    three processes on vcan0 and records 60 s of the rig's sweeps; candump sees the rig at 100 Hz and the GPS at
    10 Hz in its own timestamps, and the report from the recording holds (the roll error, the latency, no frames
    lost to speak of)."""
    from test_vcan import ids_at, median_period_s

    dump = Candump(tmp_path / "candump.log", ["6A0:7FF", "6B0:7FF", "102:7FF"])
    out = tmp_path / "out"
    try:
        proc = subprocess.run([sys.executable, "-m", "tools.cli", "hil", "--filter", "ekf-mag", "--duration", "60",
                               "--settle", "5", "--json", "--out", str(out), "--no-plot"], capture_output=True,
                              text=True, cwd=REPO, timeout=400,
                              env={**{k: v for k, v in os.environ.items() if not k.startswith("CAN_")},
                                   "PYTHONPATH": str(REPO), "PYTHONDONTWRITEBYTECODE": "1"})
    finally:
        frames = dump.stop()
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "socketcan channel vcan0" in proc.stderr
    rep = json.loads(proc.stdout)["reports"][0]
    rig, gps = ids_at(frames, 0x6A0), ids_at(frames, 0x6B0)
    assert median_period_s(rig) == pytest.approx(0.010, rel=0.1) and median_period_s(gps) == pytest.approx(0.100, rel=0.1)
    # the VM's emulated CPU is ~14x slower and runs four Python processes here (rig, GPS, IMU, the recorder): the IMU
    # node's cycles may stretch beyond 10 ms (its own overruns, in its status), what the report then measures
    assert rep["rig_frames"] > 6000 and rep["imu_frames"] > 0.5 * rep["rig_frames"] and rep["gps_frames"] > 600, rep
    assert sum(rep["lost"].values()) < 0.01 * rep["rig_frames"]
    assert rep["compared"] > 2500 and rep["rms_deg"] < 1.5 and rep["max_deg"] < 4.0, rep
    assert -30.0 <= rep["latency_ms"] <= 60.0, rep
    print(f"HIL on vcan0: {json.dumps({k: rep[k] for k in ('rms_deg', 'max_deg', 'p99_deg', 'latency_ms', 'lost')})}")
