"""float32 against float64: the SIL deviation of every filter, and an EKF covariance over a long ride in float32.

    python bench/bench_precision.py [--duration 60] [--hours 0.5] [--filters ekf-gps,ekf-mag,ekf-gps-mag]
                                    [--skip-table] [--skip-long] [--json] [-o OUT.json]

1. **SIL deviation.** ``simulation.simulate(scenarios.make(S, seed=0), F, duration, precision=P)`` for every filter
   F (cf, ekf-gps, ekf-mag, ekf-gps-mag, ahrs) and scenario S (sine, ride, stepper), once with ``precision
   float64`` and once with ``float32`` (the node's sensors are seeded: both see the same readings, only the filter's
   arithmetic differs). Reported per filter and scenario: the RMS and the max over all cycles of the difference of
   the output angles float32 - float64 (roll, pitch, yaw, deg), the share of cycles where the fallback flag differs,
   and the roll error RMS against the truth of each (after the 5 s convergence), beside the thesis' figures for
   Simulink against its generated C code (3e-8 deg, 6e-8 deg: the same double arithmetic twice, not float32).
2. **Long run.** The ``ride`` scenario (it goes on past its 120 s lap) for ``--hours`` of virtual time through the
   node's read-sensors task, the bare EKFs of ``--filters`` (no supervisor: its backup does not touch the EKF)
   built by ``filters.make(..., dtype=np.float32)`` stepped on every sample. Once a second of virtual time each
   EKF's covariance P is checked: its symmetric part's smallest eigenvalue and the condition number (float64
   ``eigvalsh`` of the float32 P converted exactly; x^T P x only sees the symmetric part, so P is positive definite
   iff that part is), the largest asymmetry ``max |P - P^T|`` (absolute and relative to ``max |P|``), the
   smallest diagonal entry. Printed per reporting interval (``--every`` hours; default: 10 intervals) and overall,
   with the EKF's resets (a non-finite state), the updates accepted and rejected. A progress bar on stderr.
   ``--hours 24`` is the full evidence (about 40 min of CPU on this host); the default 0.5 h a quick look.
   ``--angle-filters`` adds, on the same readings, each named filter as the node runs it (supervised, with its
   backup) twice, in float32 and in float64, and reports per interval the RMS and max of the difference of their
   output angles (deg) and of their fallback flags: whether float32 drifts away from float64 over the hours.

Figures are printed, never asserted (``tests/test_precision.py`` asserts the behaviour on shorter runs).
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from vimu.analysis import simulation
from vimu.firmware_sim import filters, scenarios
from vimu.firmware_sim.config import Config
from vimu.firmware_sim.filters.ekf import Ekf
from vimu.firmware_sim.filters.supervisor import Supervised

NAMES = ("cf", "ekf-gps", "ekf-mag", "ekf-gps-mag", "ahrs")
SCENARIOS = ("sine", "ride", "stepper")
THESIS_SIL_DEG = (3e-8, 6e-8)
CONVERGENCE_S = 5.0


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + 180.0) % 360.0 - 180.0


def deviation(scenario: str, name: str, duration_s: float) -> dict[str, Any]:
    """float32 - float64 output angles of ``name`` on ``scenario`` (seed 0), and each one's roll error."""
    runs = {p: simulation.simulate(scenarios.make(scenario, seed=0), name, duration_s, precision=p)
            for p in ("float64", "float32")}
    a, b = runs["float32"], runs["float64"]
    d = np.abs(_wrap(a.est - b.est))
    out: dict[str, Any] = {"scenario": scenario, "filter": name, "cycles": int(len(d))}
    for i, axis in enumerate(("roll", "pitch", "yaw")):
        out[f"{axis}_rms"] = float(np.sqrt(np.mean(d[:, i] ** 2)))
        out[f"{axis}_max"] = float(d[:, i].max())
    out["fallback_differs"] = float(np.mean(a.fallback != b.fallback))
    for p, r in runs.items():
        if r.true is not None:
            m = r.t >= CONVERGENCE_S
            out[f"roll_err_rms_{p}"] = float(np.sqrt(np.mean(_wrap(r.est[m, 0] - r.true[m, 0]) ** 2)))
    return out


def table(duration_s: float) -> list[dict[str, Any]]:
    rows = []
    print(f"1. SIL deviation float32 - float64, {duration_s:g} s per run (seed 0); thesis, Simulink vs generated C: "
          f"{THESIS_SIL_DEG[0]:g} deg, {THESIS_SIL_DEG[1]:g} deg")
    print(f"{'scenario':<8} {'filter':<12} {'roll rms':>9} {'roll max':>9} {'pitch rms':>9} {'pitch max':>9} "
          f"{'yaw rms':>9} {'yaw max':>9} {'fb diff':>7} {'err64':>7} {'err32':>7}")
    for sc in SCENARIOS:
        for name in NAMES:
            r = deviation(sc, name, duration_s)
            rows.append(r)
            print(f"{sc:<8} {name:<12} {r['roll_rms']:9.2e} {r['roll_max']:9.2e} {r['pitch_rms']:9.2e} "
                  f"{r['pitch_max']:9.2e} {r['yaw_rms']:9.2e} {r['yaw_max']:9.2e} {r['fallback_differs']:7.4f} "
                  f"{r.get('roll_err_rms_float64', math.nan):7.4f} {r.get('roll_err_rms_float32', math.nan):7.4f}")
    print("(deg; fb diff: share of cycles whose fallback flag differs; err: roll RMS error against the truth)")
    return rows


def covariance_figures(p: np.ndarray) -> tuple[float, float, float, float, float]:
    """(min eigenvalue of the symmetric part, its condition number, max |P - P^T|, that / max |P|, min diag)."""
    p64 = p.astype(np.float64)
    asym = float(np.abs(p64 - p64.T).max())
    ev = np.linalg.eigvalsh(0.5 * (p64 + p64.T))
    cond = float(ev[-1] / ev[0]) if ev[0] > 0 else math.inf
    return float(ev[0]), cond, asym, asym / float(np.abs(p64).max()), float(np.diag(p64).min())


class Track:
    """The extremes of the covariance figures over an interval."""

    def __init__(self) -> None:
        self.min_eig = math.inf
        self.max_cond = 0.0
        self.max_asym = 0.0
        self.max_asym_rel = 0.0
        self.min_diag = math.inf
        self.checks = 0

    def add(self, p: np.ndarray) -> None:
        e, c, a, ar, d = covariance_figures(p)
        self.min_eig = min(self.min_eig, e)
        self.max_cond = max(self.max_cond, c)
        self.max_asym = max(self.max_asym, a)
        self.max_asym_rel = max(self.max_asym_rel, ar)
        self.min_diag = min(self.min_diag, d)
        self.checks += 1

    def as_dict(self) -> dict[str, float]:
        return {"min_eig": self.min_eig, "max_cond": self.max_cond, "max_asym": self.max_asym,
                "max_asym_rel": self.max_asym_rel, "min_diag": self.min_diag, "checks": self.checks}


def _progress(done: float, total: float, t0: float, extra: str) -> None:
    width = 30
    k = int(width * done / total) if total else width
    el = time.perf_counter() - t0
    eta = el * (total - done) / done if done else 0.0
    sys.stderr.write(f"\r[{'#' * k}{'.' * (width - k)}] {done:6.2f} / {total:g} h  {el / 60:5.1f} min, "
                     f"eta {eta / 60:5.1f} min  {extra}")
    sys.stderr.flush()


class Deviation:
    """float32 - float64 output angles of one filter over an interval."""

    def __init__(self) -> None:
        self.sq = np.zeros(3)
        self.max = np.zeros(3)
        self.n = 0
        self.fb = 0

    def add(self, a: Any, b: Any) -> None:
        d = np.abs(_wrap(np.array([a.roll - b.roll, a.pitch - b.pitch, a.yaw - b.yaw])))
        self.sq += d * d
        self.max = np.maximum(self.max, d)
        self.n += 1
        self.fb += a.fallback != b.fallback

    def as_dict(self) -> dict[str, Any]:
        rms = np.sqrt(self.sq / max(self.n, 1))
        return {"rms": rms.tolist(), "max": self.max.tolist(), "fallback_differs": self.fb / max(self.n, 1)}


def long_run(hours: float, names: list[str], every_h: float | None = None, seed: int = 0,
             angle_names: list[str] | None = None) -> dict[str, Any]:
    """The bare float32 EKFs of ``names`` on ``hours`` of the ride; covariance figures once a virtual second;
    the filters of ``angle_names`` in float32 and float64, their output angles compared every cycle."""
    node = simulation.make_node(scenarios.make("ride", seed=seed), "cf", seed=seed)  # cf: the cheapest filter
    ekfs: dict[str, Ekf] = {}
    for name in names:
        sup = filters.make(filters.CODES[name], Config(), dtype=np.float32)
        assert isinstance(sup, Supervised)
        ekfs[name] = sup.ekf
    pairs = {name: tuple(filters.make(filters.CODES[name], Config(), dtype=d) for d in (np.float32, np.float64))
             for name in angle_names or []}
    dev = {name: Deviation() for name in pairs}
    period = node.scheduler.period_ns * 1e-9
    n = int(round(hours * 3600.0 / period))
    per_check = int(round(1.0 / period))
    every = every_h if every_h else hours / 10
    per_report = max(per_check, int(round(every * 3600.0 / period)))
    interval = {k: Track() for k in ekfs}
    overall = {k: Track() for k in ekfs}
    reports: list[dict[str, Any]] = []
    print(f"\n2. Long run: {hours:g} h of the ride in virtual time ({n:,} cycles), float32 EKFs {', '.join(names)}; "
          f"P checked once a second{'; float32 vs float64 outputs of ' + ', '.join(pairs) if pairs else ''}")
    print(f"{'t (h)':>6} {'filter':<12} {'min eig':>10} {'max cond':>9} {'max asym':>9} {'asym rel':>9} "
          f"{'min diag':>10} {'resets':>6} {'v fgt':>5} {'accepted':>16} {'rejected':>16}")
    prev: float | None = None
    t0 = time.perf_counter()
    for k in range(n):
        node.scheduler.run_cycle()
        s = node.sample
        assert s is not None
        dt = period if prev is None else s.t - prev
        prev = s.t
        for e in ekfs.values():
            e.advance(s, dt)
        for name, (f32, f64) in pairs.items():
            dev[name].add(f32.step(s, dt), f64.step(s, dt))
        if (k + 1) % per_check == 0:
            for name, e in ekfs.items():
                if e.initialised:
                    interval[name].add(e.P)
                    overall[name].add(e.P)
        if (k + 1) % per_report == 0 or k == n - 1:
            th = (k + 1) * period / 3600.0
            sys.stderr.write("\r" + " " * 100 + "\r")
            for name, e in ekfs.items():
                tr = interval[name]
                row = {"t_h": th, "filter": name, **tr.as_dict(), "resets": e.resets,
                       "velocity_resets": e.velocity_resets,
                       "accepted": dict(e.accepted), "rejected": dict(e.rejected)}
                reports.append(row)
                acc = "/".join(str(v) for v in e.accepted.values())
                rej = "/".join(str(v) for v in e.rejected.values())
                print(f"{th:6.3f} {name:<12} {tr.min_eig:10.3e} {tr.max_cond:9.2e} {tr.max_asym:9.2e} "
                      f"{tr.max_asym_rel:9.2e} {tr.min_diag:10.3e} {e.resets:6d} {e.velocity_resets:5d} "
                      f"{acc:>16} {rej:>16}",
                      flush=True)
                interval[name] = Track()
            for name, dv in dev.items():
                dd = dv.as_dict()
                reports.append({"t_h": th, "filter": name, "angles": dd})
                print(f"{th:6.3f} {name:<12} float32 - float64 (deg): rms roll/pitch/yaw "
                      f"{'/'.join(f'{v:.2e}' for v in dd['rms'])}  max {'/'.join(f'{v:.2e}' for v in dd['max'])}  "
                      f"fallback differs {dd['fallback_differs']:.4f}", flush=True)
                dev[name] = Deviation()
        if k % 20_000 == 0:
            _progress(k * period / 3600.0, hours, t0, f"{k / max(time.perf_counter() - t0, 1e-9):,.0f} cycles/s")
    sys.stderr.write("\n")
    print("overall:")
    for name, tr in overall.items():
        print(f"  {name:<12} min eig {tr.min_eig:.3e}  max cond {tr.max_cond:.2e}  max |P - P^T| {tr.max_asym:.2e} "
              f"({tr.max_asym_rel:.2e} of max |P|)  min diag {tr.min_diag:.3e}  resets {ekfs[name].resets}  "
              f"velocity forgotten {ekfs[name].velocity_resets}  "
              f"({tr.checks} checks; PD throughout: {'yes' if tr.min_eig > 0 else 'NO'})")
    print("(accepted/rejected: gps/mag[/course]; v fgt: the velocity forgotten, its variance past (100 m/s)^2; "
          "eigenvalues of P in its units: (m/s)^2, rad^2, (rad/s)^2, (m/s^2)^2)")
    return {"hours": hours, "reports": reports, "overall": {k: v.as_dict() for k, v in overall.items()},
            "cpu_s": time.perf_counter() - t0}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0, help="seconds per SIL run of the table")
    ap.add_argument("--hours", type=float, default=0.5, help="virtual hours of the long run (24: the evidence)")
    ap.add_argument("--every", type=float, default=None, help="reporting interval of the long run, hours")
    ap.add_argument("--filters", default="ekf-gps,ekf-mag,ekf-gps-mag", help="EKFs of the long run")
    ap.add_argument("--angle-filters", default="", help="filters run in float32 and float64 in the long run, "
                    "their outputs compared (e.g. ahrs,ekf-gps)")
    ap.add_argument("--skip-table", action="store_true")
    ap.add_argument("--skip-long", action="store_true")
    ap.add_argument("--json", action="store_true", help="print JSON only (the tables not)")
    ap.add_argument("-o", "--out", type=Path, metavar="FILE.json", help="also write the figures to this file")
    args = ap.parse_args(argv)
    out: dict[str, Any] = {}
    # the tables are printed as the runs go; with --json they go nowhere, and stdout carries the JSON only
    with contextlib.redirect_stdout(io.StringIO() if args.json else sys.stdout):
        if not args.skip_table:
            out["table"] = table(args.duration)
        if not args.skip_long:
            out["long"] = long_run(args.hours, [f for f in args.filters.split(",") if f], args.every,
                                   angle_names=[f for f in args.angle_filters.split(",") if f])
    text = json.dumps(out, indent=1, default=str)
    if args.out is not None:
        args.out.write_text(text)
    if args.json:
        print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
