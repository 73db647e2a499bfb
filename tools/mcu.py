"""``vimu mcu``: the processors ``--mcu`` emulates, and what their execution-time model predicts per filter.

    vimu mcu                         # the MCUs and their costs per operation
    vimu mcu --table                 # every MCU x filter x (6-state, 12-state): cycle times, frame rate, overruns
    vimu mcu --table --rate 50 --json

The table runs the firmware (the node, in virtual time, on the static scenario with its 10 Hz GPS) for each
configuration and measures what a CAN sniffer would: the cycle time of the frames (mean and median start-to-start,
the prediction-only and the GPS-update cycles), the frame rate, the overruns per second. The model and its
calibration on the thesis' figures are in :mod:`vimu.firmware_sim.mcu`.
"""
from __future__ import annotations

import argparse
import json
import sys
from typing import Any

import numpy as np

from vimu.firmware_sim import mcu, params, scenarios
from vimu.tools import argtypes

from vimu.analysis import simulation

FILTERS = ("cf", "ahrs", "ekf-gps", "ekf-mag", "ekf-gps-mag")
#: the EKF's state: the thesis' 6 states, or with the gyro and accelerometer bias states (the host's default)
STATES = {6: "none", 12: "gyro+accel"}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("mcu", help="the emulated processors and their predicted cycle times",
                       description=__doc__, formatter_class=argtypes.RawDescriptionHelpFormatter)
    p.add_argument("--table", action="store_true",
                   help="run every MCU x filter x state size and tabulate the cycle times it predicts")
    p.add_argument("--rate", type=argtypes.positive_number, default=100.0, metavar="HZ",
                   help="the configured output rate for the table (default 100)")
    p.add_argument("--duration", type=argtypes.positive_seconds, default=30.0, metavar="S",
                   help="virtual seconds per configuration (default 30)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=main)


def measure(m: mcu.Mcu, filter_name: str, bias: str, rate: float, duration_s: float) -> dict[str, Any]:
    """One configuration run on ``m`` in virtual time: the cycle timing a sniffer sees."""
    cfg = m.config()
    cfg.update_raw({"rate": params.get("rate").to_raw(rate), "ekf-bias": params.get("ekf-bias").parse(bias)})
    node = simulation.make_node(scenarios.make("static", seed=0), filter_name, seed=0, config=cfg, mcu=m)
    starts: list[int] = []
    gps_cycle: list[bool] = []
    busy: list[int] = []

    def record(_: object) -> None:
        starts.append(node.scheduler.cycle_start_ns)
        busy.append(node.scheduler.stats.last_busy_ns)
        gps_cycle.append(node.sample is not None and node.sample.gps_vel is not None)

    node.scheduler.on_cycle = record
    node.scheduler.run(until_ns=int(duration_s * 1e9))
    per = np.diff(np.array(starts)) * 1e-6
    gps = np.array(gps_cycle[:-1])
    st = node.scheduler.stats
    span = (starts[-1] - starts[0]) * 1e-9 if len(starts) > 1 else duration_s

    def med(a: np.ndarray) -> float | None:
        return round(float(np.median(a)), 2) if len(a) else None

    return {"mcu": m.name, "filter": filter_name, "states": 6 if bias == "none" else 12, "rate_hz": rate,
            "period_mean_ms": round(float(np.mean(per)), 2), "period_median_ms": med(per),
            "predict_cycle_ms": med(per[~gps]) if "gps" in filter_name else None,
            "gps_cycle_ms": med(per[gps]) if "gps" in filter_name else None,
            "frame_rate_hz": round(1e3 / float(np.mean(per)), 1),
            "busy_max_ms": round(max(busy) * 1e-6, 3),
            "overruns_per_s": round(st.overruns / span, 1)}


def main(args: argparse.Namespace) -> int:
    if not args.table:
        rows: list[dict[str, Any]] = [
            {"mcu": m.name, "part": m.part, "hw_revision": m.hw_revision, "clock_mhz": m.clock_hz / 1e6,
             "cycles_per_flop": m.flop_cycles, "cycles_per_trig": m.trig_cycles, "precision": m.precision,
             "defaults": m.defaults, "summary": m.summary} for m in mcu.MCUS.values()]
        if args.json:
            print(json.dumps(rows))
            return 0
        for r in rows:
            built = ", ".join(f"{k}={v}" for k, v in r["defaults"].items())
            clock = f"{r['clock_mhz']:g} MHz, {r['cycles_per_flop']:g} cycles/flop, {r['cycles_per_trig']:g}/trig" \
                if r["clock_mhz"] else "no emulated time"
            print(f"{r['mcu']:<14} HwRevision {r['hw_revision']}  {clock}; {r['precision']}"
                  + (f"; build defaults {built}" if built else "") + f"\n{'':<15}{r['summary']}")
        return 0
    rows = []
    configs = [(m, f, b) for m in mcu.MCUS.values() if m.emulated for f in FILTERS
               for b in (STATES.values() if f.startswith("ekf") else ("none",))]
    bar = None
    if sys.stderr.isatty() and not args.json:
        from tqdm import tqdm

        bar = tqdm(total=len(configs), unit="config", desc="vimu mcu", file=sys.stderr)
    for m, f, b in configs:
        rows.append(measure(m, f, b, args.rate, args.duration))
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    if args.json:
        print(json.dumps(rows))
        return 0

    def cell(v: Any) -> str:
        return "-" if v is None else f"{v:g}"

    print(f"predicted on the static scenario at rate {args.rate:g} Hz ({args.duration:g} s of virtual time each; "
          f"cycle times are start-to-start, as a sniffer sees them;\n"
          f"no GPS / GPS upd: the median cycle without and with a GPS update, for the filters that take one;\n"
          f"busy max: the longest time the three tasks took in one cycle, the budget's use)")
    print(f"{'mcu':<14} {'filter':<12} {'states':>6} {'mean ms':>8} {'median':>7} {'no GPS':>8} {'GPS upd':>8} "
          f"{'frames Hz':>9} {'overruns/s':>10} {'busy max':>9}")
    for r in rows:
        states = str(r["states"]) if r["filter"].startswith("ekf") else "-"
        print(f"{r['mcu']:<14} {r['filter']:<12} {states:>6} {r['period_mean_ms']:>8g} "
              f"{cell(r['period_median_ms']):>7} {cell(r['predict_cycle_ms']):>8} {cell(r['gps_cycle_ms']):>8} "
              f"{r['frame_rate_hz']:>9g} {r['overruns_per_s']:>10g} {r['busy_max_ms']:>9g}")
    return 0

