"""``vimu simulate`` throughput: cycles/s of the software-in-the-loop path for every filter on the ride.

    python bench/bench_simulate.py [--duration 120] [--repeats 3] [--filters cf,ahrs] [--json]

For each filter: ``simulation.simulate(scenarios.make("ride", seed=0), name, duration)``, the call ``vimu simulate
--scenario ride --filter NAME --duration 120`` makes (the same node, virtual clock, no bus); its ``cycles_per_s``,
median of ``--repeats`` runs (each on a fresh node and scenario). Beside it:

* a reference: iterations/s of a fixed pure-Python loop run in the same process just before each filter's runs
  (median of as many repeats), and the cost of one cycle in iterations of that loop (``reference / cycles/s``):
  that figure compares runs on hosts or moments of different speed (the host is shared and noisy: on a slower
  moment both rates drop together, their ratio much less);
* the split of one cycle, from one more run with a timer around each of the node's tasks: the read-sensors task
  (scenario truth, sensor models, the firmware's compensation), the filter task, and the rest (scheduler,
  recording the angles, the timers themselves), in microseconds;
* the same runs with the compiled kernels off (``vimu.firmware_sim.kernels.disabled()``: the filters' numpy code and
  the sensors' Python chains, as without numba or with ``VIMU_JIT=0``), and the speed-up of the kernels.

Target: >= 20,000 cycles/s for every filter. Figures are printed, never asserted; the exit status is 0.
"""
from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable
from typing import Any

from vimu.analysis import simulation
from vimu.firmware_sim import filters, kernels, scenarios

TARGET_CPS = 20_000.0
REF_N = 200_000


def reference_rate() -> float:
    """Iterations/s of a fixed pure-Python float loop (a measure of the host's speed at this moment)."""
    t0 = time.perf_counter()
    s = 0.0
    x = 1.0000001
    for i in range(REF_N):
        s = s * x + i * 0.5
    elapsed = time.perf_counter() - t0
    return REF_N / elapsed if s and elapsed > 0 else 0.0


def split(name: str, duration_s: float) -> dict[str, float]:
    """Microseconds per cycle in the read-sensors task, the filter task and the rest, from one timed run."""
    node = simulation.make_node(scenarios.make("ride", seed=0), name, seed=0)
    spent: dict[str, int] = {}
    clock = time.perf_counter_ns

    def timed(task_name: str, task: Callable[[], None]) -> Callable[[], None]:
        spent[task_name] = 0

        def run() -> None:
            t0 = clock()
            task()
            spent[task_name] += clock() - t0
        return run

    node.scheduler.tasks = [(n, timed(n, t)) for n, t in node.scheduler.tasks]
    t0 = clock()
    res = simulation.run(node, duration_s)
    total = clock() - t0
    n = len(res.t)
    read, filt = spent.get("read", 0) / n * 1e-3, spent.get("filter", 0) / n * 1e-3
    return {"read_us": read, "filter_us": filt, "rest_us": total / n * 1e-3 - read - filt}


def bench(name: str, duration_s: float, repeats: int) -> dict[str, Any]:
    refs = [reference_rate() for _ in range(repeats)]
    cps = [simulation.simulate(scenarios.make("ride", seed=0), name, duration_s, seed=0).cycles_per_s
           for _ in range(repeats)]
    with kernels.disabled():
        plain = [simulation.simulate(scenarios.make("ride", seed=0), name, duration_s, seed=0).cycles_per_s
                 for _ in range(repeats)]
    ref = statistics.median(refs)
    med = statistics.median(cps)
    numpy_med = statistics.median(plain)
    return {"filter": name, "cycles_per_s": med, "runs": cps, "reference_per_s": ref, "ref_per_cycle": ref / med,
            "target_met": med >= TARGET_CPS, "numpy_cycles_per_s": numpy_med, "speedup": med / numpy_med,
            "compiled": kernels.load() is not None, **split(name, duration_s)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=120.0, help="seconds of ride per run (default 120)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--filters", default=",".join(filters.CODES))
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    names = [n for n in args.filters.split(",") if n]
    results = [bench(n, args.duration, args.repeats) for n in names]
    if args.json:
        print(json.dumps(results, indent=1))
        return 0
    print(f"vimu simulate --scenario ride --duration {args.duration:g} (simulation.simulate, seed 0): cycles/s, "
          f"median of {args.repeats}; reference: a fixed pure-Python loop, iterations/s in the same process")
    if not results or not results[0]["compiled"]:
        print("  (the compiled kernels are off: numba missing or VIMU_JIT=0; both columns run the numpy code)")
    print(f"  {'filter':<13}{'cycles/s':>10}{'reference/s':>13}{'ref/cycle':>11}   per cycle: read + filter + rest (us)"
          f"   >= {TARGET_CPS:,.0f} cycles/s   numpy path  speed-up")
    for r in results:
        print(f"  {r['filter']:<13}{r['cycles_per_s']:>10,.0f}{r['reference_per_s']:>13,.0f}"
              f"{r['ref_per_cycle']:>11,.0f}"
              f"   {r['read_us']:5.1f} + {r['filter_us']:5.1f} + {r['rest_us']:5.1f}"
              f"{'':>16}{'yes' if r['target_met'] else 'NO ':<3}{r['numpy_cycles_per_s']:>14,.0f}"
              f"{r['speedup']:>9.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
