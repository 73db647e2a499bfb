"""``vimu observability``: the rank of the numerical observability matrix along a trajectory and the smallest
eigenvalue of the EKF's P over time, for a sensor setup (thesis 2.4)."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from vimu.firmware_sim import scenarios
from vimu.tools import argtypes

from vimu.analysis import observability
from vimu.tools.canutils import BadInput


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("observability", help="observability of a sensor setup along a scenario", description=__doc__)
    p.add_argument("--setup", required=True, choices=list(observability.SETUPS),
                   help="the sensors: imu-gps (IMU and GPS velocity, the ekf-gps model), imu-mag (IMU and "
                        "magnetometer, the ekf-mag model), imu (the IMU alone)")
    p.add_argument("--scenario", default="ride", choices=scenarios.NAMES, help="the trajectory (default ride)")
    p.add_argument("--seed", type=argtypes.seed, default=0, help="seed of the scenario and the sensor noise, >= 0")
    p.add_argument("--duration", type=argtypes.positive_seconds, metavar="S",
                   help="seconds (default: the scenario's nominal length)")
    p.add_argument("--window", type=argtypes.positive_seconds, default=1.0, metavar="S",
                   help="observability window (default 1 s)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--plot", type=Path, metavar="OUT.png",
                   help="plot the rank and the smallest eigenvalue of P over time (needs matplotlib)")
    p.set_defaults(func=main)


def _rounded(value: object) -> object:
    """JSON figures at a meaningful resolution: shares to 0.001, eigenvalues to 4 significant digits."""
    if isinstance(value, float):
        return float(f"{value:.4g}")
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_rounded(v) for v in value]
    return value


def main(args: argparse.Namespace) -> int:
    # bad input raises BadInput: vimu.tools.cli prints it in one line and exits 2
    sc = scenarios.make(args.scenario, seed=args.seed)
    duration = args.duration if args.duration is not None else (sc.duration or 60.0)
    if args.window >= duration:
        raise BadInput(f"--window {args.window:g}: must be shorter than the run ({duration:g} s)")
    if args.plot is not None and not args.plot.resolve().parent.is_dir():
        raise BadInput(f"--plot {args.plot}: no directory {args.plot.parent}")
    res = observability.observability(sc, args.setup, duration, window_s=args.window, seed=args.seed)
    summ = res.summary()
    summ["scenario"] = args.scenario
    if args.json:
        print(json.dumps(_rounded(summ)))
    else:
        print(f"{args.setup} on {args.scenario}: rank of the observability matrix (6 states, {args.window:g} s "
              f"windows): min {summ['rank_min']}, median {summ['rank_median']:g}, max {summ['rank_max']}; "
              f"full rank {100 * float(summ['full_rank_share']):.0f} % of the time")  # type: ignore[arg-type]
        unobs: dict[str, float] = summ["unobservable_share"]  # type: ignore[assignment]
        if unobs:
            print("unobservable directions (share of windows): " +
                  ", ".join(f"{k} {100 * v:.0f} %" for k, v in unobs.items()))
        run: list[str] = summ["run_unobservable"]  # type: ignore[assignment]
        axis: list[float] | None = summ["run_unobservable_axis_ned"]  # type: ignore[assignment]
        print(f"over the whole run: rank {summ['run_rank']}; unobservable: {', '.join(run) or 'nothing'}"
              + (f"; the attitude about the axis N,E,D = {', '.join(f'{v:.3f}' for v in axis)}"
                 if axis is not None else "")
              + ("; the INCLINATION is unobservable" if "inclination" in run else ""))
        eig: list[float] = summ["p_attitude_eig_deg2_end"]  # type: ignore[assignment]
        att = ", ".join(f"{v:.3g}" for v in eig)
        print(f"smallest eigenvalue of P (angles scaled by g0): {summ['p_min_eig_start']:.3g} at the start, "
              f"{summ['p_min_eig_end']:.3g} at the end; attitude block at the end: eigenvalues {att} deg^2, roll "
              f"variance {summ['p_roll_var_deg2_end']:.3g} deg^2, inclination variance "
              f"{summ['p_inclination_var_deg2_end']:.3g} deg^2"
              + (f", along the unobservable axis {summ['p_unobservable_axis_var_deg2_end']:.3g} deg^2"
                 if summ["p_unobservable_axis_var_deg2_end"] is not None else ""))
        f: dict[str, object] = summ["filter"]  # type: ignore[assignment]
        print(f"the node ({f['name']}, default configuration): fallback {100 * float(f['fallback_share']):.1f} % "  # type: ignore[arg-type]
              f"of the time, entered {f['fallbacks']} time(s)"
              + (f", now because: {f['reason']}" if f["reason"] else ", now on the EKF")
              + f"; inclination observable to the filter: {'yes' if f['inclination_observable'] else 'no'}")
    if args.plot is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(2, 1, figsize=(10, 5), sharex=True)
        ax[0].step(res.t, res.rank, where="post")
        ax[0].set_ylabel("rank of O")
        ax[0].set_ylim(-0.2, 6.2)
        ax[0].set_title(f"observability: {args.setup} on {args.scenario}")
        ax[1].semilogy(res.p_t, res.p_min_eig)
        ax[1].set_ylabel("min eig P")
        ax[1].set_xlabel("t (s)")
        fig.tight_layout()
        fig.savefig(args.plot, dpi=110)
        plt.close(fig)
    return 0
