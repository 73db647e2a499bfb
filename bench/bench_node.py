"""Node cycle benchmark: task cost, and real-time tick lateness beside python-can's ``send_periodic``.

    python bench/bench_node.py [--cycles 3000] [--json]

1. Cycle cost: the three tasks (read sensors, CF, transmit with DBC encode and send on python-can's virtual bus),
   timed per cycle with perf_counter_ns on the virtual clock (no sleeping), p50/p99 in microseconds.
2. Real time: the node on the real clock for ``--cycles`` ticks (sleep-then-spin), lateness of each cycle start
   against its absolute deadline (p50/p99/max), the mean start-to-start period, and the time per timer tick (the
   grid's drift: equal to the mean period unless a stall of the host made the node drop ticks); per-task times of
   that run.
   In the same run, a separate process runs python-can's ``send_periodic`` at 10 ms on a virtual bus and records
   the interval error |interval - 10 ms| of what it sends (p50/p99/max), the reference on this host.

Targets on the 2-core machine: task cost p99 < 1 ms; lateness p99 <= 1/3 of send_periodic's p99 interval error;
mean period within 1 microsecond of 10 ms. Figures are printed, never asserted.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import time

import numpy as np


import can

from vimu.firmware_sim.clock import RealClock, VirtualClock
from vimu.firmware_sim.node import Node
from vimu.firmware_sim.scenarios.sine import Sine
from vimu.firmware_sim.scheduler import Scheduler

PERIOD_NS = 10_000_000


def _pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q))


def cycle_cost(cycles: int) -> dict[str, float]:
    with can.Bus(interface="virtual", channel="bench-cost") as port, \
            can.Bus(interface="virtual", channel="bench-cost") as sink:
        node = Node(VirtualClock(), port=port, scenario=Sine(seed=1))
        costs = np.empty(cycles, dtype=np.int64)
        for k in range(cycles):
            t0 = time.perf_counter_ns()
            node.scheduler.run_cycle()
            costs[k] = time.perf_counter_ns() - t0
            if k % 100 == 0:
                while sink.recv(0) is not None:
                    pass
    us = costs / 1e3
    return {"cost_p50_us": _pct(us, 50), "cost_p99_us": _pct(us, 99), "cost_max_us": float(us.max())}


def _periodic_reference(cycles: int, conn) -> None:  # runs in a child process
    with can.Bus(interface="virtual", channel="bench-ref") as tx, \
            can.Bus(interface="virtual", channel="bench-ref") as rx:
        msg = can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False)
        task = tx.send_periodic(msg, 0.010)
        stamps = []
        while len(stamps) < cycles + 1:
            m = rx.recv(1.0)
            if m is not None:
                stamps.append(m.timestamp)
        task.stop()
    err = np.abs(np.diff(np.array(stamps)) - 0.010) * 1e6
    conn.send({"ref_err_p50_us": _pct(err, 50), "ref_err_p99_us": _pct(err, 99), "ref_err_max_us": float(err.max()),
               "ref_mean_period_us": float(np.mean(np.diff(np.array(stamps)))) * 1e6})
    conn.close()


def real_time(cycles: int, spin_us: int | None) -> dict[str, float]:
    parent, child = mp.Pipe(duplex=False)
    ref = mp.get_context("spawn").Process(target=_periodic_reference, args=(cycles, child))
    ref.start()
    lateness = np.empty(cycles, dtype=np.int64)
    starts = np.empty(cycles, dtype=np.int64)
    ticks = np.empty(cycles, dtype=np.int64)
    tasks = np.empty((cycles, 3), dtype=np.int64)
    with can.Bus(interface="virtual", channel="bench-rt") as port, \
            can.Bus(interface="virtual", channel="bench-rt") as sink:
        clock = RealClock(spin_ns=None if spin_us is None else spin_us * 1000)
        node = Node(clock, port=port, scenario=Sine(seed=1))
        i = {"k": 0}

        def on_cycle(s: Scheduler) -> None:
            k = i["k"]
            if k < cycles:
                lateness[k] = s.stats.last_lateness_ns
                starts[k] = s.cycle_start_ns
                ticks[k] = s.cycle_start_ns - s.stats.last_lateness_ns
                t = s.stats.last_task_ns
                tasks[k] = (t["read"], t["filter"], t["transmit"])
            i["k"] = k + 1
            if k % 50 == 0:
                while sink.recv(0) is not None:
                    pass

        node.scheduler.on_cycle = on_cycle
        node.run(cycles=cycles)
        overruns = node.scheduler.stats.overruns
        final_spin_us = clock.spin_ns / 1e3
    ref_stats = parent.recv()
    ref.join()
    late_us = lateness / 1e3
    mean_period_ns = (starts[-1] - starts[0]) / (cycles - 1)
    tick_index = np.rint((ticks - ticks[0]) / PERIOD_NS).astype(np.int64)
    per_tick_ns = (starts[-1] - starts[0]) / tick_index[-1]
    out = {
        "per_tick_period_us": per_tick_ns / 1e3, "per_tick_error_us": (per_tick_ns - PERIOD_NS) / 1e3,
        "dropped_ticks": int(tick_index[-1] - (cycles - 1)),
        "late_p50_us": _pct(late_us, 50), "late_p99_us": _pct(late_us, 99), "late_max_us": float(late_us.max()),
        "mean_period_us": mean_period_ns / 1e3, "mean_period_error_us": (mean_period_ns - PERIOD_NS) / 1e3,
        "overruns": overruns, "final_spin_us": final_spin_us,
        "task_read_p99_us": _pct(tasks[:, 0] / 1e3, 99), "task_filter_p99_us": _pct(tasks[:, 1] / 1e3, 99),
        "task_transmit_p99_us": _pct(tasks[:, 2] / 1e3, 99),
        "busy_p99_us": _pct(tasks.sum(axis=1) / 1e3, 99),
        **ref_stats,
    }
    out["late_p99_over_ref_p99"] = out["late_p99_us"] / out["ref_err_p99_us"] if out["ref_err_p99_us"] else float("nan")
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=3000, help="real-time cycles (>= 2000 for the targets)")
    ap.add_argument("--cost-cycles", type=int, default=5000)
    ap.add_argument("--spin-us", type=int, default=None, help="fixed spin margin (default: auto)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    res = {"cycles": args.cycles, "spin_us": args.spin_us, **cycle_cost(args.cost_cycles),
           **real_time(args.cycles, args.spin_us)}
    if args.json:
        print(json.dumps(res, indent=1))
        return 0
    print(f"cycle cost (3 tasks, encode + send, virtual bus, {args.cost_cycles} cycles): "
          f"p50 {res['cost_p50_us']:.0f} us  p99 {res['cost_p99_us']:.0f} us  max {res['cost_max_us']:.0f} us"
          f"   [target p99 < 1000 us: {'ok' if res['cost_p99_us'] < 1000 else 'MISSED'}]")
    print(f"  per task p99 in the real-time run: read {res['task_read_p99_us']:.0f} us, filter "
          f"{res['task_filter_p99_us']:.0f} us, transmit {res['task_transmit_p99_us']:.0f} us; "
          f"all three {res['busy_p99_us']:.0f} us")
    spin = "auto" if args.spin_us is None else f"{args.spin_us} us"
    print(f"real time, {args.cycles} cycles, spin {spin} (ended at {res['final_spin_us']:.0f} us): "
          f"lateness p50 {res['late_p50_us']:.1f} us  "
          f"p99 {res['late_p99_us']:.1f} us  max {res['late_max_us']:.1f} us; overruns {res['overruns']}")
    print(f"  mean period {res['mean_period_us']:.4f} us (error {res['mean_period_error_us']:+.4f} us)"
          f"   [target |error| <= 1 us: {'ok' if abs(res['mean_period_error_us']) <= 1 else 'MISSED'}]")
    print(f"  timer grid: {res['per_tick_period_us']:.4f} us per tick (drift {res['per_tick_error_us']:+.4f} us); "
          f"{res['dropped_ticks']} ticks dropped by overruns (a stalled host; the node does not burst to catch up)")
    print(f"python-can send_periodic 10 ms (separate process, same time): interval error p50 "
          f"{res['ref_err_p50_us']:.1f} us  p99 {res['ref_err_p99_us']:.1f} us  max {res['ref_err_max_us']:.1f} us; "
          f"mean period {res['ref_mean_period_us']:.2f} us")
    ratio = res["late_p99_over_ref_p99"]
    print(f"  node lateness p99 / send_periodic p99 = {ratio:.3f}   [target <= 0.333: "
          f"{'ok' if ratio <= 1 / 3 else 'MISSED'}]")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
