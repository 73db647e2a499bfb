"""The filters' own cost: microseconds per ``Filter.step`` for every filter, on one recorded input stream.

    python bench/bench_filters.py [--stream-s 60] [--repeats 7] [--dtype float64|float32|both] [--profile NAME]

One input stream is recorded first: the ``ride`` scenario (seed 0) through the node's own read-sensors task with
``ekf-gps-mag`` selected, so that every sample carries what any filter reads (accelerometer, gyro, magnetometer at
100 Hz, GPS velocity at 10 Hz, the wheel speed), copied, with the dt the node uses. Then each filter, as
``filters.make(code, Config(), dtype=...)`` builds it (the EKFs supervised, with their ahrs backup), is stepped over
the whole stream, the garbage collector off; fresh instances per repeat, the filters interleaved (the order rotating
between repeats). Reported: the median over the repeats of the mean microseconds per step, and the same as a multiple
of a reference workload timed in the same process (a fixed mix of Python float arithmetic and small numpy calls,
``reference_us``), which is what to compare between runs on a noisy host. ``--profile NAME`` prints a cProfile of
that filter's steps instead. Figures are printed, never asserted.
"""
from __future__ import annotations

import argparse
import cProfile
import gc
import io
import math
import pstats
import statistics
import time

import numpy as np

from vimu.firmware_sim import filters
from vimu.firmware_sim.config import Config
from vimu.firmware_sim.filters.base import ImuSample

from bench_ekf import record  # (the node's input stream, shared with the EKF benchmark)

NAMES = ("cf", "ekf-gps", "ekf-mag", "ekf-gps-mag", "ahrs")


def reference_us(repeats: int = 2000) -> float:
    """A fixed workload (microseconds): Python float arithmetic, math calls and a few 12x12 numpy products, about
    the mix of a filter step; a yardstick for the host's speed at the moment."""
    a = np.eye(12) * 0.5 + 0.01
    p = np.eye(12)
    t0 = time.perf_counter()
    for i in range(repeats):
        x = 0.1 + i * 1e-6
        for _ in range(20):
            x = math.sin(x) * 0.9 + math.cos(x) * 0.1 + x * x * 0.01
        p = a @ p @ a.T
        p = 0.5 * (p + p.T)
    return (time.perf_counter() - t0) / repeats * 1e6


def make(name: str, dtype: type) -> filters.Filter:
    """``filters.make`` (without the ``dtype`` keyword for float64, so that the bench runs on older versions too:
    ``PYTHONPATH=<an older checkout> python bench/bench_filters.py`` for a before/after)."""
    if dtype is np.float64:
        return filters.make(filters.CODES[name], Config())
    return filters.make(filters.CODES[name], Config(), dtype=dtype)  # type: ignore[call-arg, unused-ignore]


def run_once(name: str, samples: list[ImuSample], dts: list[float], dtype: type) -> float:
    """Mean microseconds per step of a fresh ``name`` over the stream."""
    f = make(name, dtype)
    step = f.step
    t0 = time.perf_counter_ns()
    for s, dt in zip(samples, dts):
        step(s, dt)
    return (time.perf_counter_ns() - t0) / len(samples) / 1e3


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stream-s", type=float, default=60.0)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--dtype", choices=("float64", "float32", "both"), default="float64")
    ap.add_argument("--profile", choices=NAMES)
    args = ap.parse_args(argv)
    samples, dts = record(args.stream_s)
    dtypes = [np.float64, np.float32] if args.dtype == "both" else [getattr(np, args.dtype)]
    if args.profile:
        prof = cProfile.Profile()
        f = make(args.profile, dtypes[0])
        prof.enable()
        for s, dt in zip(samples, dts):
            f.step(s, dt)
        prof.disable()
        out = io.StringIO()
        pstats.Stats(prof, stream=out).sort_stats("tottime").print_stats(25)
        print(out.getvalue())
        return 0
    print(f"{len(samples)} steps of the ride ({args.stream_s:g} s), {args.repeats} repeats, median of the means")
    gc.disable()
    try:
        for dtype in dtypes:
            times: dict[str, list[float]] = {n: [] for n in NAMES}
            refs: list[float] = []
            for r in range(args.repeats):
                order = NAMES[r % len(NAMES):] + NAMES[:r % len(NAMES)]
                refs.append(reference_us())
                for name in order:
                    times[name].append(run_once(name, samples, dts, dtype))
            ref = statistics.median(refs)
            print(f"\n{np.dtype(dtype).name}: reference workload {ref:.1f} us")
            print(f"{'filter':<12} {'us/step':>8} {'x ref':>7} {'min':>8}")
            for name in NAMES:
                med = statistics.median(times[name])
                print(f"{name:<12} {med:8.2f} {med / ref:7.3f} {min(times[name]):8.2f}")
    finally:
        gc.enable()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
