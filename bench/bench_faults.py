"""What the node does about each injected fault: its flags, its fallback, the estimate's deviation and its recovery.

    python bench/bench_faults.py [--filter ekf-gps-mag] [--scenario ride] [--starts 20,35,50,65] [--duration 10]
                                 [--json]

For every fault kind the same ride runs twice in virtual time, with the fault and without (the faults draw from a
random stream of their own: the two runs differ by the fault alone), the node sending its frames to a sink. Per
kind: the IMU_Health / IMU_Status / IMU_Angles / SIM_HostStatus flags seen while the fault acts, the share of cycles
in fallback, the largest roll deviation from the fault-free run during the fault and after it, and the recovery:
how long after the fault ends the roll stays within 1 deg of the fault-free run (for 1 s). The fault starts at each
of ``--starts`` in turn (the ride is in another phase at each: a straight, a corner); the table gives the worst of
them. Figures only.
"""
from __future__ import annotations

import argparse
import json
import sys
from typing import Any

import numpy as np


import can

from vimu.firmware_sim import scenarios

from vimu.analysis import simulation
from vimu.firmware_sim.faults import KINDS, Fault, FaultPlan
from vimu.firmware_sim.frames import Frames

FLAGS = {"IMU_Health": ("AccelStuck", "GyroStuck", "AccelSaturated", "GyroSaturated", "ErrSensorRead",
                        "ErrRxOverflow", "GpsLost", "GpsRejected"),
         "IMU_Status": ("FallbackActive", "ErrSendFailed"),
         "IMU_Mag": ("MagDisturbed",), "IMU_Angles": ("AngleFallback",)}
COUNTERS = {"IMU_Health": ("TxFailCount", "SensorReadErrors"), "SIM_HostStatus": ("HostStallCount",),
            "IMU_Status": ("OverrunCount",)}
#: a value for the kinds whose default makes no visible fault on a ride (a stuck gyro reads the ride's own rate)
VALUES: dict[str, float | None] = {"accel-stuck": None, "gyro-stuck": None}
TOLERANCE_DEG = 1.0
HOLD_S = 1.0


def run(kind: str | None, filter_name: str, scenario: str, start: float, duration: float, total: float,
        seed: int = 0) -> dict[str, Any]:
    frames = Frames()
    faults = []
    if kind is not None:
        one_cycle = kind.endswith("-spike") or kind == "clock-stall"
        faults.append(Fault(kind, start, 0.0 if one_cycle else duration, "", VALUES.get(kind, None)))
    node = simulation.make_node(scenarios.make(scenario, seed=seed), filter_name, seed=seed, transmit=True,
                                faults=FaultPlan(faults, seed=seed))
    seen: dict[str, set[float]] = {}
    counts: dict[str, int] = {}
    window = (start, start + max(duration, 1.0) + 1.0)
    ids = {frames.frame_id(n): n for n in set(FLAGS) | set(COUNTERS)}

    def sink(msg: can.Message) -> None:
        name = ids.get(msg.arbitration_id)
        if name is None:
            return
        t = (node.clock.now_ns() - node.t0_ns) * 1e-9
        d = frames.decode(msg, decode_choices=False)
        if d is None:
            return
        if window[0] <= t <= window[1]:
            for sig in FLAGS.get(name, ()):
                if d.signals[sig]:
                    seen.setdefault(sig, set()).add(round(t, 2))
            if name == "IMU_Angles" and not d.signals["AngleValid"]:
                seen.setdefault("AngleValid=0", set()).add(round(t, 2))
        for sig in COUNTERS.get(name, ()):
            counts[sig] = int(d.signals[sig])

    node.sink = sink
    res = simulation.run(node, total)
    return {"t": res.t, "roll": res.est[:, 0], "fallback": res.fallback, "flags": seen, "counts": counts,
            "true": None if res.true is None else res.true[:, 0]}


def compare(base: dict[str, Any], fault: dict[str, Any], start: float, end: float) -> dict[str, Any]:
    t = fault["t"]
    n = len(t)
    # by time, not by cycle: a stall skips cycles (the grid goes on), the fault-free run has them
    dev = np.abs((fault["roll"] - np.interp(t, base["t"], np.unwrap(base["roll"], period=360.0)) + 180.0) % 360.0
                 - 180.0)
    during = (t >= start) & (t < max(end, start + 0.02))
    after = t >= end
    recovery = None
    if after.any():
        bad = np.nonzero(after & (dev > TOLERANCE_DEG))[0]
        last_bad = t[bad[-1]] if len(bad) else end
        recovery = max(0.0, float(last_bad - end)) if last_bad + HOLD_S <= t[-1] else None
    return {"dev_during_deg": float(dev[during].max()) if during.any() else 0.0,
            "dev_after_deg": float(dev[after & (t < end + 5.0)].max()) if after.any() else 0.0,
            "recovery_s": recovery, "fallback_share_during": float(np.mean(fault["fallback"][:n][during]))
            if during.any() else 0.0,
            "flags": {k: min(v) - start for k, v in sorted(fault["flags"].items())}, "counts": fault["counts"]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--filter", default="ekf-gps-mag")
    p.add_argument("--scenario", default="ride")
    p.add_argument("--starts", type=lambda t: [float(v) for v in t.split(",")], default=[20.0, 35.0, 50.0, 65.0])
    p.add_argument("--duration", type=float, default=10.0)
    p.add_argument("--after", type=float, default=30.0, help="seconds run after the fault ends")
    p.add_argument("--kinds", nargs="*", default=list(KINDS))
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    total = max(args.starts) + args.duration + args.after
    rows: dict[str, dict[str, Any]] = {}
    base_flags: set[str] = set()
    jobs = [(kind, start) for kind in args.kinds for start in args.starts]
    bases = {}
    for start in args.starts:
        bases[start] = run(None, args.filter, args.scenario, start, args.duration, total)
        base_flags |= set(bases[start]["flags"])
    for i, (kind, start) in enumerate(jobs, 1):
        print(f"[{i}/{len(jobs)}] {kind} at {start:g} s", file=sys.stderr, flush=True)
        one_cycle = kind.endswith("-spike") or kind == "clock-stall"
        end = start + (0.0 if one_cycle else args.duration)
        r = compare(bases[start], run(kind, args.filter, args.scenario, start, args.duration, total), start, end)
        if kind not in rows:
            rows[kind] = {**r, "recoveries_s": [r["recovery_s"]]}
            continue
        w = rows[kind]
        w["recoveries_s"].append(r["recovery_s"])
        for key in ("dev_during_deg", "dev_after_deg", "fallback_share_during"):
            w[key] = max(w[key], r[key])
        w["recovery_s"] = None if None in w["recoveries_s"] else max(w["recoveries_s"])
        for flag, t in r["flags"].items():
            w["flags"][flag] = min(w["flags"].get(flag, t), t)
        for c, v in r["counts"].items():
            w["counts"][c] = max(w["counts"].get(c, 0), v)
    base_flags = sorted(base_flags)
    if args.json:
        print(json.dumps({"filter": args.filter, "scenario": args.scenario, "starts_s": args.starts,
                          "duration_s": args.duration, "flags_without_fault": base_flags, "kinds": rows}))
        return 0
    print(f"{args.filter} on the {args.scenario}, the fault at {', '.join(f'{v:g}' for v in args.starts)} s in turn "
          f"for {args.duration:g} s (spikes and the stall: one cycle), the worst of them; flags the fault-free run "
          f"raises in the same windows: {', '.join(base_flags) or 'none'}")
    print("| fault | flags (first, s after the start) | counters at the end | fallback during | roll dev during / "
          "5 s after (deg) | recovery (s) |")
    print("|---|---|---|---|---|---|")
    for kind, r in rows.items():
        flags = ", ".join(f"{k} {v:.2f}" for k, v in r["flags"].items() if k not in base_flags) or "-"
        rec = f"> {args.after:g}" if r["recovery_s"] is None else f"{r['recovery_s']:.2f}"
        counts = ", ".join(f"{k} {v}" for k, v in r["counts"].items() if v) or "-"
        print(f"| {kind} | {flags} | {counts} | {100 * r['fallback_share_during']:.0f} % | {r['dev_during_deg']:.2f} "
              f"/ {r['dev_after_deg']:.2f} | {rec} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
