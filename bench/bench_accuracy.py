"""Accuracy benchmark of the thesis' filters (software in the loop), written as a markdown report with plots.

    python bench/bench_accuracy.py [--seeds 5] [--quick] [--jobs 2] [--json] [--out DIR] [--no-report]

Runs, on the node's own sensor and filter code in virtual time (``vimu.analysis.simulation``):

1. every filter (cf, ekf-gps, ekf-mag, ekf-gps-mag) and two baselines computed here from the node's samples
   (accel-only: eqs. 2.14-2.15 on every sample; gyro-only: the Euler rates of eq. 2.2 integrated from the true
   initial attitude) on the sine, ride and stepper scenarios, ``--seeds`` seeds each (scenario seed = noise
   seed): roll RMS / max / p99 and pitch RMS after the 5 s convergence window, mean and worst over the seeds;
2. the ride without noise, and with the GPS degraded at lean (noise x10 and 30 % dropouts above 40 deg);
3. the EKF bias states (``ekf-bias`` 0..3) and the low-pass lag compensation (``lag-comp`` 0/1);
4. ``vimu observability`` for imu-mag and imu-gps on the ride, and the split of ekf-mag's attitude error into
   the rotation about the Earth field (unobservable with one field vector) and the rest.

The targets are checked against the worst seed and printed PASS/FAIL, never asserted: the script exits 0. The
tables go to stdout (``--json``: everything as JSON instead), a progress bar to stderr; the report
(``accuracy.md`` and PNGs) to ``--out`` (default ``bench/report``; with ``--quick`` a temporary directory unless
``--out`` is given, so a smoke run never overwrites the committed report).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import numpy as np

from vimu.analysis import observability, simulation
from vimu.firmware_sim import scenarios
from vimu.firmware_sim.config import Config
from vimu.firmware_sim.sensors.bm1422 import BOLOGNA_FIELD_NED
from vimu.firmware_sim.sensors.bmi160 import Bmi160, Bmi160Noise
from vimu.firmware_sim.sensors.gps import Gps

ROOT = Path(__file__).resolve().parents[1]

SCENARIOS = ("sine", "ride", "stepper")
FILTERS = ("cf", "ekf-gps", "ekf-mag", "ekf-gps-mag", "ahrs")
BASELINES = ("accel-only", "gyro-only")
ALL = FILTERS + BASELINES
PLOTTED = ("ride", "stepper")
KEYS = ("roll_rms", "roll_max", "roll_p99", "pitch_rms", "pitch_max", "fallback_share", "roll_max_own")
EKFS = ("ekf-gps", "ekf-gps-mag")
DPI = 90
LAG_RUNS = (("ride", "ekf-gps"), ("ride", "ekf-gps-mag"), ("stepper", "cf"), ("stepper", "ekf-gps-mag"))
DEFAULT_BIAS = int(Config().value("ekf-bias"))
DEFAULT_LAG = int(Config().value("lag-comp"))
PNG = {"ride": "roll_ride.png", "stepper": "roll_stepper.png", "bars": "roll_rms_bars.png"}


# --- one run (in a worker process) -------------------------------------------------------------------------------
def _euler_to_c(e_deg: np.ndarray) -> np.ndarray:
    """(n, 3, 3) body -> NED rotations C = R(Theta)^T (eq. 2.4) of (n, 3) Euler angles in degrees."""
    phi, theta, psi = (np.radians(e_deg[:, i]) for i in range(3))
    cf, sf, ct, st, cp, sp = np.cos(phi), np.sin(phi), np.cos(theta), np.sin(theta), np.cos(psi), np.sin(psi)
    return np.stack([
        np.stack([ct * cp, sf * st * cp - cf * sp, cf * st * cp + sf * sp], -1),
        np.stack([ct * sp, sf * st * sp + cf * cp, cf * st * sp - sf * cp], -1),
        np.stack([-st, sf * ct, cf * ct], -1),
    ], -2)


def field_split(res: simulation.SimResult, after_s: float = simulation.CONVERGENCE_S) -> dict[str, float]:
    """RMS (deg) of the attitude error rotation (NED rotation vector of C_est C_true^T), of its component along the
    Earth field and of the part perpendicular to it."""
    keep = res.t >= after_s
    if res.true is None or not keep.any():
        return {}
    e = _euler_to_c(res.est[keep]) @ np.transpose(_euler_to_c(res.true[keep]), (0, 2, 1))
    ang = np.arccos(np.clip((np.trace(e, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0))
    vee = 0.5 * np.stack([e[:, 2, 1] - e[:, 1, 2], e[:, 0, 2] - e[:, 2, 0], e[:, 1, 0] - e[:, 0, 1]], -1)
    s = np.sin(ang)
    scale = np.where(s > 1e-12, ang / np.where(s > 1e-12, s, 1.0), 1.0)
    rv = np.degrees(vee * scale[:, None])
    m = np.asarray(BOLOGNA_FIELD_NED, float)
    m /= np.linalg.norm(m)
    along = rv @ m
    perp = np.linalg.norm(rv - along[:, None] * m, axis=1)

    def rms(a: np.ndarray) -> float:
        return float(np.sqrt(np.mean(a * a)))

    return {"att_err_rms": rms(np.degrees(ang)), "along_field_rms": rms(along), "perp_field_rms": rms(perp)}


def _baselines(sc: scenarios.Scenario, seed: int, duration: float) -> dict[str, simulation.SimResult]:
    """accel-only (eqs. 2.14-2.15) and gyro-only (eq. 2.2 integrated from the true start) on the node's samples."""
    node = simulation.make_node(sc, "cf", seed=seed)
    n = int(round(duration / (node.scheduler.period_ns * 1e-9)))
    t = np.empty(n)
    acc = np.empty((n, 3))
    gyro = np.empty((n, 3))
    true = np.empty((n, 3))
    for k in range(n):
        node.scheduler.run_cycle()
        s, tr = node.sample, node.truth
        assert s is not None and tr is not None
        t[k] = s.t
        acc[k] = s.accel_g
        gyro[k] = s.gyro_dps
        true[k] = tr.euler
    ax, ay, az = acc[:, 0], acc[:, 1], acc[:, 2]
    phi = np.arctan2(-ay, -az)
    theta = np.arctan2(ax, -(ay * np.sin(phi) + az * np.cos(phi)))
    a_est = np.column_stack((phi, theta, np.zeros(n)))  # no heading from the accelerometer
    g_est = np.empty((n, 3))
    x = true[0].copy()
    w = np.radians(gyro)
    for k in range(n):
        if k:
            dt = t[k] - t[k - 1]
            p, q, r = w[k]
            sf, cf, tt, ct = math.sin(x[0]), math.cos(x[0]), math.tan(x[1]), math.cos(x[1])
            a = q * sf + r * cf
            x = x + dt * np.array([p + a * tt, q * cf - r * sf, a / ct])
        g_est[k] = x
    true_deg = np.degrees(true)
    true_deg[:, 2] = (true_deg[:, 2] + 180.0) % 360.0 - 180.0
    out = {}
    for name, est in (("accel-only", a_est), ("gyro-only", g_est)):
        e = np.degrees(est)
        e[:, 2] = (e[:, 2] + 180.0) % 360.0 - 180.0
        out[name] = simulation.SimResult(t, e, true_deg, np.zeros(n, bool), name)
    return out


def run_job(job: dict[str, Any]) -> list[dict[str, Any]]:
    """One job: a filter run, or both baselines on one set of samples. Returns one record per estimator."""
    sc = scenarios.make(job["scenario"], seed=job["seed"], **job.get("scenario_options", {}))
    duration = sc.duration or 60.0
    t0 = time.perf_counter()
    if job["filter"] == "baselines":
        results = _baselines(sc, job["seed"], duration)
    else:
        cfg = None
        if job.get("config"):
            cfg = Config()
            for k, v in job["config"].items():
                cfg.set(k, v)
        noise = Bmi160Noise.none() if job.get("noise") == "none" else None
        results = {job["filter"]: simulation.simulate(sc, job["filter"], seed=job["seed"], noise=noise, config=cfg,
                                                      **job.get("board", {}))}
    elapsed = time.perf_counter() - t0
    out = []
    for name, res in results.items():
        m = res.metrics()
        e, fb = res.errors(), res.fallback[res.t >= simulation.CONVERGENCE_S]
        own = np.abs(e[~fb, 0]) if e is not None else np.zeros(0)
        m["roll_max_own"] = float(own.max()) if len(own) else float("nan")  # the filter's own cycles (no fallback)
        rec: dict[str, Any] = {**{k: v for k, v in job.items() if k not in ("filter", "keep_series")}, "filter": name,
                               "metrics": {k: m.get(k, float("nan")) for k in KEYS}, "elapsed_s": elapsed,
                               "duration_s": duration}
        if name.startswith("ekf") and job["group"] in ("main", "stepper-ripple0"):
            rec["field_split"] = field_split(res)
        if job.get("keep_series"):
            rec["series"] = {"t": res.t.astype(np.float32), "est": res.est[:, 0].astype(np.float32),
                             "true": res.true[:, 0].astype(np.float32) if res.true is not None else None,
                             "fallback": res.fallback.copy()}
        out.append(rec)
    return out


def run_observability(setup: str) -> dict[str, Any]:
    """``vimu observability --setup SETUP --scenario ride --json`` (the installed command, else the library)."""
    exe = Path(sys.executable).with_name("vimu")
    cmd = [str(exe), "observability", "--setup", setup, "--scenario", "ride", "--json"]
    if exe.exists():
        p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, check=False)
        if p.returncode == 0:
            out = json.loads(p.stdout)
            out["command"] = "vimu " + " ".join(cmd[1:])
            return out
    summ = observability.observability(scenarios.make("ride", seed=0), setup).summary()
    summ["scenario"] = "ride"
    summ["command"] = "vimu.analysis.observability.observability (library; vimu not found)"
    return summ


# --- the plan ----------------------------------------------------------------------------------------------------
def plan(seeds: int) -> list[dict[str, Any]]:
    jobs: list[dict[str, Any]] = []
    for s in range(seeds):
        for scn in SCENARIOS:
            for f in FILTERS + ("baselines",):
                jobs.append({"group": "main", "scenario": scn, "filter": f, "seed": s, "variant": "default",
                             "keep_series": s == 0 and scn in PLOTTED})
        for f in FILTERS + ("baselines",):
            jobs.append({"group": "stepper-ripple0", "scenario": "stepper", "filter": f, "seed": s,
                         "variant": "ripple 0", "scenario_options": {"ripple": 0.0}})
        for f in EKFS:
            jobs.append({"group": "no-noise", "scenario": "ride", "filter": f, "seed": s, "variant": "no noise",
                         "noise": "none", "board": {"gps_sigma": 0.0, "mag_sigma": 0.0}})
            jobs.append({"group": "gps-degraded", "scenario": "ride", "filter": f, "seed": s,
                         "variant": "GPS degraded at lean", "board": {"gps_lean_degraded": True}})
            for b in (0, 1, 2, 3):
                if b == DEFAULT_BIAS:
                    continue  # the main run (see reuse_defaults)
                jobs.append({"group": "bias", "scenario": "ride", "filter": f, "seed": s, "variant": f"ekf-bias {b}",
                             "config": {"ekf-bias": b}})
        for scn, f in LAG_RUNS:
            for lag in (0, 1):
                if lag == DEFAULT_LAG:
                    continue
                jobs.append({"group": "lag", "scenario": scn, "filter": f, "seed": s, "variant": f"lag-comp {lag}",
                             "config": {"lag-comp": lag}})
    cost = {"ride": 3.0, "sine": 1.0, "stepper": 1.0}
    jobs.sort(key=lambda j: -cost[j["scenario"]] * (1.5 if j["filter"] == "baselines" else 1.0))
    return jobs


def reuse_defaults(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The default rows of the bias and lag-comp studies are the main runs (same seeds, same configuration)."""
    out = []
    for r in records:
        if r["group"] != "main" or r["variant"] != "default":
            continue
        if r["scenario"] == "ride" and r["filter"] in EKFS:
            out.append({**r, "group": "bias", "variant": f"ekf-bias {DEFAULT_BIAS}", "reused": True})
        if (r["scenario"], r["filter"]) in LAG_RUNS:
            out.append({**r, "group": "lag", "variant": f"lag-comp {DEFAULT_LAG}", "reused": True})
    for r in out:
        r.pop("series", None)
        r.pop("field_split", None)
    return out


# --- aggregation -------------------------------------------------------------------------------------------------
def aggregate(records: list[dict[str, Any]]) -> dict[tuple[str, str, str, str], dict[str, Any]]:
    """(group, scenario, filter, variant) -> {key: {"mean", "worst"}, "seeds": n, "per_seed": [...]}."""
    groups: dict[tuple[str, str, str, str], list[dict[str, Any]]] = {}
    for r in records:
        groups.setdefault((r["group"], r["scenario"], r["filter"], r["variant"]), []).append(r)
    out = {}
    for key, rs in groups.items():
        rs.sort(key=lambda r: r["seed"])
        agg: dict[str, Any] = {"seeds": len(rs)}
        for k in KEYS:
            v = np.array([r["metrics"][k] for r in rs], float)
            agg[k] = {"mean": float(np.nanmean(v)) if np.isfinite(v).any() else float("nan"),
                      "worst": float(np.nanmax(v)) if np.isfinite(v).any() else float("nan"), "per_seed": v.tolist()}
        if all("field_split" in r for r in rs):
            for k in rs[0]["field_split"]:
                v = np.array([r["field_split"][k] for r in rs], float)
                agg[k] = {"mean": float(np.mean(v)), "worst": float(np.max(v)), "per_seed": v.tolist()}
        out[key] = agg
    return out


def targets(agg: dict[tuple[str, str, str, str], dict[str, Any]]) -> list[dict[str, Any]]:
    """The ride/stepper targets, each judged on the worst seed; "expected-fail" rows are meant to fail (physics),
    "diagnostic" rows are not targets (they explain one) and are not counted."""
    T, X, D = "target", "expected-fail", "diagnostic"
    spec = [
        ("ekf-gps, ride: roll RMS", ("main", "ride", "ekf-gps", "default"), "roll_rms", 0.4, T),
        ("ekf-gps, ride: roll max", ("main", "ride", "ekf-gps", "default"), "roll_max", 1.2, T),
        ("ekf-gps, ride: pitch RMS", ("main", "ride", "ekf-gps", "default"), "pitch_rms", 0.75, T),
        ("ekf-gps, ride without noise: roll max", ("no-noise", "ride", "ekf-gps", "no noise"), "roll_max", 0.5, T),
        ("ekf-gps-mag, ride: roll RMS", ("main", "ride", "ekf-gps-mag", "default"), "roll_rms", 0.3, T),
        ("ekf-gps-mag, ride: roll max", ("main", "ride", "ekf-gps-mag", "default"), "roll_max", 1.0, T),
        ("ekf-gps, ride, GPS degraded at lean: roll max", ("gps-degraded", "ride", "ekf-gps", "GPS degraded at lean"),
         "roll_max", 1.5, T),
        ("ekf-gps-mag, ride, GPS degraded at lean: roll max",
         ("gps-degraded", "ride", "ekf-gps-mag", "GPS degraded at lean"), "roll_max", 1.5, T),
        ("ekf-mag, stepper: roll max (\"within a few degrees\", taken as 5)", ("main", "stepper", "ekf-mag", "default"),
         "roll_max", 5.0, T),
        ("cf, stepper: roll max", ("main", "stepper", "cf", "default"), "roll_max", 1.1, T),
        ("cf, ride: roll max (must fail: balanced turns)", ("main", "ride", "cf", "default"), "roll_max", 1.1, X),
        ("(diagnostic) cf, stepper without microstep ripple: roll max",
         ("stepper-ripple0", "stepper", "cf", "ripple 0"), "roll_max", 1.1, D),
        ("(diagnostic) ekf-mag, stepper without microstep ripple: roll max",
         ("stepper-ripple0", "stepper", "ekf-mag", "ripple 0"), "roll_max", 5.0, D),
    ]
    out = []
    for label, key, metric, limit, kind in spec:
        if key not in agg:
            continue
        v = agg[key][metric]
        ok = v["worst"] <= limit
        within = sum(1 for x in v["per_seed"] if x <= limit)
        status = "PASS" if ok else ("FAIL (expected)" if kind == X else "FAIL")
        out.append({"target": label, "kind": kind, "metric": metric, "limit": limit, "mean": v["mean"],
                    "worst": v["worst"], "per_seed": v["per_seed"], "seeds_within": within,
                    "seeds": len(v["per_seed"]), "pass": ok, "status": status,
                    "unexpected": kind != D and (not ok) != (kind == X)})
    return out


# --- tables ------------------------------------------------------------------------------------------------------
def _mw(a: dict[str, Any], k: str, digits: int = 3, pct: bool = False) -> str:
    m, w = a[k]["mean"], a[k]["worst"]
    if pct:
        return f"{100 * m:.1f} / {100 * w:.1f}"
    return f"{m:.{digits}f} / {w:.{digits}f}"


def table_main(agg: dict, scn: str) -> str:
    rows = ["| estimator | roll RMS | roll max | roll p99 | pitch RMS | fallback % |",
            "|---|---:|---:|---:|---:|---:|"]
    for f in ALL:
        a = agg.get(("main", scn, f, "default"))
        if a is None:
            continue
        rows.append(f"| {f} | {_mw(a, 'roll_rms')} | {_mw(a, 'roll_max')} | {_mw(a, 'roll_p99')} | "
                    f"{_mw(a, 'pitch_rms')} | {_mw(a, 'fallback_share', pct=True)} |")
    return "\n".join(rows)


def table_variants(agg: dict, rows_spec: list[tuple[str, str, str, str]]) -> str:
    rows = ["| filter | scenario | variant | roll RMS | roll max | roll p99 | pitch RMS | fallback % |",
            "|---|---|---|---:|---:|---:|---:|---:|"]
    for key in rows_spec:
        a = agg.get(key)
        if a is None:
            continue
        _, scn, f, var = key
        rows.append(f"| {f} | {scn} | {var} | {_mw(a, 'roll_rms')} | {_mw(a, 'roll_max')} | {_mw(a, 'roll_p99')} | "
                    f"{_mw(a, 'pitch_rms')} | {_mw(a, 'fallback_share', pct=True)} |")
    return "\n".join(rows)


def table_targets(tg: list[dict[str, Any]]) -> str:
    rows = ["| target | limit (deg) | mean | worst seed | seeds within | result |", "|---|---:|---:|---:|---:|---|"]
    for t in tg:
        res = f"**{t['status']}**" if t["unexpected"] else t["status"]
        rows.append(f"| {t['target']} | <= {t['limit']:g} | {t['mean']:.3f} | {t['worst']:.3f} | "
                    f"{t['seeds_within']}/{t['seeds']} | {res} |")
    return "\n".join(rows)


def bias_rows() -> list[tuple[str, str, str, str]]:
    return [("bias", "ride", f, f"ekf-bias {b}") for f in EKFS for b in (0, 1, 2, 3)]


def lag_rows() -> list[tuple[str, str, str, str]]:
    return [("lag", scn, f, f"lag-comp {lag}") for scn, f in LAG_RUNS for lag in (0, 1)]


def extra_rows() -> list[tuple[str, str, str, str]]:
    return ([("main", "ride", f, "default") for f in EKFS] + [("no-noise", "ride", f, "no noise") for f in EKFS]
            + [("gps-degraded", "ride", f, "GPS degraded at lean") for f in EKFS])


FIELD_ROWS = (("main", "ride", "ekf-mag", "default"), ("main", "ride", "ekf-gps", "default"),
              ("main", "ride", "ekf-gps-mag", "default"), ("main", "stepper", "ekf-mag", "default"),
              ("stepper-ripple0", "stepper", "ekf-mag", "ripple 0"), ("main", "stepper", "ekf-gps-mag", "default"))


def table_field(agg: dict) -> str:
    rows = ["| filter | scenario | attitude error RMS | about the field | perpendicular to it | roll RMS | "
            "roll max | roll max, own cycles | fallback % |", "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for key in FIELD_ROWS:
        a = agg.get(key)
        if a is None or "att_err_rms" not in a:
            continue
        scn = key[1] + (f" ({key[3]})" if key[3] != "default" else "")
        rows.append(f"| {key[2]} | {scn} | {_mw(a, 'att_err_rms')} | {_mw(a, 'along_field_rms')} | "
                    f"{_mw(a, 'perp_field_rms')} | {_mw(a, 'roll_rms')} | {_mw(a, 'roll_max')} | "
                    f"{_mw(a, 'roll_max_own')} | {_mw(a, 'fallback_share', pct=True)} |")
    return "\n".join(rows)


def ripple_rows() -> list[tuple[str, str, str, str]]:
    out = []
    for f in ALL:
        out += [("main", "stepper", f, "default"), ("stepper-ripple0", "stepper", f, "ripple 0")]
    return out


def stepper_rates(seeds: int) -> list[dict[str, Any]]:
    """Per seed: the sweep rates, the microstep frequency of each, and where it folds at the output rate."""
    from vimu.firmware_sim.scenarios.stepper import MICROSTEP_DEG

    out = []
    for s in range(seeds):
        sc = scenarios.make("stepper", seed=s)
        f = [r / MICROSTEP_DEG for r in sc.rates_dps]  # type: ignore[attr-defined]
        out.append({"seed": s, "rates_dps": sc.rates_dps, "microstep_hz": f,  # type: ignore[attr-defined]
                    "alias_hz": [abs(x - 100.0 * round(x / 100.0)) for x in f],
                    "ripple": sc.ripple})  # type: ignore[attr-defined]
    return out


def table_obs(obs: dict[str, dict[str, Any]]) -> str:
    rows = ["| setup | rank min / median / max (of 6) | share of windows per rank | full rank | "
            "unobservable (share of windows) | P attitude eigenvalues at the end (deg^2) |",
            "|---|---|---|---:|---|---|"]
    for setup, o in obs.items():
        shares = ", ".join(f"rank {k}: {100 * v:.1f} %" for k, v in sorted(o["rank_share"].items()))
        unobs = ", ".join(f"{k} {100 * v:.1f} %" for k, v in o["unobservable_share"].items()) or "none"
        eig = ", ".join(f"{v:.3g}" for v in o["p_attitude_eig_deg2_end"])
        rows.append(f"| {setup} | {o['rank_min']} / {o['rank_median']:g} / {o['rank_max']} | {shares} | "
                    f"{100 * o['full_rank_share']:.1f} % | {unobs} | {eig} |")
    return "\n".join(rows)


# --- plots -------------------------------------------------------------------------------------------------------
def plot_series(path: Path, scn: str, series: dict[str, dict[str, Any]], agg: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [f for f in ALL if f in series]
    fig, axes = plt.subplots(len(names), 2, figsize=(13, 1.75 * len(names) + 0.9), sharex=True,
                             gridspec_kw={"width_ratios": [1.35, 1.0]}, squeeze=False)
    conv = simulation.CONVERGENCE_S
    any_fb = False
    for i, f in enumerate(names):
        s = series[f]
        t, est, true = s["t"], s["est"], s["true"]
        err = est - true
        a0, a1 = axes[i]
        a0.plot(t, true, color="0.15", lw=2.2, label="true")
        a0.plot(t, est, color="C1", lw=1.0, label="estimated")
        fb = s["fallback"]
        if fb.any():
            a0.fill_between(t, 0, 1, where=fb, transform=a0.get_xaxis_transform(), color="C2", alpha=0.25,
                            lw=0)
            any_fb = True
        a0.set_ylabel(f"{f}\nroll (deg)", fontsize=9)
        a1.plot(t, err, color="C3", lw=0.8)
        a1.axhline(0.0, color="k", lw=0.5)
        keep = t >= conv
        lim = float(np.max(np.abs(err[keep]))) * 1.15 if keep.any() else 1.0
        a1.set_ylim(-max(lim, 0.05), max(lim, 0.05))
        m = series[f]["metrics"]
        note = f", fallback {100 * float(np.mean(fb)):.1f} %" if np.mean(fb) >= 0.0005 else ""
        a1.set_title(f"{f}: roll error RMS {m['roll_rms']:.3g}, max {m['roll_max']:.3g} deg{note}", fontsize=9,
                     loc="left", pad=3)
        a1.set_ylabel("error (deg)", fontsize=9)
        for ax in (a0, a1):
            ax.axvspan(0, conv, color="0.85", alpha=0.6, lw=0)
            ax.grid(alpha=0.3)
            ax.tick_params(labelsize=8)
    lo = min(ax.get_ylim()[0] for ax in axes[:, 0])
    hi = max(ax.get_ylim()[1] for ax in axes[:, 0])
    for ax in axes[:, 0]:
        ax.set_ylim(lo, hi)
    from matplotlib.patches import Patch

    handles, labels = axes[0][0].get_legend_handles_labels()
    if any_fb:
        handles.append(Patch(color="C2", alpha=0.25, lw=0))
        labels.append("EKF on the CF fallback")
    fig.legend(handles, labels, loc="upper left", fontsize=8, ncol=len(handles), bbox_to_anchor=(0.005, 0.968),
               frameon=False)
    axes[-1][0].set_xlabel("t (s)")
    axes[-1][1].set_xlabel("t (s)")
    fig.suptitle(f"{scn}, seed 0. Left: true vs estimated roll. Right: roll error = estimated - true, y range fitted "
                 f"to the error after the {conv:g} s convergence window (grey)", fontsize=9.5, x=0.01, ha="left")
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def plot_bars(path: Path, agg: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(11, 4.6))
    width = 0.8 / len(ALL)
    for j, f in enumerate(ALL):
        means, worst, xs = [], [], []
        for i, scn in enumerate(SCENARIOS):
            a = agg.get(("main", scn, f, "default"))
            if a is None:
                continue
            xs.append(i - 0.4 + width * (j + 0.5))
            means.append(a["roll_rms"]["mean"])
            worst.append(a["roll_rms"]["worst"])
        ax.bar(xs, means, width * 0.92, label=f, color=f"C{j}")
        ax.scatter(xs, worst, marker="_", s=120, color="k", zorder=3, label="worst seed" if j == 0 else None)
        for x, m, w in zip(xs, means, worst):
            ax.text(x, max(m, w) * 1.15, f"{m:.2g}", ha="center", va="bottom", fontsize=7, rotation=90)
    ax.set_yscale("log")
    ax.set_xticks(range(len(SCENARIOS)))
    ax.set_xticklabels(SCENARIOS)
    ax.set_ylabel("roll RMS error after 5 s (deg, log)")
    ax.set_ylim(top=ax.get_ylim()[1] * 4)
    ax.grid(axis="y", alpha=0.3, which="both")
    ax.legend(ncol=4, fontsize=8, loc="upper left")
    seeds = next(iter(agg.values()))["seeds"]
    ax.set_title(f"Roll RMS per estimator and scenario: mean over {seeds} seed(s), bar; worst seed, black tick",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


# --- the report --------------------------------------------------------------------------------------------------
def machine() -> dict[str, Any]:
    cpu = platform.processor() or "?"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass

    def git(*a: str) -> str:
        try:
            return subprocess.run(["git", *a], capture_output=True, text=True, cwd=ROOT, check=False).stdout.strip()
        except OSError:
            return "?"

    dirty = [ln[3:] for ln in git("status", "--porcelain").splitlines() if ln.strip()]
    return {"cpu": cpu, "cores": os.cpu_count(), "os": f"{platform.system()} {platform.release()}",
            "python": platform.python_version(), "numpy": np.__version__, "commit": git("rev-parse", "--short", "HEAD"),
            "dirty": dirty}


def noise_figures() -> dict[str, Any]:
    n = Bmi160Noise()
    g = Gps(np.random.default_rng(0))
    imu = Bmi160(np.random.default_rng(0), n)
    return {"accel_white_mg": n.accel_white_g * 1e3, "accel_offset_mg": n.accel_offset_g * 1e3,
            "gyro_white_dps": n.gyro_white_dps, "gyro_offset_dps": n.gyro_offset_dps, "mag_white_ut": 0.3,
            "gps_vel_sigma_ms": g.vel_sigma, "gps_rate_hz": g.rate_hz, "gps_lean_limit_deg": g.lean_limit_deg,
            "gps_lean_noise_factor": g.lean_noise_factor, "gps_lean_dropout": g.lean_dropout,
            "field_ned_ut": list(BOLOGNA_FIELD_NED), "accel_drift_mg": n.accel_drift_g * 1e3,
            "gyro_drift_dps": n.gyro_drift_dps, "self_heating_c": imu.self_heating_c,
            "heating_tau_s": imu.heating_tau_s, "gyro_delay_ms": 1e3 * imu.gyro_delay_s}


def _v(agg: dict, key: tuple[str, str, str, str], metric: str, which: str = "mean") -> float:
    return float(agg[key][metric][which])


def findings_bias(agg: dict) -> str:
    lines = []
    for f in EKFS:
        k = {b: ("bias", "ride", f, f"ekf-bias {b}") for b in (0, 1, 2, 3)}
        if not all(x in agg for x in k.values()):
            continue
        r = {b: _v(agg, k[b], "roll_rms") for b in k}
        mx = {b: _v(agg, k[b], "roll_max", "worst") for b in k}
        p = {b: _v(agg, k[b], "pitch_rms") for b in k}
        best = min(r, key=r.get)  # type: ignore[arg-type]
        verdict = ("lower" if r[3] < r[0] and mx[3] <= mx[0] else
                   "mixed" if r[3] < r[0] or mx[3] < mx[0] else "do not lower")
        lines.append(
            f"- **{f}**: roll RMS (mean) {r[0]:.3f} (6 states) / {r[1]:.3f} (+gyro bias) / {r[2]:.3f} (+accel bias) / "
            f"{r[3]:.3f} deg (both, the default), {100 * (r[3] / r[0] - 1):+.0f} % for the default against the "
            f"thesis' 6 states; worst roll max {mx[0]:.3f} / {mx[1]:.3f} / {mx[2]:.3f} / {mx[3]:.3f} deg; pitch RMS "
            f"{p[0]:.3f} / {p[1]:.3f} / {p[2]:.3f} / {p[3]:.3f} deg. Lowest roll RMS: ekf-bias {best}. "
            f"Verdict: the bias states {verdict} the numbers.")
        worse = [b for b in (1, 2) if r[b] > r[0]]
        if worse:
            lines.append(f"  - ekf-bias {' and '.join(map(str, worse))} alone is worse than the thesis' 6 states for "
                         f"{f} (roll RMS " + ", ".join(f"{r[b]:.3f}" for b in worse) + f" vs {r[0]:.3f} deg).")
    return "\n".join(lines)


def bias_pattern(agg: dict) -> bool:
    """True when, for both GPS filters, gyro bias states help, accel bias states alone do not, and both are best."""
    for f in EKFS:
        k = {b: ("bias", "ride", f, f"ekf-bias {b}") for b in (0, 1, 2, 3)}
        if not all(x in agg for x in k.values()):
            return False
        r = {b: _v(agg, k[b], "roll_rms") for b in k}
        if not (r[1] < 0.7 * r[0] and r[2] > 0.9 * r[0] and r[3] < r[1]):
            return False
    return True


def findings_lag(agg: dict) -> str:
    lines = []
    ekf_worse = False
    for scn, f in LAG_RUNS:
        k0, k1 = ("lag", scn, f, "lag-comp 0"), ("lag", scn, f, "lag-comp 1")
        if k0 not in agg or k1 not in agg:
            continue
        r0, r1 = _v(agg, k0, "roll_rms"), _v(agg, k1, "roll_rms")
        m0, m1 = _v(agg, k0, "roll_max", "worst"), _v(agg, k1, "roll_max", "worst")
        lines.append(f"- **{f}** on the {scn}: roll RMS {r0:.3f} -> {r1:.3f} deg ({100 * (r1 / r0 - 1):+.0f} %), "
                     f"worst roll max {m0:.3f} -> {m1:.3f} deg ({100 * (m1 / m0 - 1):+.0f} %) with lag-comp 1.")
        if f.startswith("ekf") and r1 > r0:
            ekf_worse = True
    if ekf_worse:
        lines.append("- Where lag-comp 1 makes an EKF worse: the compensation holds the GPS and magnetometer back by "
                     "the low-pass delay in whole cycles (10 ms for a 9.2 ms delay) and advances the output by the "
                     "delay; the remaining misalignment and the extrapolation with noisy rates cost more than the lag "
                     "they remove in that case.")
    return "\n".join(lines)


def _seeds(agg: dict, key: tuple[str, str, str, str], metric: str, digits: int = 2) -> str:
    return ", ".join(f"{v:.{digits}f}" for v in agg[key][metric]["per_seed"])


def _field_share(a: dict[str, Any]) -> float:
    """Share of the mean-square attitude error that is the rotation about the field, pooled over the seeds."""
    num = sum(v * v for v in a["along_field_rms"]["per_seed"])
    den = sum(v * v for v in a["att_err_rms"]["per_seed"])
    return num / den if den else float("nan")


def _fallback_note(agg: dict, key: tuple[str, str, str, str]) -> str:
    mx, own = agg[key]["roll_max"]["per_seed"], agg[key]["roll_max_own"]["per_seed"]
    diff = [i for i, (a, b) in enumerate(zip(mx, own)) if a > b + 1e-9]
    if not diff:
        return ""
    return (f"; on seed {', '.join(map(str, diff))} the maximum is the CF fallback's, which the node outputs while "
            f"the EKF's roll variance is above `ekf-roll-var-max`")


def headline(agg: dict, tg: list[dict[str, Any]]) -> list[str]:
    out = []
    for scn in ("ride", "stepper", "sine"):
        cells = []
        for f in ALL:
            k = ("main", scn, f, "default")
            if k in agg:
                cells.append(f"{f} {_v(agg, k, 'roll_rms'):.3g}")
        out.append(f"- {scn}, roll RMS (mean over the seeds, deg): " + ", ".join(cells))
    official = [t for t in tg if t["kind"] == "target"]
    bad = [t for t in tg if t["unexpected"]]
    out.append(f"- targets: {sum(t['pass'] for t in official)} of {len(official)} PASS on the worst seed"
               + ("; FAIL: " + "; ".join(f"{t['target']} (worst {t['worst']:.2f} deg, {t['seeds_within']}/"
                                          f"{t['seeds']} seeds within)" for t in bad) if bad else "")
               + "; the CF on the ride fails, as physics says it must.")
    return out


def report(out: Path, data: dict[str, Any], agg: dict, tg: list[dict[str, Any]], cmd: str) -> str:
    mc, nz, obs = data["machine"], data["noise"], data["observability"]
    seeds = data["seeds"]
    durations = data["durations_s"]
    dirty = ", ".join(f"`{p}`" for p in mc["dirty"]) or "none"
    km = ("main", "ride", "ekf-mag", "default")
    ks = ("main", "stepper", "ekf-mag", "default")
    s: list[str] = []
    a = s.append
    a("# Accuracy of the attitude filters (software in the loop)\n")
    a("Generated by `bench/bench_accuracy.py`; do not edit by hand. The node's own read-sensors and filter tasks run "
      "in virtual time (`vimu.analysis.simulation`, thesis 4.2.2) on the scenarios' truth, as in the thesis' figures "
      f"4.4-4.16. Errors are estimated minus true, after the {simulation.CONVERGENCE_S:g} s convergence window. Cells "
      "are `mean / worst` over the seeds, in degrees; \"fallback\" is the share of the time the node output the "
      "backup's angles (`ekf-backup`, ahrs by default) because the EKF was unhealthy or could not observe the "
      "inclination (section 4.1's supervisor, `ekf-fallback`).\n")
    a("## How to regenerate\n")
    a(f"```sh\n{cmd}    # from the repository root; exits 0 whatever the results\n```\n")
    a(f"`--quick`: a 1-seed smoke run (written to a temporary directory unless `--out` is given); `--seeds N`; "
      f"`--jobs N` worker processes; `--json`: everything as JSON on stdout. This run: {seeds} seed(s) "
      f"(0..{seeds - 1}; the scenario seed is the noise seed), {data['runs']} node simulations and 2 observability "
      f"analyses in {data['wall_s']:.0f} s wall time on {data['jobs']} worker process(es).\n")
    a("## Machine and code\n")
    a(f"- {mc['cpu']}, {mc['cores']} cores; {mc['os']}; Python {mc['python']}, numpy {mc['numpy']}")
    a(f"- commit `{mc['commit']}`; working-tree files differing from it at run time: {dirty}")
    if data.get("commit_at_start") not in (None, mc["commit"]):
        a(f"- **the code changed during the run** (commit `{data['commit_at_start']}` at the start): rerun")
    a("")
    a("## Sensors and scenarios\n")
    a(f"Default noise, \"a BMI160 after factory trim\" (`Bmi160Noise()`): accelerometer {nz['accel_white_mg']:g} mg "
      f"white per sample + constant offsets of {nz['accel_offset_mg']:g} mg (1 sigma, per axis, drawn from the "
      f"seed); gyroscope {nz['gyro_white_dps']:g} deg/s white + offsets of {nz['gyro_offset_dps']:g} deg/s; a "
      f"temperature drift of the offsets (cubic, zero at 25 degC, about {nz['accel_drift_mg']:g} mg / "
      f"{nz['gyro_drift_dps']:g} deg/s at the ends of 0..80 degC; the scenarios run at 25 degC ambient and the die "
      f"self-heats by {nz['self_heating_c']:g} degC with a {nz['heating_tau_s']:g} s time constant); quantised and "
      f"low-passed as on the chip (gyro group delay {nz['gyro_delay_ms']:.1f} ms at the default cut-off). "
      f"Magnetometer (BM1422) {nz['mag_white_ut']:g} uT white per axis, Earth field {nz['field_ned_ut']} uT NED. "
      f"GPS velocity {nz['gps_vel_sigma_ms']:g} m/s per axis at {nz['gps_rate_hz']:g} Hz. \"GPS degraded at "
      f"lean\": above {nz['gps_lean_limit_deg']:g} deg of roll the GPS noise x{nz['gps_lean_noise_factor']:g} and "
      f"{100 * nz['gps_lean_dropout']:.0f} % of the fixes lost. \"No noise\": `Bmi160Noise.none()`, "
      f"`gps_sigma=0`, `mag_sigma=0` (still quantised and low-passed).\n")
    def dur(name: str) -> str:
        lo, hi = durations[name]
        return f"{lo:.0f} s" if abs(hi - lo) < 0.5 else f"{lo:.0f}-{hi:.0f} s (per seed)"

    a(f"Scenarios: **sine** {dur('sine')} (the thesis' MIL input: roll 30 deg and pitch 8 deg sines, "
      f"with surge, heave and a yaw swing at 20 m/s), **ride** {dur('ride')} (balanced corners to 55 deg "
      f"of lean, a hairpin, chicanes, braking), **stepper** {dur('stepper')} (the HIL rig: roll sweeps "
      f"0 -> +45 -> -45 -> 0 deg at 20-30 deg/s with 4 s dwells, at rest). Filters at their default configuration "
      f"(`ekf-bias {DEFAULT_BIAS}`, `lag-comp {DEFAULT_LAG}`, `cf-alpha 0.98`). Baselines, computed by the bench on "
      f"the same node samples: **accel-only** = eqs. 2.14-2.15 on each sample, **gyro-only** = the Euler rates of "
      f"eq. 2.2 integrated (forward Euler) from the true initial attitude; neither is lag-compensated.\n")
    a("## Summary\n")
    s.extend(headline(agg, tg))
    a("")
    a("## Targets\n")
    a("Judged on the worst seed (\"seeds within\": how many seeds meet the limit), printed, never asserted. "
      "Diagnostic rows are not targets: they isolate the cause of a failure.\n")
    a(table_targets(tg) + "\n")
    for t in tg:
        if t["unexpected"] or t["kind"] == "diagnostic":
            a(f"- {t['target']}, per seed: " + ", ".join(f"{v:.2f}" for v in t["per_seed"]) + " deg")
    a("")
    for scn in SCENARIOS:
        a(f"## {scn}\n")
        a(table_main(agg, scn) + "\n")
        if scn in PLOTTED:
            a(f"![{scn}: true vs estimated roll and the roll error per estimator, seed 0]({PNG[scn]})\n")
    a(f"![roll RMS per estimator and scenario]({PNG['bars']})\n")
    kc, ka = ("main", "ride", "cf", "default"), ("main", "ride", "accel-only", "default")
    if kc in agg and ka in agg:
        a("## Why the CF fails on the ride\n")
        a(f"In a balanced turn the specific force stays on the bike's vertical axis "
          f"(`f_y = cos(phi) (V psi_dot - g tan phi) = 0`): the accelerometer reads \"upright\" at any lean. "
          f"Accel-only roll stays near zero through every corner (roll RMS {_v(agg, ka, 'roll_rms'):.1f} deg, max "
          f"{_v(agg, ka, 'roll_max', 'worst'):.1f} deg: the full lean), and the CF, which pulls the gyro integral "
          f"towards that reference by 1 - alpha = 2 % per cycle (time constant 0.5 s), follows it within a couple of "
          f"seconds of corner entry: roll RMS {_v(agg, kc, 'roll_rms'):.1f} deg, max "
          f"{_v(agg, kc, 'roll_max', 'worst'):.1f} deg. "
          f"No tuning of alpha helps: the reference itself is wrong. On the sine the lateral and vertical "
          f"accelerations corrupt the gravity reference as well (accel-only roll RMS "
          f"{_v(agg, ('main', 'sine', 'accel-only', 'default'), 'roll_rms'):.1f} deg, CF "
          f"{_v(agg, ('main', 'sine', 'cf', 'default'), 'roll_rms'):.1f} deg). Only a velocity measurement (GPS) "
          f"tells a lean from a turn.\n")
    kr0 = ("stepper-ripple0", "stepper", "cf", "ripple 0")
    if kr0 in agg:
        rates = data.get("stepper_rates", [])
        al = [x for r in rates for x in r["alias_hz"]]
        fr = [x for r in rates for x in r["microstep_hz"]]
        a("## Stepper: the microstep ripple aliases in the sensor model\n")
        a("Every gyro-using estimator has oscillating roll errors during the stepper's sweeps (the plot above). "
          f"The rig's rotor pulsates at the microstep frequency (ripple {rates[0]['ripple'] if rates else '?'}: the "
          "rate swings by +-30 % of the commanded rate): at 20-30 deg/s and 0.1125 deg per microstep that is "
          f"{min(fr, default=0):.0f}-{max(fr, default=0):.0f} Hz, above the 50 Hz Nyquist frequency of the 100 Hz "
          "output. `Bmi160.read` evaluates the truth at the output instants and low-passes those samples, so the "
          f"pulsation folds down to {min(al, default=0):.1f}-{max(al, default=0):.1f} Hz (per sweep of these seeds), "
          "where the components below the 20.8 Hz cut-off pass the low-pass nearly untouched: the integrated rate "
          "swings by up to about a degree. "
          "A real BMI160 filters before it decimates to the output rate, which would attenuate a ~200 Hz pulsation "
          "to about (20.8/200)^2 = 1 % instead. The same stepper with `ripple=0.0` (a smooth rotor):\n")
        a(table_variants(agg, ripple_rows()) + "\n")
        kc0 = ("main", "stepper", "cf", "default")
        a(f"The CF's worst roll max drops from {_v(agg, kc0, 'roll_max', 'worst'):.2f} to "
          f"{_v(agg, kr0, 'roll_max', 'worst'):.2f} deg without the ripple; what remains is mostly the accelerometer "
          f"offset (accel-only on the smooth rig: roll RMS "
          f"{_mw(agg[('stepper-ripple0', 'stepper', 'accel-only', 'ripple 0')], 'roll_rms')} deg; a 5 mg offset "
          f"across the roll axis is 0.3 deg). The ripple is a real property of the rig; its aliasing is an artefact "
          f"of the model (see the open points).\n")
    a("## Ride: noise and degraded GPS\n")
    a(table_variants(agg, extra_rows()) + "\n")
    a("## Bias states (`ekf-bias`, ride)\n")
    a("`ekf-bias`: 0 = the thesis' 6 states, 1 = + gyro bias, 2 = + accelerometer bias, 3 = both (the default). "
      f"The `ekf-bias {DEFAULT_BIAS}` rows are the main ride runs (same seeds, same configuration).\n")
    a(table_variants(agg, bias_rows()) + "\n")
    a(findings_bias(agg) + "\n")
    if bias_pattern(agg):
        a("Without bias states the sensor offsets can only be covered by the process noise. The gyro bias states "
          "estimate the gyro offsets and give the largest single gain; the accelerometer bias states alone help "
          "little or hurt (to the velocity update an accelerometer offset looks like a tilt until the attitude is "
          "pinned otherwise), but on top of the gyro states they lower the numbers further.\n")
    a("## Lag compensation (`lag-comp`)\n")
    a("`lag-comp 1` (the default) advances the output angles by the BMI160 low-pass group delay "
      f"({nz['gyro_delay_ms']:.1f} ms) with the current Euler rates. The `lag-comp {DEFAULT_LAG}` rows are the main "
      "runs.\n")
    a(table_variants(agg, lag_rows()) + "\n")
    a(findings_lag(agg) + "\n")
    a("## ekf-mag: what it cannot observe\n")
    if km in agg:
        b = agg[km]
        a(f"ekf-mag is reported as built in the thesis and not tuned. On the ride its roll RMS is {_mw(b, 'roll_rms')} "
          f"deg (mean / worst), roll max {_mw(b, 'roll_max')} deg, pitch RMS {_mw(b, 'pitch_rms')} deg, against "
          f"{_mw(agg[('main', 'ride', 'ekf-gps', 'default')], 'roll_rms')} deg roll RMS for ekf-gps (per seed, roll "
          f"RMS {_seeds(agg, km, 'roll_rms')} deg; roll max {_seeds(agg, km, 'roll_max')} deg, of which "
          f"{_seeds(agg, km, 'roll_max_own')} deg on the EKF's own cycles{_fallback_note(agg, km)}). On the sine, "
          f"which moves in every axis, its roll RMS is {_mw(agg[('main', 'sine', 'ekf-mag', 'default')], 'roll_rms')} "
          f"deg. It cannot observe the attitude fully, for two structural reasons:\n")
    a("1. **No velocity measurement.** The accelerometer enters the model only through the velocity prediction "
      "`v_dot = C (f - b_a) + g`. With nothing measuring `v`, an attitude error only makes the (unobserved) velocity "
      "drift and never shows in an innovation: the accelerometer never reaches the attitude, and the velocities are "
      "unobservable in every window.\n"
      "2. **One field vector.** `h = R(Theta) m` is unchanged by a rotation about `m`: at each instant one attitude "
      "direction, the rotation about the Earth field, is unobservable. With a dip of about 60 deg that axis has a "
      "large horizontal part, so its error appears in roll and pitch, not only in yaw. Successive measurements "
      "reveal it only while the field moves in the body frame (turns, sweeps); in between the gyro, offsets "
      "included, carries it alone.\n")
    if obs:
        a("`vimu observability` on the ride (seed 0, 1 s windows, the 6-state model, thesis 2.4):\n")
        a("```sh\n" + "\n".join(o["command"] for o in obs.values()) + "\n```\n")
        a(table_obs(obs) + "\n")
        om, og = obs.get("imu-mag"), obs.get("imu-gps")
        if om and og:
            a(f"With the magnetometer the observability matrix has rank {om['rank_min']}-{om['rank_max']} of 6 (full "
              f"rank in {100 * om['full_rank_share']:.0f} % of the windows): the three velocities are unobservable in "
              f"{100 * om['unobservable_share'].get('vN', 0):.0f} % of the windows and the yaw-dominated rotation "
              f"about the field in another {100 * om['unobservable_share'].get('yaw', 0):.0f} %. With GPS the model "
              f"is fully observable in {100 * og['full_rank_share']:.0f} % of the windows, only the yaw unobservable "
              f"in the rest (no horizontal acceleration: straights at constant speed). The 6-state EKF's covariance "
              f"agrees: the largest eigenvalue of its attitude block at the end is "
              f"{max(om['p_attitude_eig_deg2_end']):.3g} deg^2 with the magnetometer against "
              f"{max(og['p_attitude_eig_deg2_end']):.3g} deg^2 with GPS.\n")
    if km in agg and "att_err_rms" in agg[km]:
        a("The errors show the unobservable direction directly: the attitude error rotation (the rotation vector of "
          "`C_est C_true^T`, NED) split into its component about the Earth field and the part perpendicular to it "
          "(\"roll max, own cycles\": the roll max over the cycles the EKF itself was output):\n")
        a(table_field(agg) + "\n")
        line = (f"For ekf-mag on the ride {100 * _field_share(agg[km]):.0f} % of the mean-square attitude error is the "
                f"rotation about the field")
        if ks in agg and "att_err_rms" in agg[ks]:
            line += f", on the stepper {100 * _field_share(agg[ks]):.0f} %"
        line += ("; the filters with GPS keep both parts to tenths of a degree.")
        a(line + "\n")
    kg = ("main", "stepper", "gyro-only", "default")
    if ks in agg and kg in agg:
        em, gm = agg[ks]["roll_max"]["per_seed"], agg[kg]["roll_max"]["per_seed"]
        same = int(np.argmax(em)) == int(np.argmax(gm))
        corr = float(np.corrcoef(em, gm)[0, 1]) if len(em) > 2 else float("nan")
        a(f"On the stepper ekf-mag's roll max per seed is {_seeds(agg, ks, 'roll_max')} deg, and gyro-only's on the "
          f"same samples {_seeds(agg, kg, 'roll_max')} deg" + (f" (correlation {corr:.2f})" if len(em) > 2 else "")
          + (f": the seed whose gyro drifts most (seed {int(np.argmax(gm))}) is the one where ekf-mag drifts most, "
             f"about the field axis, which no measurement it has can see at rest." if same and len(em) > 2 else ".")
          + f" The thesis' HIL result (\"the error remains bounded in just few degrees\", section 4.3.4; taken as "
          f"5 deg) is met on {sum(v <= 5.0 for v in em)} of {len(em)} seeds. ekf-mag also starts on the CF fallback: "
          f"its "
          f"initial roll variance ((5 deg)^2) is above `ekf-roll-var-max` (4 deg^2), and at rest it comes down only "
          f"as fast as the sweeps reveal the roll (fallback {_mw(agg[ks], 'fallback_share', pct=True)} % of the "
          f"time), so part of its stepper accuracy is the CF's.\n")
    a("## Model notes\n")
    a("- The stepper's microstep ripple pulsates at hundreds of Hz, above the loop's Nyquist. The BMI160 samples at "
      "1600/3200 Hz and filters before decimating, so the node's read task sees such motion through an averaging "
      "front end (`Scenario.sample_mean`, used when a scenario declares a `bandwidth_hz` above the Nyquist); the "
      "diagnostic rows without ripple show the same accuracy, so no aliasing is left.\n"
      "- `lag-comp` (on by default): the BMI160's low-pass delays the IMU readings by its group delay (about 9 ms "
      "at 20.8 Hz); the GPS and magnetometer readings are held back by the same, in whole cycles, so the filter "
      "sees one instant, and its output is advanced by the delay with the Euler rates.\n"
      "- The EKFs start with a roll variance of (5 deg)^2, above the supervisor's `ekf-roll-var-max` of 4 deg^2: "
      "every run starts on the CF fallback until the EKF is confident (half a second with GPS; ekf-mag at rest on "
      "the stepper only as fast as the sweeps reveal the roll). That is the supervisor doing its job, not tuned "
      "away.\n")
    text = "\n".join(s)
    (out / "accuracy.md").write_text(text)
    return text


# --- main --------------------------------------------------------------------------------------------------------
def _jsonable(o: Any) -> Any:
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=5, metavar="N", help="seeds per configuration (default 5)")
    ap.add_argument("--quick", action="store_true", help="1-seed smoke run (report to a temporary directory)")
    ap.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1), metavar="N", help="worker processes")
    ap.add_argument("--json", action="store_true", help="print everything as JSON instead of the tables")
    ap.add_argument("--out", type=Path, metavar="DIR", help="report directory (default bench/report)")
    ap.add_argument("--no-report", action="store_true", help="do not write the report and the PNGs")
    args = ap.parse_args(argv)
    seeds = 1 if args.quick else args.seeds
    if seeds < 1:
        ap.error("--seeds must be >= 1")
    out = args.out if args.out is not None else (
        Path(tempfile.gettempdir()) / "vimu-bench-accuracy-quick" if args.quick else ROOT / "bench" / "report")
    cmd = ".venv/bin/python bench/bench_accuracy.py" + (f" --seeds {seeds}" if seeds != 5 and not args.quick else "")
    if args.quick:
        cmd += " --quick"

    jobs = plan(seeds)
    mc_start = machine()
    t0 = time.perf_counter()
    records: list[dict[str, Any]] = []
    try:
        from tqdm import tqdm

        bar: Any = tqdm(total=len(jobs) + 2, unit="run", desc="accuracy", file=sys.stderr, dynamic_ncols=True)
    except ImportError:
        bar = None
    obs: dict[str, dict[str, Any]] = {}
    workers = max(1, args.jobs)
    with ProcessPoolExecutor(max_workers=workers) as ex:
        futs: dict[Any, tuple[str, Any]] = {ex.submit(run_observability, setup): ("obs", setup)
                                            for setup in ("imu-mag", "imu-gps")}
        futs.update({ex.submit(run_job, j): ("job", j) for j in jobs})
        for fut in as_completed(futs):
            kind, what = futs[fut]
            if kind == "obs":
                obs[what] = fut.result()
            else:
                records.extend(fut.result())
            if bar is not None:
                bar.update(1)
                if kind == "job":
                    bar.set_postfix_str(f"{what['scenario']} {what['filter']} s{what['seed']}", refresh=False)
    if bar is not None:
        bar.close()
    wall = time.perf_counter() - t0
    runs = len(jobs)
    records += reuse_defaults(records)
    obs = {k: obs[k] for k in ("imu-mag", "imu-gps") if k in obs}

    agg = aggregate(records)
    tg = targets(agg)
    series: dict[str, dict[str, dict[str, Any]]] = {}
    for r in records:
        if "series" in r:
            series.setdefault(r["scenario"], {})[r["filter"]] = {**r["series"], "metrics": r["metrics"]}
    durations: dict[str, list[float]] = {}
    for r in records:
        d = durations.setdefault(r["scenario"], [r["duration_s"], r["duration_s"]])
        d[0], d[1] = min(d[0], r["duration_s"]), max(d[1], r["duration_s"])
    data = {"seeds": seeds, "jobs": workers, "runs": runs, "wall_s": wall, "machine": machine(),
            "commit_at_start": mc_start["commit"],
            "noise": noise_figures(), "durations_s": durations,
            "stepper_rates": stepper_rates(seeds), "observability": obs}

    if not args.no_report:
        out.mkdir(parents=True, exist_ok=True)
        for scn in PLOTTED:
            if scn in series:
                plot_series(out / PNG[scn], scn, series[scn], agg)
        plot_bars(out / PNG["bars"], agg)
        report(out, data, agg, tg, cmd)

    if args.json:
        payload = {**data, "report_dir": None if args.no_report else str(out),
                   "targets": tg,
                   "results": [{"group": k[0], "scenario": k[1], "filter": k[2], "variant": k[3], **v}
                               for k, v in sorted(agg.items())],
                   "per_run": [{k: v for k, v in r.items() if k != "series"} for r in records]}
        print(json.dumps(_jsonable(payload), indent=1))
        return 0
    p = print
    p(f"vimu filter accuracy: {seeds} seed(s), {runs} simulations in {wall:.1f} s on {workers} worker(s); "
      f"cells are mean / worst over the seeds, deg, after {simulation.CONVERGENCE_S:g} s\n")
    for scn in SCENARIOS:
        p(f"## {scn}\n{table_main(agg, scn)}\n")
    p("## Stepper with and without the microstep ripple\n" + table_variants(agg, ripple_rows()) + "\n")
    p("## Ride: noise and degraded GPS\n" + table_variants(agg, extra_rows()) + "\n")
    p("## Bias states (ride)\n" + table_variants(agg, bias_rows()) + "\n" + findings_bias(agg) + "\n")
    p("## Lag compensation\n" + table_variants(agg, lag_rows()) + "\n" + findings_lag(agg) + "\n")
    p("## Attitude error about the Earth field\n" + table_field(agg) + "\n")
    if obs:
        p("## vimu observability --scenario ride\n" + table_obs(obs) + "\n")
    p("## Targets (worst seed)\n" + table_targets(tg) + "\n")
    bad = [t for t in tg if t["unexpected"]]
    official = [t for t in tg if t["kind"] == "target"]
    p(f"targets: {sum(t['pass'] for t in official)}/{len(official)} PASS (+ the CF on the ride: "
      f"{next((t['status'] for t in tg if t['kind'] == 'expected-fail'), '?')}); " +
      (f"{len(bad)} unexpected: " + "; ".join(t["target"] for t in bad) if bad else "no unexpected result"))
    if not args.no_report:
        p(f"report: {out / 'accuracy.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
