"""The first start with an empty kernel cache: how soon the node sends, and what the compile in the background does
to its cycle.

    python bench/bench_first_start.py [--rounds 3] [--group 239.74.X.Y] [--timeout 900] [--after 10] [--json]

A node (``python -m vimu run``) in another process on a udp_multicast group of its own (hop_limit=0), a receiver
here, NUMBA_CACHE_DIR a temporary directory of this run:

1. the first start (the cache empty, as after ``pip install``) until ``--after`` seconds after the switch: the
   time from the process' start to its first IMU_Accel frame (0x100), to the cache marked complete (the compile in
   the other process done) and to the line saying the node switched to the compiled kernels; the 0x100 period at
   the receiver (p50, p99, max) while the other process compiled, while this one loaded the kernels (a thread), and
   after the switch;
2. ``--rounds`` rounds of three starts, each stopped at its first frame: ``empty`` (a fresh empty cache), ``warm``
   (the cache step 1 filled) and ``numpy`` (``VIMU_JIT=0``: the filters' numpy code, numba not imported); their
   median times to the first frame and the ratios to the warm start's; and for ``--after`` seconds each, the
   period of a warm node and of a numpy node beside a busy loop (one CPU-bound process, as the compile is: the
   reference for step 1's).

Figures are printed, never asserted.
"""
from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from vimu.firmware_sim.bus import choose, open_bus

ROOT = Path(__file__).resolve().parents[1]

SWITCHED = "run the compiled kernels from cycle"


def _periods(stamps: list[float], a: float, b: float) -> dict[str, float]:
    """The 0x100 periods (ms) of the frames received in [a, b)."""
    t = np.array([s for s in stamps if a <= s < b])
    if len(t) < 3:
        return {"n": 0}
    p = np.diff(t) * 1e3
    return {"n": int(len(p)), "p50_ms": float(np.median(p)), "p99_ms": float(np.percentile(p, 99)),
            "max_ms": float(p.max())}


def start(group: str, env: dict[str, str], work: Path, name: str, after_s: float, timeout_s: float,
          complete: Path | None = None) -> dict[str, Any]:
    """One node's start: the times of its events (s from its process' start) and its periods in each phase."""
    log_path = work / f"{name}.log"
    with open_bus(choose("udp_multicast", group)) as bus, open(log_path, "w") as log:
        t0 = time.time()
        proc = subprocess.Popen([sys.executable, "-m", "vimu", "run", "-i", "udp_multicast", "-c", group,
                                 "--config-store", str(work / f"{name}.json"), "--quiet"], cwd=ROOT, env=env,
                                stdout=subprocess.DEVNULL, stderr=log)
        stamps: list[float] = []
        ev: dict[str, float] = {}
        end = t0 + timeout_s
        try:
            while time.time() < end and proc.poll() is None:
                m = bus.recv(0.05)
                if m is not None and m.arbitration_id == 0x100:
                    stamps.append(m.timestamp)
                    ev.setdefault("first_frame", m.timestamp)
                if complete is not None and "complete" not in ev and complete.exists():
                    ev["complete"] = time.time()
                if complete is not None and "switched" not in ev and SWITCHED in log_path.read_text():
                    ev["switched"] = time.time()
                last = ev.get("switched") if complete is not None else ev.get("first_frame")
                if last is not None and time.time() - last >= after_s:
                    break
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(30)
    out: dict[str, Any] = {k: round(v - t0, 3) for k, v in ev.items()}
    first = ev.get("first_frame", end)
    if complete is None:
        out["period"] = _periods(stamps, first, end)
    else:
        c, s = ev.get("complete", end), ev.get("switched", end)
        out["period_compiling"] = _periods(stamps, first, c)
        out["period_loading"] = _periods(stamps, c, s)
        out["period_after"] = _periods(stamps, s, end)
    out["log"] = [line for line in log_path.read_text().splitlines() if "kernels" in line]
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=3, help="rounds of the three first-frame starts (default 3)")
    p.add_argument("--group", default=f"239.74.{random.randint(164, 243)}.{random.randint(1, 250)}",
                   help="the udp_multicast group of the node (default: a random one of 239.74.164-243.x)")
    p.add_argument("--timeout", type=float, default=900.0, help="give up on a start after this many seconds")
    p.add_argument("--after", type=float, default=10.0, help="seconds measured after the switch, and of the warm "
                                                             "node's period (default 10)")
    p.add_argument("--json", action="store_true", help="print JSON only")
    args = p.parse_args()
    with tempfile.TemporaryDirectory(prefix="vimu-first-start-") as tmp:
        work = Path(tmp)
        env = {**os.environ, "PYTHONPATH": str(ROOT), "NUMBA_CACHE_DIR": str(work / "numba")}
        env.pop("VIMU_JIT", None)
        complete = Path(subprocess.run([sys.executable, "-c", "from vimu.firmware_sim import kernels; "
                                        "print(kernels.cache_dir())"], env=env, capture_output=True, text=True,
                                       check=True).stdout.strip()) / "complete"
        res: dict[str, Any] = {"group": args.group, "load_1min_at_start": os.getloadavg()[0]}
        res["first_start"] = start(args.group, env, work, "first", args.after, args.timeout, complete)
        envs = {"warm": env, "numpy": {**env, "VIMU_JIT": "0"}}
        firsts: dict[str, list[float]] = {"empty": [], "warm": [], "numpy": []}
        for k in range(args.rounds):
            envs["empty"] = {**env, "NUMBA_CACHE_DIR": str(work / f"empty-{k}")}
            for name in firsts:
                r = start(args.group, envs[name], work, f"{name}-{k}", 0.0, args.timeout)
                firsts[name].append(r.get("first_frame", float("nan")))
        res["warm_period"] = start(args.group, env, work, "warm-period", args.after, args.timeout)["period"]
        # the reference for the period during the compile: the numpy code beside one CPU-bound process
        hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
        try:
            res["numpy_beside_a_busy_loop_period"] = start(args.group, envs["numpy"], work, "numpy-hog", args.after,
                                                           args.timeout)["period"]
        finally:
            hog.kill()
            hog.wait()
        res["load_1min_at_end"] = os.getloadavg()[0]
    res["first_frame_s"] = {name: v for name, v in firsts.items()}
    med = {name: float(np.median(v)) for name, v in firsts.items()}
    res["first_frame_median_s"] = med
    res["first_frame_ratio_to_warm"] = {name: round(med[name] / med["warm"], 2) for name in ("empty", "numpy")}
    if args.json:
        print(json.dumps(res))
        return 0
    print(f"load (1 min) {res['load_1min_at_start']:.1f} at the start, {res['load_1min_at_end']:.1f} at the end")
    r = res["first_start"]
    print("first start, empty cache: " + ", ".join(f"{k} {r[k]:.2f} s" for k in ("first_frame", "complete",
                                                                                  "switched") if k in r))
    rows = [(f"  {phase.removeprefix('period_')}", r[phase]) for phase in ("period_compiling", "period_loading",
                                                                           "period_after")]
    for label, q in rows + [("warm node", res["warm_period"]),
                            ("numpy node beside a busy loop", res["numpy_beside_a_busy_loop_period"])]:
        if q["n"]:
            print(f"{label:30s} period n {q['n']:5d}  p50 {q['p50_ms']:.3f}  p99 {q['p99_ms']:.3f}  max "
                  f"{q['max_ms']:.1f} ms")
    for name, v in firsts.items():
        ratio = "" if name == "warm" else f"  ({res['first_frame_ratio_to_warm'][name]:.2f}x the warm start's)"
        print(f"first frame {name:5s} median {med[name]:.2f} s of {', '.join(f'{x:.2f}' for x in v)}{ratio}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
