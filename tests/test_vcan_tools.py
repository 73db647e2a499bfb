"""The command line on a real SocketCAN vcan0 (the VM suite, marker ``vcan``): ``vimu monitor`` and ``vimu config``
against the node on vcan0, and candump checks ``vimu send``. Run by ``.ci/vcan-tests``."""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys

import pytest

from test_vcan import (REPO, Candump, StartFn, no_process_outlives_the_test, slack, start, stop_both,  # noqa: F401
                       vcan0)  # noqa: F401  (fixtures)

pytestmark = pytest.mark.vcan
CLI_TIMEOUT_S = 120.0
#: the HIL report's worst roll error on the host (the complementary filter: 0.3-0.4 deg there), with room
HIL_MAX_DEG = 4.0


def vimu(*args: str) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}  # the embedded default: vcan0
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH", "")) if p)
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    return subprocess.run([sys.executable, "-m", "vimu", *args], capture_output=True, text=True, env=env,
                          cwd=REPO, timeout=CLI_TIMEOUT_S)


def test_monitor_and_config_against_the_node_on_vcan0(start: StartFn) -> None:
    """`vimu monitor` against the node on vcan0 reports what candump sees: for each of the three IDs its count and
    its mean, shortest and longest cycle are those of as many consecutive frames in candump's log, ending in the
    frame it shows (the same kernel timestamps, to the rounding of the JSON). How far the node keeps its 10 ms in
    the VM is test_output_frames_every_10ms_and_decode's to check; here the monitor is held to the bus, exactly."""
    ids = (0x100, 0x101, 0x102)
    dump, node = start([f"{fid:03X}:7FF" for fid in ids])
    # the IDs asked for only (SocketCAN's kernel filters the rest: the monitor wakes for 300 frames a second, not 550,
    # on the VM's emulated CPUs that it shares with the node)
    r = vimu("monitor", "--duration", "3", "--json", "--id-filter", "100-102")
    assert r.returncode == 0, r.stderr
    assert {row["id"] for row in json.loads(r.stdout)} == set(ids), r.stdout
    assert "socketcan channel vcan0" in r.stderr
    rows = {row["id"]: row for row in json.loads(r.stdout)}
    assert rows[0x100]["signals"]["AccelZ"] == pytest.approx(-1.0, abs=0.05)
    r = vimu("config", "get", "accel-range")
    assert r.returncode == 0 and r.stdout.strip() == "accel-range = 8g", r.stderr
    r = vimu("config", "set", "accel-range", "4g")
    assert r.returncode == 0 and r.stdout.strip() == "accel-range = 4g", r.stderr
    assert vimu("config", "get", "accel-range").stdout.strip() == "accel-range = 4g"
    frames = stop_both(dump, node)
    for fid, name in zip(ids, ("IMU_Accel", "IMU_Gyro", "IMU_Angles")):
        row = rows[fid]
        assert row["name"] == name and row["count"] > 100, row
        off = candump_run_mismatch_ms(row, [f for f in frames if f.can_id == fid])
        print(f"vimu monitor 0x{fid:03X}: {row['count']} frames, cycle {row['cycle_ms']} ms "
              f"({row['cycle_ms_min']}-{row['cycle_ms_max']}); off candump's by {off:.4f} ms")
        # the same kernel stamps: candump's log truncates them to 1 us (a gap < 1 us off), the JSON rounds to 1 us
        # (0.5 us off): under 1.5 us apart
        assert slack(f"vimu monitor's 0x{fid:03X} off candump's run", off, hi=0.002) >= 0, row


def candump_run_mismatch_ms(row: dict, got: list) -> float:  # type: ignore[type-arg]
    """The smallest difference (ms) between the monitor's row (mean, shortest and longest cycle) and a run of as
    many consecutive frames of candump's that ends in a frame with the row's data; inf when there is none."""
    n, best = row["count"], float("inf")
    for j, f in enumerate(got):
        if j < n - 1 or f.data.hex() != row["data"]:
            continue
        ts = [g.t * 1e3 for g in got[j - n + 1:j + 1]]
        gaps = [b - a for a, b in zip(ts, ts[1:])]
        best = min(best, max(abs((ts[-1] - ts[0]) / (n - 1) - row["cycle_ms"]), abs(min(gaps) - row["cycle_ms_min"]),
                             abs(max(gaps) - row["cycle_ms_max"])))
    return best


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
    # the node and `vimu pil` (its reference model and codec in Python) share the VM's two emulated CPUs: a cycle
    # that finds no new step is late, steps a stretched cycle skipped are not answered (146-150 of 300 measured)
    assert rep["steps_sent"] == 300
    assert slack("real-time steps answered / sent", rep["steps_answered"] / rep["steps_sent"], 0.4, unit="") > 0
    assert vimu("config", "get", "mode").stdout.strip() == "mode = normal"
    stop_both(dump, node)


def test_vimu_hil_three_processes_on_vcan0(vcan0: str, tmp_path) -> None:  # type: ignore[no-untyped-def]
    """The thesis' HIL bench on a real SocketCAN bus: `vimu hil` starts the rig, the GPS node and the IMU node as
    three processes on vcan0 and records 60 s of the rig's sweeps; candump sees the rig at 100 Hz and the GPS at
    10 Hz in its own timestamps, and the report from the recording holds (the roll error, the latency, no frames
    lost to speak of). The IMU node runs the complementary filter: the cheapest, as four Python processes share the
    VM's two emulated CPUs here (the EKF's cycle alone takes 8 ms of them; each filter's HIL figures are
    tests/test_hil.py's, on the host), and the recorder takes only the frames the report reads (--id-filter: the
    kernel drops the IMU's other 450 a second before it wakes)."""
    from test_vcan import decoded, ids_at, median_period_s

    dump = Candump(tmp_path / "candump.log", ["6A0:7FF", "6B0:7FF", "102:7FF"])
    out = tmp_path / "out"
    try:
        proc = subprocess.run([sys.executable, "-m", "vimu", "hil", "--filter", "cf", "--duration", "60",
                               "--settle", "5", "--json", "--out", str(out), "--no-plot", "--id-filter", "102"],
                              capture_output=True, text=True, cwd=REPO, timeout=400,
                              env={**{k: v for k, v in os.environ.items() if not k.startswith("CAN_")},
                                   "PYTHONPATH": str(REPO), "PYTHONDONTWRITEBYTECODE": "1"})
    finally:
        frames = dump.stop()
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "socketcan channel vcan0" in proc.stderr
    rep = json.loads(proc.stdout)["reports"][0]
    rig, gps = ids_at(frames, 0x6A0), ids_at(frames, 0x6B0)
    print(f"HIL on vcan0: {json.dumps({k: rep[k] for k in ('rms_deg', 'max_deg', 'p99_deg', 'latency_ms', 'lost')})}")
    assert slack("the rig's median period", median_period_s(rig) * 1e3, 9.0, 11.0) >= 0
    assert slack("the GPS's median period", median_period_s(gps) * 1e3, 90.0, 110.0) >= 0
    # the VM's emulated CPUs run four Python processes here (rig, GPS, IMU, the recorder): the IMU node's cycles
    # stretch (40-75 % of the rig's rate measured); every one of its cycles is in the recording (its angle frames
    # recorded, or counted lost by AngleCounter, against the cycles it counted itself), and it ran at 30 Hz or more
    assert rep["rig_frames"] > 6000 and rep["gps_frames"] > 600, rep
    m = re.search(r"stopped after (\d+) cycles \((\d+\.\d+) s\)", (out / "imu-cf.log").read_text(errors="replace"))
    assert m is not None, (out / "imu-cf.log").read_text(errors="replace")[-2000:]
    print(f"HIL on vcan0: the IMU node ran {m[1]} cycles in {m[2]} s; {rep['imu_frames']} angle frames recorded")
    assert slack("IMU angle frames recorded or counted lost / the IMU node's cycles",
                 (rep["imu_frames"] + rep["lost"]["imu"]) / int(m[1]), 0.98, 1.02, unit="") >= 0, rep
    assert slack("IMU frames per rig frame", rep["imu_frames"] / rep["rig_frames"], 0.3, unit="") > 0, rep
    assert slack("frames lost per rig frame", sum(rep["lost"].values()) / rep["rig_frames"], hi=0.01, unit="") > 0
    assert rep["compared"] > 1500, rep
    assert slack("roll error RMS", rep["rms_deg"], hi=1.5, unit="deg") > 0, rep
    # the worst error, bounded by the host's 4 deg plus what the IMU node's worst lateness in the VM explains: the
    # rig's fastest rate times the oldest an angle frame can be, the longest gap between them while the rig ran plus
    # the cycle whose readings it carries (measured, not assumed: a wrong sign or an offset still fails)
    running = [(t, s) for t, s in decoded(frames, 0x6A0) if int(s["RigRunning"])]
    rate_max = max(abs(float(s["RigRate"])) for _, s in running)
    t0, t1 = running[0][0], running[-1][0]
    imu = [f.t for f in ids_at(frames, 0x102) if t0 <= f.t <= t1]
    gap_s = max(b - a for a, b in zip(imu, imu[1:]))
    print(f"HIL on vcan0: the rig at up to {rate_max:.0f} deg/s, the IMU's longest gap {gap_s * 1e3:.0f} ms")
    assert slack("roll error max", rep["max_deg"], hi=HIL_MAX_DEG + rate_max * (gap_s + 0.010), unit="deg") > 0, rep
    assert slack("latency", rep["latency_ms"], -30.0, 60.0) >= 0, rep
