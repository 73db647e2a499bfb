"""What the node does about each injected fault: its flags, its fallback, the estimate's deviation and its recovery.

    python bench/bench_faults.py [--filter ekf-gps-mag] [--scenario ride] [--start 30] [--duration 10] [--json]

For every fault kind the same ride runs twice in virtual time, with the fault and without (the faults draw from a
random stream of their own: the two runs differ by the fault alone), the node sending its frames to a sink. Per
kind: the IMU_Health / IMU_Status / IMU_Angles / SIM_HostStatus flags seen while the fault acts, the share of cycles
in fallback, the largest roll deviation from the fault-free run during the fault and after it, and the recovery:
how long after the fault ends the roll stays within 1 deg of the fault-free run (for 1 s). Figures only.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import can  # noqa: E402

from firmware_sim import scenarios, simulation  # noqa: E402
from firmware_sim.faults import KINDS, Fault, FaultPlan  # noqa: E402
from firmware_sim.frames import Frames  # noqa: E402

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
    p.add_argument("--start", type=float, default=30.0)
    p.add_argument("--duration", type=float, default=10.0)
    p.add_argument("--after", type=float, default=30.0, help="seconds run after the fault ends")
    p.add_argument("--kinds", nargs="*", default=list(KINDS))
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    total = args.start + args.duration + args.after
    base = run(None, args.filter, args.scenario, args.start, args.duration, total)
    rows = {}
    for i, kind in enumerate(args.kinds, 1):
        print(f"[{i}/{len(args.kinds)}] {kind}", file=sys.stderr, flush=True)
        one_cycle = kind.endswith("-spike") or kind == "clock-stall"
        end = args.start + (0.0 if one_cycle else args.duration)
        rows[kind] = compare(base, run(kind, args.filter, args.scenario, args.start, args.duration, total),
                             args.start, end)
    base_flags = sorted(base["flags"])
    if args.json:
        print(json.dumps({"filter": args.filter, "scenario": args.scenario, "start_s": args.start,
                          "duration_s": args.duration, "flags_without_fault": base_flags, "kinds": rows}))
        return 0
    print(f"{args.filter} on the {args.scenario}, fault at {args.start:g} s for {args.duration:g} s (spikes and the "
          f"stall: one cycle); flags the fault-free run raises in the same window: {', '.join(base_flags) or 'none'}")
    print("| fault | flags (first, s after the start) | fallback during | roll dev during / 5 s after (deg) | "
          "recovery (s) |")
    print("|---|---|---|---|---|")
    for kind, r in rows.items():
        flags = ", ".join(f"{k} {v:.2f}" for k, v in r["flags"].items() if k not in base_flags) or "-"
        rec = "never" if r["recovery_s"] is None else f"{r['recovery_s']:.2f}"
        print(f"| {kind} | {flags} | {100 * r['fallback_share_during']:.0f} % | {r['dev_during_deg']:.2f} / "
              f"{r['dev_after_deg']:.2f} | {rec} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
