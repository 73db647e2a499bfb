"""What the slower cycle does to the estimate (issue 10 section 2): roll error vs the effective rate, every filter.

    python bench/bench_rate.py [--duration 120] [--seeds 3] [--json] [--markdown]

The ride scenario (GPS at 10 Hz, the magnetometer every cycle), the thesis' firmware build for every run (6-state
EKFs, the complementary filter as backup: the dsPIC build's defaults, :data:`vimu.firmware_sim.mcu.MCUS`), so that only
the rate differs between the columns:

* ``host@100``, ``host@50``, ``host@28``, ``host@10``: the host's speed with ``rate`` configured to 100, 50, 28 and
  10 Hz: regular cycles at that rate (the BMI160's output data rate with it);
* ``dspic33ep``: the dsPIC's execution time at ``rate 100``: cycles stretched by the filter (ekf-gps: 25.6 ms and
  52.6 ms alternating, about 28 Hz; ekf-mag 100 ms, 10 Hz); the BMI160 samples on at 100 Hz and its low-pass runs on
  the unread samples, the firmware reads the latest; the filter integrates over the real (stretched) dt;
* ``dspic33ep-opt@50``: the thesis' trade-off, the optimised build at 50 Hz.

Printed: roll RMS / max (deg) after 5 s, the mean of the seeds' RMS and the worst seed's max, and the effective
rate (cycles per second of virtual time, the mean over the seeds) of each configuration.
"""
from __future__ import annotations

import argparse
import json
import sys
import time

from vimu.firmware_sim import mcu, scenarios

from vimu.analysis import simulation

FILTERS = ("cf", "ahrs", "ekf-gps", "ekf-mag", "ekf-gps-mag")
RUNS = (("host@100", "host", 100), ("host@50", "host", 50), ("host@28", "host", 28), ("host@10", "host", 10),
        ("dspic33ep", "dspic33ep", 100), ("dspic33ep-opt@50", "dspic33ep-opt", 50))


def run(filter_name: str, mcu_name: str, rate: int, duration: float, seed: int) -> dict[str, float]:
    config = mcu.MCUS["dspic33ep"].config()  # the thesis' build for every column
    config.set_raw("rate", rate)
    node = simulation.make_node(scenarios.make("ride", seed=seed), filter_name, seed=seed, config=config,
                                mcu=mcu_name)
    r = simulation.run(node, duration)
    m = r.metrics()
    return {"roll_rms": m["roll_rms"], "roll_max": m["roll_max"], "rate_hz": len(r.t) / duration,
            "overruns": r.extra["overruns"], "fallback_share": m["fallback_share"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=120.0)
    ap.add_argument("--seeds", type=int, default=3, help="seeds 0..N-1 of the ride and the board (default 3)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--markdown", action="store_true", help="the table as Markdown (the README's)")
    args = ap.parse_args()
    results: dict[str, dict[str, dict[str, float]]] = {}
    t0 = time.perf_counter()
    total = len(FILTERS) * len(RUNS) * args.seeds
    k = 0
    for f in FILTERS:
        results[f] = {}
        for label, mcu_name, rate in RUNS:
            runs = []
            for seed in range(args.seeds):
                k += 1
                print(f"\r[{k}/{total}] {f} {label} seed {seed} ...", end="", file=sys.stderr, flush=True)
                runs.append(run(f, mcu_name, rate, args.duration, seed))
            results[f][label] = {"roll_rms": sum(r["roll_rms"] for r in runs) / len(runs),
                                 "roll_max": max(r["roll_max"] for r in runs),
                                 "rate_hz": sum(r["rate_hz"] for r in runs) / len(runs),
                                 "overruns": sum(r["overruns"] for r in runs),
                                 "fallback_share": sum(r["fallback_share"] for r in runs) / len(runs)}
    print(f"\r{total} runs in {time.perf_counter() - t0:.0f} s" + " " * 30, file=sys.stderr)
    if args.json:
        print(json.dumps(results))
        return 0
    if args.markdown:
        print("| filter | " + " | ".join(label for label, _, _ in RUNS) + " |")
        print("|---" * (len(RUNS) + 1) + "|")
        for f, row in results.items():
            print(f"| {f} | " + " | ".join(f"{r['roll_rms']:.2f} / {r['roll_max']:.2f} [{r['rate_hz']:.0f}]"
                                          for r in row.values()) + " |")
        return 0
    print(f"ride, seeds 0-{args.seeds - 1}, {args.duration:g} s, the thesis' build (6-state EKFs, CF backup): "
          f"roll RMS (mean of the seeds) / max (worst) "
          f"(deg) after 5 s [effective rate, Hz]")
    print(f"{'filter':<12}" + "".join(f"{label:>22}" for label, _, _ in RUNS))
    for f, row in results.items():
        cells = [f"{r['roll_rms']:.2f} / {r['roll_max']:.2f} [{r['rate_hz']:.0f}]" for r in row.values()]
        print(f"{f:<12}" + "".join(f"{c:>22}" for c in cells))
    return 0


if __name__ == "__main__":
    sys.exit(main())
