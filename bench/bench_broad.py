"""Filters on real recorded data: the five BROAD trials of ``../shared/data/broad`` (real IMU, optical reference),
every vimu filter beside VQF 2.1.2 (the state of the art on this dataset, the ``bench`` extra), in one run.

    python bench/bench_broad.py [--filters cf,ekf-mag,...] [--trials 02,15] [--json]

Each trial runs through the node's own offline path (``vimu.analysis.simulation``: read-sensors and filter tasks on
the virtual clock, as ``vimu simulate --telemetry``), configured for a hand-held recording: gyro range 2000 deg/s,
accelerometer 16 g, the trial's Earth field (its README). Score: the inclination error, the angle between the true
and the estimated vertical in body axes (heading ignored; for ZYX angles the body-axes down vector is
(-sin pitch, sin roll cos pitch, cos roll cos pitch)), RMSE over the motion phases (``movement`` = 1), as the
dataset's authors score it. VQF runs on the same 100 Hz rows: ``vqf.VQF(0.01).updateBatch(gyr, acc, mag)``.

Prints per filter and trial the RMSE (deg) and its ratio to VQF's, the mean ratio, crashes and NaN outputs; the
cycles per second of each filter. Figures only, nothing asserted; exit 0.
"""
from __future__ import annotations

import argparse
import csv
import gzip
import json
import math
import sys
import time
from pathlib import Path
from typing import Any


import numpy as np

from vimu.firmware_sim import filters
from vimu.firmware_sim.config import Config
from vimu.firmware_sim.scenarios.telemetry import Telemetry
from vimu.analysis.simulation import make_node, run

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "broad"
#: the trials' Earth field (N, E, D uT, the reference frame's own north) and VQF's RMSE, from the data's README
FIELDS = {"02": (15.66, 0.12, 40.87), "10": (13.00, 0.07, 39.50), "15": (13.00, 0.08, 39.78),
          "25": (16.99, 0.23, 40.92), "28": (15.48, 0.42, 41.86)}


def down_from_euler(euler_deg: np.ndarray) -> np.ndarray:
    """Body-axes down vectors (n, 3) of ZYX Euler angles (deg)."""
    r, p = np.radians(euler_deg[:, 0]), np.radians(euler_deg[:, 1])
    return np.column_stack((-np.sin(p), np.sin(r) * np.cos(p), np.cos(r) * np.cos(p)))


def down_from_quat(q: np.ndarray) -> np.ndarray:
    """Body-axes down vectors of NED-from-FRD quaternions (n, 4) w, x, y, z: the third row of R."""
    w, x, y, z = q.T
    return np.column_stack((2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)))


def inclination_rmse(est_down: np.ndarray, true_down: np.ndarray, movement: np.ndarray) -> float:
    keep = (movement > 0.5) & np.all(np.isfinite(true_down), axis=1) & np.all(np.isfinite(est_down), axis=1)
    a, b = est_down[keep], true_down[keep]
    cos = np.sum(a * b, axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    err = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return float(math.sqrt(float(np.mean(err * err)))) if len(err) else math.nan


def load(path: Path) -> dict[str, np.ndarray]:
    """The trial's columns, the extra ones (movement, the reference quaternion) included; the telemetry reader
    takes the .csv.gz itself."""
    with gzip.open(path, "rt", newline="") as src:
        rows = list(csv.DictReader(src))

    def col(name: str) -> np.ndarray:
        return np.array([float(r[name]) if r[name] not in ("", None) else math.nan for r in rows])

    cols = {k: col(k) for k in ("movement", "qw", "qx", "qy", "qz", "ax", "ay", "az", "gx", "gy", "gz",
                                "mx", "my", "mz")}
    return cols


def run_vqf(cols: dict[str, np.ndarray]) -> np.ndarray | None:
    try:
        from vqf import VQF
    except ImportError:
        return None
    gyr = np.radians(np.column_stack([cols["gx"], cols["gy"], cols["gz"]]))
    acc = -9.81 * np.column_stack([cols["ax"], cols["ay"], cols["az"]])  # VQF: the accelerometer reads +g up
    mag = np.column_stack([cols["mx"], cols["my"], cols["mz"]])
    out = VQF(0.01).updateBatch(np.ascontiguousarray(gyr), np.ascontiguousarray(acc), np.ascontiguousarray(mag))
    return down_from_quat(np.asarray(out["quat9D"]))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--filters", default=",".join(filters.CODES), help="comma-separated (default: all)")
    p.add_argument("--trials", default="", help="comma-separated trial numbers (default: all)")
    p.add_argument("--json", action="store_true", help="print JSON only")
    args = p.parse_args(argv)
    names = [f.strip() for f in args.filters.split(",") if f.strip()]
    wanted = {t.strip() for t in args.trials.split(",") if t.strip()}
    paths = sorted(DATA.glob("*.csv.gz"))
    paths = [q for q in paths if not wanted or q.name[:2] in wanted]
    if not paths:
        print(f"bench_broad: no trials in {DATA}", file=sys.stderr)
        if args.json:
            print(json.dumps({"table": {}, "cycles_per_s": {}}))
        return 0
    table: dict[str, dict[str, Any]] = {}
    speed: dict[str, list[float]] = {n: [] for n in names}
    for path in paths:
        trial = path.name.removesuffix(".csv.gz")
        cols = load(path)
        true_down = down_from_quat(np.column_stack([cols[k] for k in ("qw", "qx", "qy", "qz")]))
        row: dict[str, Any] = {}
        vqf_down = run_vqf(cols)
        row["vqf"] = inclination_rmse(vqf_down, true_down, cols["movement"]) if vqf_down is not None else None
        for name in names:
            cfg = Config()
            cfg.set("gyro-range", 2000)
            cfg.set("accel-range", 16)
            for axis, value in zip("ned", FIELDS[trial[:2]]):
                cfg.set(f"mag-field-{axis}", value)
            try:
                node = make_node(Telemetry(path), name, config=cfg)
                t0 = time.perf_counter()
                res = run(node, Telemetry(path).duration)
                speed[name].append(len(res.t) / (time.perf_counter() - t0))
                n = min(len(res.est), len(true_down))
                est = res.est[:n]
                nan = int(np.sum(~np.all(np.isfinite(est), axis=1)))
                row[name] = {"rmse": inclination_rmse(down_from_euler(est), true_down[:n], cols["movement"][:n]),
                             "nan_rows": nan, "fallback_share": float(np.mean(res.fallback))}
            except Exception as exc:  # noqa: BLE001 - a filter that crashes on a trial is a figure of the table
                row[name] = {"error": f"{type(exc).__name__}: {exc}"}
        table[trial] = row
    if args.json:  # JSON only
        print(json.dumps({"table": table, "cycles_per_s": {n: float(np.median(v)) for n, v in speed.items() if v}},
                         indent=1))
        return 0
    vqf_ok = all(r["vqf"] is not None for r in table.values())
    print("Inclination RMSE over the motion phases, deg (ratio to VQF); BROAD trials as vimu telemetry")
    head = f"  {'trial':<36}" + ("  VQF 2.1.2" if vqf_ok else "") + "".join(f"  {n:>16}" for n in names)
    print(head)
    ratios: dict[str, list[float]] = {n: [] for n in names}
    for trial, row in table.items():
        line = f"  {trial:<36}" + (f"  {row['vqf']:9.2f}" if vqf_ok else "")
        for n in names:
            r = row[n]
            if "error" in r:
                line += f"  {'CRASH':>16}"
                continue
            ratio = r["rmse"] / row["vqf"] if vqf_ok and row["vqf"] else math.nan
            ratios[n].append(ratio)
            flag = "!" if r["nan_rows"] else " "
            line += f"  {r['rmse']:7.2f} (x{ratio:5.2f}){flag}"
        print(line)
    if vqf_ok:
        print(f"  {'mean ratio / worst ratio':<36}  {'':9}" + "".join(
            f"  x{np.mean(ratios[n]):5.2f} / x{np.max(ratios[n]):5.2f}" if ratios[n] else f"  {'-':>16}"
            for n in names))
    print("  fallback share (the node output the EKF's backup, ahrs by default): " + "; ".join(
        f"{n} " + "/".join(f"{100 * row[n]['fallback_share']:.0f}%" for row in table.values() if "error" not in row[n])
        for n in names if n.startswith("ekf")))
    print("  cycles/s (offline node, this host): " + ", ".join(
        f"{n} {np.median(v):,.0f}" for n, v in speed.items() if v))
    for trial, row in table.items():
        for n in names:
            if "error" in row[n]:
                print(f"  crash: {trial} {n}: {row[n]['error']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
