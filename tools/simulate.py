"""``vimu simulate``: software in the loop. The node's own sensor-read and filter code on the virtual clock, no bus.

Writes ``t,roll_est,pitch_est,yaw_est`` (plus ``roll_true,pitch_true,yaw_true`` when the truth is known) and prints
the roll and pitch RMS and max error after the 5 s convergence window.
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

from firmware_sim import filters, simulation
from firmware_sim.app import add_source_arguments, make_source
from firmware_sim.errors import TelemetryError
from firmware_sim.sensors.bmi160 import Bmi160Noise


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="run the firmware's sensor and filter code in virtual time (SIL)",
                       description=__doc__)
    add_source_arguments(p, required=True)
    p.add_argument("--filter", required=True, choices=list(filters.CODES), help="the filter the node runs")
    p.add_argument("--duration", type=float, metavar="S", help="seconds (default: the scenario's length)")
    p.add_argument("--no-noise", action="store_true", help="ideal sensors (still quantised)")
    p.add_argument("--out", type=Path, metavar="OUT.csv", help="the angles per cycle (required but with --batch)")
    p.add_argument("--batch", type=int, metavar="N",
                   help="Monte Carlo: N seeds of the board and the EKF in one numpy-vectorised pass (EKFs, scenarios)")
    p.add_argument("--plot", type=Path, metavar="OUT.png", help="true vs estimated roll and the error")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.set_defaults(func=main)


def write_csv(path: Path, result: simulation.SimResult) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        head = ["t", "roll_est", "pitch_est", "yaw_est"]
        if result.true is not None:
            head += ["roll_true", "pitch_true", "yaw_true"]
        w.writerow(head)
        for k in range(len(result.t)):
            row = [f"{result.t[k]:.2f}"] + [f"{v:.4f}" for v in result.est[k]]
            if result.true is not None:
                row += [f"{v:.4f}" for v in result.true[k]]
            w.writerow(row)


def plot(path: Path, result: simulation.SimResult, title: str) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:
        raise SystemExit("vimu simulate: error: --plot needs matplotlib (pip install 'vimu[plot]')") from exc
    fig, axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    axes[0].plot(result.t, result.est[:, 0], label="estimated roll", lw=1)
    if result.true is not None:
        axes[0].plot(result.t, result.true[:, 0], label="true roll", lw=1, ls="--")
        err = result.est[:, 0] - result.true[:, 0]
        axes[1].plot(result.t, err, lw=0.8, color="C3")
        axes[1].set_ylabel("roll error (deg)")
    axes[0].set_ylabel("roll (deg)")
    axes[0].legend(loc="upper right")
    axes[0].set_title(title)
    axes[1].set_xlabel("t (s)")
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main_batch(args: argparse.Namespace) -> int:
    from firmware_sim import batch, scenarios

    if args.telemetry is not None or args.filter not in batch.FILTERS or args.batch < 1:
        print("vimu simulate: error: --batch runs an EKF (ekf-gps, ekf-mag, ekf-gps-mag) on a --scenario, N >= 1",
              file=sys.stderr)
        return 2
    sc = scenarios.make(args.scenario, seed=args.seed)
    r = batch.monte_carlo(sc, args.filter, args.batch, args.duration, seed=args.seed,
                          noise=Bmi160Noise.none() if args.no_noise else None)
    out = {"filter": args.filter, "scenario": args.scenario, "seeds": args.batch, "steps": r.steps,
           "steps_per_s": r.steps_per_s}
    for name, arr in (("roll_rms", r.roll_rms), ("roll_max", r.roll_max), ("pitch_rms", r.pitch_rms)):
        out[name] = {"mean": float(arr.mean()), "p95": float(np.percentile(arr, 95)), "max": float(arr.max())}
    if args.json:
        print(json.dumps(out))
    else:
        print(f"{args.filter} on scenario {args.scenario}, {args.batch} seeds x {r.steps} cycles: roll RMS mean "
              f"{out['roll_rms']['mean']:.3f} p95 {out['roll_rms']['p95']:.3f} deg; roll max p95 "
              f"{out['roll_max']['p95']:.3f} worst {out['roll_max']['max']:.3f} deg; {r.steps_per_s:,.0f} filter steps/s")
    return 0


def main(args: argparse.Namespace) -> int:
    if args.batch is not None:
        return main_batch(args)
    if args.out is None:
        print("vimu simulate: error: --out OUT.csv is required", file=sys.stderr)
        return 2
    try:
        source = make_source(args)
    except (TelemetryError, OSError) as exc:
        print(f"vimu simulate: error: {exc}", file=sys.stderr)
        return 2
    duration = args.duration if args.duration is not None else (source.duration or 60.0)
    node = simulation.make_node(source, args.filter, seed=args.seed,
                                noise=Bmi160Noise.none() if args.no_noise else None, mag_field=args.mag_field,
                                gps_lean_degraded=args.gps_degraded, gps_sigma=0.0 if args.no_noise else 0.1,
                                mag_sigma=0.0 if args.no_noise else 0.3)
    progress = None
    bar = None
    cycles = int(round(duration / (node.scheduler.period_ns * 1e-9)))
    if cycles >= 20_000 and sys.stderr.isatty():
        try:
            from tqdm import tqdm

            bar = tqdm(total=cycles, unit="cycle", desc="simulate", file=sys.stderr)
            progress = bar.update
        except ImportError:
            pass
    result = simulation.run(node, duration, progress)
    if bar is not None:
        bar.close()
    write_csv(args.out, result)
    name = f"telemetry {args.telemetry}" if args.telemetry is not None else f"scenario {args.scenario}"
    if args.plot is not None:
        plot(args.plot, result, f"{args.filter} on {name}")
    metrics = result.metrics()
    metrics["cycles_per_s"] = result.cycles_per_s
    if args.json:
        print(json.dumps({"filter": args.filter, "source": name, "duration_s": duration, **metrics}))
    elif "roll_rms" in metrics:
        print(f"{args.filter} on {name}, {duration:g} s: roll RMS {metrics['roll_rms']:.3f} deg, max "
              f"{metrics['roll_max']:.3f} deg; pitch RMS {metrics['pitch_rms']:.3f} deg, max "
              f"{metrics['pitch_max']:.3f} deg (after {simulation.CONVERGENCE_S:g} s); fallback "
              f"{100 * metrics['fallback_share']:.1f} % of the time; {result.cycles_per_s:,.0f} cycles/s")
    else:
        print(f"{args.filter} on {name}, {duration:g} s: no truth to compare with; angles in {args.out}")
    return 0
