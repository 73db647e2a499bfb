"""Every filter on the synthetic ride with a GPS fix, with the fix lost (the ECU's wheel speed only) and without any
speed: roll error RMS / max after the 5 s convergence window, per seed and worst over the seeds. The figures behind
the README's choice of the default filter and issue 9's ride targets (ahrs with wheel speed: roll RMS <= 1 deg,
max <= 3 deg).

    python bench/bench_ride_speed.py [--seeds 3] [--duration 600] [--filters ahrs,ekf-gps-mag] [--jobs 2] [--json]
"""
from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np

from vimu.firmware_sim import filters, scenarios
from vimu.firmware_sim.config import Config
from vimu.firmware_sim.sensors.board import SensorBoard
from vimu.analysis.simulation import make_node, run

CASES = {"gps": "GPS fix", "wheel": "GPS lost: wheel speed", "none": "no speed at all"}


def one(job: tuple[str, str, int, float]) -> dict[str, Any]:
    name, case, seed, duration = job
    cfg = Config()
    if case == "none":
        cfg.set_raw("wheel-source", 0)
    board = SensorBoard.default(np.random.default_rng(seed))
    if case != "gps":
        board.gps = None
    node = make_node(scenarios.make("ride", seed=seed), name, seed=seed, config=cfg, board=board)
    res = run(node, duration)
    m = res.metrics()
    return {"filter": name, "case": case, "seed": seed, "roll_rms": m["roll_rms"], "roll_max": m["roll_max"],
            "pitch_rms": m["pitch_rms"], "fallback_share": float(np.mean(res.fallback))}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--duration", type=float, default=600.0, help="seconds of ride per run (default 600: 5 laps)")
    p.add_argument("--filters", default=",".join(filters.CODES))
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    names = [n for n in args.filters.split(",") if n]
    jobs = [(n, c, s, args.duration) for n in names for c in CASES for s in range(args.seeds)]
    print(f"bench_ride_speed: {len(jobs)} runs of {args.duration:g} s ({args.jobs} processes)", file=sys.stderr)
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        tqdm = None
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        it = pool.map(one, jobs)
        results = list(tqdm(it, total=len(jobs), disable=not sys.stderr.isatty()) if tqdm else it)
    if args.json:
        print(json.dumps(results, indent=1))
        return 0
    print(f"Roll error on the ride, deg: RMS / max, worst over {args.seeds} seeds of {args.duration:g} s "
          f"(in brackets: the share of cycles in fallback)")
    print(f"  {'filter':<13}" + "".join(f"{CASES[c]:>30}" for c in CASES))
    for n in names:
        cells = []
        for c in CASES:
            rs = [r for r in results if r["filter"] == n and r["case"] == c]
            rms, mx = max(r["roll_rms"] for r in rs), max(r["roll_max"] for r in rs)
            fb = np.mean([r["fallback_share"] for r in rs])
            cells.append(f"{rms:7.2f} / {mx:6.2f} ({100 * fb:3.0f} %)")
        print(f"  {n:<13}" + "".join(f"{cell:>30}" for cell in cells))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
