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
from typing import TYPE_CHECKING, Any

import numpy as np

from vimu.firmware_sim import filters, mcu
from vimu.tools import argtypes

from vimu.analysis import simulation
from vimu.firmware_sim.assembly import WorldOptions, apply_settings, fault_plan, make_board, make_source
from vimu.firmware_sim.config import Config
from vimu.firmware_sim.sensors.bmi160 import Bmi160Noise, range_advice
from vimu.tools.canutils import BadInput
from vimu.tools.common import add_out_argument
from vimu.tools.nodeargs import add_config_arguments, add_mcu_arguments, add_source_arguments

if TYPE_CHECKING:
    from vimu.analysis.batch import MonteCarloResult


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="run the firmware's sensor and filter code in virtual time (SIL)",
                       description=__doc__)
    add_source_arguments(p, required=True)
    add_config_arguments(p)
    p.add_argument("--filter", choices=list(filters.CODES),
                   help="the filter the node runs (default: the firmware build's, --mcu's, or --set filter=NAME)")
    add_mcu_arguments(p)
    p.add_argument("--duration", type=argtypes.positive_seconds, metavar="S",
                   help="seconds (default: the scenario's nominal length, one lap; the scenario goes on past it)")
    add_out_argument(p, "OUT.csv", "the angles per cycle (required); with --batch one row of figures per seed",
                     type=Path)
    p.add_argument("--batch", type=argtypes.count(1), metavar="N",
                   help="Monte Carlo: N seeds of the board and the EKF in one numpy-vectorised pass (EKFs, scenarios)")
    p.add_argument("--plot", type=Path, metavar="OUT.png",
                   help="true vs estimated roll and the error; with --batch histograms of the figures over the seeds")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.set_defaults(func=main)


def clipped_ranges(source: object, config: Config) -> list[str]:
    """For a recording (``--telemetry``): a warning per sensor whose readings go beyond the configured range, which
    the BMI160 clips them to (and the filters then integrate a wrong rate), with the ``--set`` that replays them, as
    ``vimu telemetry import`` says it."""
    out = []
    for kind, readings in (("accel", getattr(source, "accel_g", None)), ("gyro", getattr(source, "gyro_dps", None))):
        if readings is not None and len(readings):
            text, _ = range_advice(kind, float(np.max(np.abs(readings))), int(config.value(f"{kind}-range")))
            if text is not None:
                out.append(text)
    return out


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


def _pyplot() -> Any:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise BadInput("--plot needs matplotlib, which is not installed (pip install 'vimu[plot]')") from None
    return plt


def plot(path: Path, result: simulation.SimResult, title: str) -> None:
    plt = _pyplot()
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


def _round(value: float, digits: int = 4) -> float:
    """A figure for JSON at the resolution it means (1e-4 deg for angles): no 0.30000000000000004."""
    return round(float(value), digits)


def _check_output(path: Path | None, option: str) -> None:
    if path is not None and not path.resolve().parent.is_dir():
        raise BadInput(f"{option} {path}: no directory {path.parent}")


def write_batch_csv(path: Path, r: MonteCarloResult) -> None:
    """One row per seed of the Monte Carlo run: its index and its roll RMS, roll max and pitch RMS (deg)."""
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["seed", "roll_rms", "roll_max", "pitch_rms"])
        for k in range(r.n_seeds):
            w.writerow([k, f"{r.roll_rms[k]:.4f}", f"{r.roll_max[k]:.4f}", f"{r.pitch_rms[k]:.4f}"])


def plot_batch(path: Path, r: MonteCarloResult, title: str) -> None:
    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13, 4))
    for ax, (label, arr) in zip(axes, (("roll RMS (deg)", r.roll_rms), ("roll max (deg)", r.roll_max),
                                       ("pitch RMS (deg)", r.pitch_rms))):
        ax.hist(arr, bins=max(5, min(50, r.n_seeds // 4)), color="C0", alpha=0.8)
        ax.axvline(float(np.percentile(arr, 95)), color="C3", ls="--", label="p95")
        ax.set_xlabel(label)
        ax.set_ylabel("seeds")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main_batch(args: argparse.Namespace) -> int:
    from vimu.firmware_sim import scenarios
    from vimu.analysis import batch

    if args.telemetry is not None or args.filter not in batch.FILTERS or args.batch < 1:
        raise BadInput("--batch runs an EKF (ekf-gps, ekf-mag, ekf-gps-mag) on a --scenario, N >= 1")
    if args.hard_iron is not None or args.soft_iron is not None or args.gps_degraded or args.mag_field is not None:
        raise BadInput("--batch models a calibrated board in the default world: --hard-iron, --soft-iron, "
                       "--gps-degraded and --mag-field are not supported with it")
    _check_output(args.out, "--out")
    _check_output(args.plot, "--plot")
    if args.plot is not None:
        _pyplot()
    if args.duration is not None and args.duration <= simulation.CONVERGENCE_S:
        raise BadInput(f"--duration {args.duration:g}: the figures start after the {simulation.CONVERGENCE_S:g} s "
                       f"convergence window; give a longer run")
    sc = scenarios.make(args.scenario, seed=args.seed)
    r = batch.monte_carlo(sc, args.filter, args.batch, args.duration, seed=args.seed,
                          noise=Bmi160Noise.none() if args.no_noise else None)
    out: dict[str, object] = {"filter": args.filter, "scenario": args.scenario, "seeds": args.batch,
                              "steps": r.steps, "steps_per_s": round(r.steps_per_s)}
    for name, arr in (("roll_rms", r.roll_rms), ("roll_max", r.roll_max), ("pitch_rms", r.pitch_rms)):
        out[name] = {"mean": _round(arr.mean()), "p95": _round(np.percentile(arr, 95)), "max": _round(arr.max())}
    title = f"{args.filter} on scenario {args.scenario}, {args.batch} seeds x {r.steps} cycles"
    if args.out is not None:
        write_batch_csv(args.out, r)
        out["out"] = str(args.out)
    if args.plot is not None:
        plot_batch(args.plot, r, title)
        out["plot"] = str(args.plot)
    if args.json:
        print(json.dumps(out))
    else:
        rr, rm = out["roll_rms"], out["roll_max"]
        assert isinstance(rr, dict) and isinstance(rm, dict)
        print(f"{title}: roll RMS mean {rr['mean']:.3f} p95 {rr['p95']:.3f} deg; roll max p95 {rm['p95']:.3f} worst "
              f"{rm['max']:.3f} deg; {r.steps_per_s:,.0f} filter steps/s")
        for key in ("out", "plot"):
            if key in out:
                print(f"{key}: {out[key]}")
    return 0


def main(args: argparse.Namespace) -> int:
    # bad input raises BadInput: vimu.tools.cli prints it in one line and exits 2 (--debug: the traceback)
    config = mcu.get(args.mcu).config()  # the firmware build's defaults, then --config and --set
    apply_settings(config, args.settings, args.config_file)
    if args.filter is None:  # the build's filter, as its node would run it
        args.filter = filters.NAMES[int(config.raw["FilterType"])]
    if args.batch is not None:
        return main_batch(args)
    if args.out is None:
        raise BadInput("--out OUT.csv is required (the angles per cycle)")
    _check_output(args.out, "--out")
    _check_output(args.plot, "--plot")
    if args.plot is not None:
        _pyplot()
    world = WorldOptions.of(args)
    source = make_source(world)
    board = make_board(world)
    for warning in clipped_ranges(source, config):
        print(f"vimu simulate: warning: the telemetry's {warning}", file=sys.stderr)
    duration = args.duration if args.duration is not None else (source.duration or 60.0)
    end = source.end
    if end is not None and duration > end:
        print(f"vimu simulate: the telemetry file ends after {end:g} s: simulating {end:g} s, not {duration:g} "
              f"(--loop replays it again)", file=sys.stderr)
        duration = end
    plan = fault_plan(world)
    node = simulation.make_node(source, args.filter, seed=args.seed, mag_field=args.mag_field, board=board,
                                config=config, mcu=args.mcu, precision=args.precision, faults=plan)
    for f in plan.faults:
        print(f"vimu simulate: fault {f.describe()}", file=sys.stderr)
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
    timing = {"mcu": args.mcu, "precision": node.precision,
              **{k: (int(v) if k == "overruns" else _round(v, 3)) for k, v in result.extra.items()}}
    if "period_mean_ms" in result.extra:
        timing["effective_rate_hz"] = _round(1e3 / result.extra["period_mean_ms"], 2)
    if args.json:
        figures = {k: (int(v) if k in ("cycles", "compared") else _round(v)) for k, v in metrics.items()}
        print(json.dumps({"filter": args.filter, "source": name, "duration_s": _round(duration, 3), **figures,
                          "cycles_per_s": round(result.cycles_per_s), **timing}))
        return 0
    if node.mcu.emulated and "period_mean_ms" in result.extra:
        e = result.extra
        print(f"mcu {args.mcu}: cycle mean {e['period_mean_ms']:.2f} ms ({1e3 / e['period_mean_ms']:.1f} Hz), median "
              f"{e['period_median_ms']:.2f} ms, max {e['period_max_ms']:.2f} ms; {int(e['overruns'])} overruns; "
              f"tasks (mean) read {e.get('task_read_ms', 0.0):.2f} ms, filter {e.get('task_filter_ms', 0.0):.2f} ms")
    if "roll_rms" in metrics:
        print(f"{args.filter} on {name}, {duration:g} s: roll RMS {metrics['roll_rms']:.3f} deg, max "
              f"{metrics['roll_max']:.3f} deg; pitch RMS {metrics['pitch_rms']:.3f} deg, max "
              f"{metrics['pitch_max']:.3f} deg (after {simulation.CONVERGENCE_S:g} s); fallback "
              f"{100 * metrics['fallback_share']:.1f} % of the time; {result.cycles_per_s:,.0f} cycles/s")
    elif result.true is not None and duration <= simulation.CONVERGENCE_S:
        print(f"{args.filter} on {name}, {duration:g} s: no figures (they start after the "
              f"{simulation.CONVERGENCE_S:g} s convergence window); angles in {args.out}")
    elif result.true is not None:
        print(f"{args.filter} on {name}, {duration:g} s: no figures (the reference angles are empty after the "
              f"{simulation.CONVERGENCE_S:g} s convergence window); angles in {args.out}")
    else:
        print(f"{args.filter} on {name}, {duration:g} s: no truth to compare with; angles in {args.out}")
    return 0
