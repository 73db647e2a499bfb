"""EKF benchmark: the cost of one filter step beside filterpy, the SIL throughput, the batch EKF.

    python bench/bench_ekf.py [--stream-s 60] [--repeats 5] [--sim-repeats 3] [--profile] [--json]

1. EKF step cost. One input stream (the ``ride`` scenario, seed 0, through the node's own read-sensors task with
   ``ekf-gps`` selected: IMU at 100 Hz, GPS velocity at 10 Hz) is recorded first; then only the filter steps are
   timed, with ``time.perf_counter_ns`` around each step, the garbage collector off during the timed loops:

   * ours, the thesis' 6-state model: ``EkfGps(EkfNoise(), gyro_bias=False, accel_bias=False)``, its GPS course
     aiding switched off (``course_aiding = False`` on the instance) so that it runs exactly the thesis' equations:
     forward-Euler prediction plus the velocity update (H = [I 0], R = sigma_v^2 I = 0.01 I) on the GPS cycles;
   * filterpy's ``ExtendedKalmanFilter`` on the same model, the documented filterpy pattern: a subclass overriding
     ``predict_x`` with our own :func:`vimu.firmware_sim.filters.ekf.transition` (x and F = A_k of eq. 3.13, psi wrapped
     to (-pi, pi] as ours does) and the same Q (``(dt sigma_a)^2 I`` on the velocities, ``dt^2 sigma_g^2 M M^T`` on
     the angles); ``predict(u)`` every cycle, ``update(z, HJacobian, Hx)`` on the GPS cycles. Both start from the
     state and covariance our EKF initialises itself to from the first sample; the conversion of the sample to SI
     units is inside the timed step for both;
   * for information, our default 12-state ``EkfGps()`` (gyro and accelerometer biases, course aiding on: as it
     ships).

   filterpy has no innovation gate; ours rejects a GPS fix beyond the chi-square bound. The 6-state model has no
   bias states, so on the board's offsets it rejects most fixes of the ride (its rejection count with the gate as
   shipped is printed, from an untimed pass), and the two would then part. For the comparison the gate is opened:
   ``vimu.firmware_sim.filters.ekf.CHI2_3_999`` is set to infinity in this process while the step-cost loops run (the
   test itself still runs; no file is changed), so both filters compute the same updates.
   The filters are stepped interleaved, sample by sample (the order rotating between repeats), on fresh instances
   for each repeat. Reported: per-step median and p90 (microseconds) over all steps of all repeats, the same split
   into prediction-only and GPS cycles, and filterpy / ours. The trajectories of ours and filterpy's are compared
   (max |difference| of roll, pitch, yaw, velocity) so that the comparison is of the same computation.
2. SIL throughput: cycles/s of ``simulation.simulate(scenarios.make("ride", seed=0), name, 120)`` (``cycles_per_s``)
   and of ``vimu simulate --scenario ride --filter name --out ... --json`` (its ``cycles_per_s``), for ``ekf-mag``
   (the target) and for information ``cf``, ``ekf-gps``, ``ekf-gps-mag``; also as a multiple of real time (100 Hz).
   Median of ``--sim-repeats`` runs each (the best run printed beside it).
3. The batch EKF: ``vimu.analysis.batch.monte_carlo(ride, name, n_seeds=1000, duration_s=10)`` (the compiled
   scalar step on each filter, ``vimu.firmware_sim.kernels``; beside it the numpy-vectorised batch, kernels off) for
   the thesis' 6-state model (``NAME/6``) and the default with bias states,
   its ``steps_per_s`` (``ekf-gps`` carries the target; ``ekf-mag``, ``ekf-gps-mag`` for information), when the
   module exists; otherwise "not available" (:func:`batch_not_available`).

Targets: ours >= 2x faster than filterpy per step (median); ekf-mag SIL >= 10,000 cycles/s (100x real time); the
batch EKF >= 1,000,000 filter steps/s at N = 1000. Figures are printed, never asserted; the exit status is 0.
"""
from __future__ import annotations

import argparse
import cProfile
import gc
import importlib
import importlib.util
import io
import json
import math
import os
import pstats
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vimu.analysis import simulation
from vimu.firmware_sim import scenarios
from vimu.firmware_sim.filters import ekf as ekf_module
from vimu.firmware_sim.filters.base import ImuSample
from vimu.firmware_sim.filters.ekf import Ekf, EkfNoise, transition
from vimu.firmware_sim.filters.ekf_gps import EkfGps
from vimu.firmware_sim.units import DEG, G0, RAD

ROOT = Path(__file__).resolve().parents[1]

LOOP_HZ = 100.0
TARGET_SPEEDUP = 2.0
TARGET_SIL_CPS = 10_000.0
TARGET_BATCH_STEPS = 1_000_000.0
SIL_FILTERS = ("ekf-mag", "cf", "ekf-gps", "ekf-gps-mag")
BATCH_FILTERS = ("ekf-gps/6", "ekf-gps", "ekf-mag/6", "ekf-mag", "ekf-gps-mag/6", "ekf-gps-mag")
TWO_PI = 2.0 * math.pi


def _pct(a: np.ndarray, q: float) -> float:
    return float(np.percentile(a, q)) if len(a) else float("nan")


def _ok(flag: bool) -> str:
    return "ok" if flag else "MISSED"


# --- 1. the input stream ------------------------------------------------------------------------------------------
@dataclass
class Stream:
    samples: list[ImuSample]
    dts: list[float]

    @property
    def gps_mask(self) -> np.ndarray:
        return np.array([s.gps_vel is not None for s in self.samples])


def record(duration_s: float, seed: int = 0, scenario: str = "ride") -> tuple[list[ImuSample], list[float]]:
    """The node's own samples of ``scenario`` (every field a filter reads), copied, and the dt the node would use
    (``bench_filters.py`` times every filter on them too)."""
    node = simulation.make_node(scenarios.make(scenario, seed=seed), "ekf-gps", seed=seed)
    n = int(round(duration_s * LOOP_HZ))
    samples: list[ImuSample] = []
    dts: list[float] = []
    prev: float | None = None
    for _ in range(n):
        node.scheduler.run_cycle()
        s = node.sample
        assert s is not None
        samples.append(ImuSample(
            s.t, np.array(s.accel_g, dtype=float), np.array(s.gyro_dps, dtype=float), s.temp_c,
            None if s.mag_ut is None else np.array(s.mag_ut, dtype=float),
            None if s.gps_vel is None else np.array(s.gps_vel, dtype=float), s.delay_s, s.speed_ms))
        dts.append(node.scheduler.period_ns * 1e-9 if prev is None else s.t - prev)
        prev = s.t
    return samples, dts


def record_stream(duration_s: float, seed: int = 0) -> Stream:
    """The node's own samples of a ride (:func:`record`), from its first GPS fix on. The GPS EKFs read no
    magnetometer or speed field."""
    samples, dts = record(duration_s, seed)
    # our EKF starts with its first GPS fix: start the stream there, so sample 0 initialises it
    first = next(i for i, smp in enumerate(samples) if smp.gps_vel is not None)
    return Stream(samples[first:], dts[first:])


# --- 1. filterpy on the thesis' model ------------------------------------------------------------------------------
def make_filterpy_ekf(noise: EkfNoise):
    """filterpy's ExtendedKalmanFilter with our nonlinear prediction (the documented ``predict_x`` override)."""
    from filterpy.kalman import ExtendedKalmanFilter

    class ThesisEkf(ExtendedKalmanFilter):
        def __init__(self) -> None:
            super().__init__(dim_x=6, dim_z=3)
            self.x = np.zeros(6)
            self.R = noise.gps_ms ** 2 * np.eye(3)
            self._sa = noise.accel_ms2
            self._sg = noise.gyro_rads

        def predict_x(self, u=0) -> None:
            f, w, dt = u
            x = self.x
            phi, theta = float(x[3]), float(x[4])
            # Q at the prior angles, as ours: (dt sigma_a)^2 I on v, dt^2 sigma_g^2 M M^T on the angles
            cf, sf, ct, st = math.cos(phi), math.sin(phi), math.cos(theta), math.sin(theta)
            tt, sec = st / ct, 1.0 / ct
            m = np.array([[1.0, sf * tt, cf * tt], [0.0, cf, -sf], [0.0, sf * sec, cf * sec]])
            q = np.zeros((6, 6))
            q[0, 0] = q[1, 1] = q[2, 2] = (dt * self._sa) ** 2
            q[3:6, 3:6] = (dt * self._sg) ** 2 * (m @ m.T)
            x_new, a = transition(x, f, w, dt, 0, 0)
            x_new[5] = math.remainder(float(x_new[5]), TWO_PI)
            self.x = x_new
            self.F = a  # predict() then does P = F P F^T + Q
            self.Q = q

    return ThesisEkf()


_H_GPS = np.hstack([np.eye(3), np.zeros((3, 3))])


def _h_jacobian(x: np.ndarray) -> np.ndarray:
    return _H_GPS


def _hx(x: np.ndarray) -> np.ndarray:
    return x[0:3]


def filterpy_step(fp, s: ImuSample, dt: float) -> None:
    fp.predict(u=(s.accel_g * G0, s.gyro_dps * DEG, dt))
    if s.gps_vel is not None:
        fp.update(np.asarray(s.gps_vel, dtype=float), _h_jacobian, _hx)


def ours_thesis() -> Ekf:
    ekf = EkfGps(EkfNoise(), gyro_bias=False, accel_bias=False)
    ekf.course_aiding = False  # the thesis' equations only (course aiding is beyond the thesis)
    return ekf


@contextmanager
def gate_open():
    """The 3-dof innovation gate of our EKF opened (filterpy has none), restored on exit."""
    saved = ekf_module.CHI2_3_999
    ekf_module.CHI2_3_999 = math.inf
    try:
        yield
    finally:
        ekf_module.CHI2_3_999 = saved


def gate_as_shipped(stream: Stream) -> dict:
    """Untimed: how many GPS fixes our filters' gate rejects on the stream (accepted counts the de-weighted ones)."""
    out = {}
    for key, make in (("ours6", ours_thesis), ("ours12", EkfGps)):
        f = make()
        for s, dt in zip(stream.samples, stream.dts):
            f.step(s, dt)
        out[key] = {"rejected": f.rejected["gps"], "accepted": f.accepted["gps"]}
    return out


def step_cost(stream: Stream, repeats: int) -> dict:
    shipped = gate_as_shipped(stream)
    with gate_open():
        out = _step_cost(stream, repeats)
    out["gate_as_shipped"] = shipped
    return out


def _step_cost(stream: Stream, repeats: int) -> dict:
    try:
        import filterpy
    except ImportError:
        filterpy = None
    samples, dts = stream.samples, stream.dts
    n = len(samples) - 1  # sample 0 initialises our EKFs (no prediction); filterpy starts from that state
    names = ["ours6", "ours12"] + (["filterpy6"] if filterpy is not None else [])
    costs = {k: np.empty((repeats, n), dtype=np.int64) for k in names}
    traj_ours = np.empty((n, 6))
    traj_fp = np.empty((n, 6))
    rejected: dict[str, int] = {}
    clock = time.perf_counter_ns
    for rep in range(repeats):
        o6, o12 = ours_thesis(), EkfGps()
        o6.step(samples[0], dts[0])
        o12.step(samples[0], dts[0])
        steppers = {"ours6": lambda s, dt, f=o6: f.step(s, dt), "ours12": lambda s, dt, f=o12: f.step(s, dt)}
        fp = None
        if filterpy is not None:
            fp = make_filterpy_ekf(o6.noise)
            fp.x = o6.x.copy()
            fp.P = o6.P.copy()
            steppers["filterpy6"] = lambda s, dt, f=fp: filterpy_step(f, s, dt)
        order = names[rep % len(names):] + names[:rep % len(names)]
        runs = [(steppers[k], costs[k][rep]) for k in order]
        gc.collect()
        gc.disable()
        try:
            for i in range(n):
                s, dt = samples[i + 1], dts[i + 1]
                for fn, buf in runs:
                    t0 = clock()
                    fn(s, dt)
                    buf[i] = clock() - t0
                if rep == 0:
                    traj_ours[i] = o6.x
                    if fp is not None:
                        traj_fp[i] = fp.x
        finally:
            gc.enable()
        if rep == 0:
            rejected = {"ours6": o6.rejected["gps"], "ours12": o12.rejected["gps"]}
    gps = stream.gps_mask[1:]
    out: dict = {"steps": n, "repeats": repeats, "gps_steps": int(gps.sum()), "filterpy": filterpy is not None,
                 "filterpy_version": getattr(filterpy, "__version__", None), "gate_rejections_open": rejected}
    for k in names:
        us = costs[k] / 1e3
        out[k] = {
            "median_us": _pct(us, 50), "p90_us": _pct(us, 90),
            "predict_only_median_us": _pct(us[:, ~gps], 50), "gps_cycle_median_us": _pct(us[:, gps], 50),
            "gps_cycle_p90_us": _pct(us[:, gps], 90),
            "repeat_medians_us": [float(np.median(r)) for r in us],
        }
    if filterpy is not None:
        fp_, o6_ = out["filterpy6"], out["ours6"]
        out["speedup_median"] = fp_["median_us"] / o6_["median_us"]
        out["speedup_p90"] = fp_["p90_us"] / o6_["p90_us"]
        out["speedup_gps_cycle_median"] = fp_["gps_cycle_median_us"] / o6_["gps_cycle_median_us"]
        out["speedup_repeat_medians"] = [a / b for a, b in zip(fp_["repeat_medians_us"], o6_["repeat_medians_us"])]
        d = traj_ours - traj_fp
        d[:, 5] = np.remainder(d[:, 5] + math.pi, TWO_PI) - math.pi
        out["agreement"] = {
            "max_roll_diff_deg": float(np.max(np.abs(d[:, 3]))) * RAD,
            "max_pitch_diff_deg": float(np.max(np.abs(d[:, 4]))) * RAD,
            "max_yaw_diff_deg": float(np.max(np.abs(d[:, 5]))) * RAD,
            "max_vel_diff_ms": float(np.max(np.abs(d[:, 0:3]))),
            "roll_range_deg": [float(traj_ours[:, 3].min()) * RAD, float(traj_ours[:, 3].max()) * RAD],
        }
    return out


def profile_ours(stream: Stream, top: int = 14) -> str:
    """cProfile of our 6-state EKF over the stream (cumulative time, the heaviest calls)."""
    ekf = ours_thesis()
    ekf.step(stream.samples[0], stream.dts[0])
    pr = cProfile.Profile()
    pr.enable()
    for s, dt in zip(stream.samples[1:], stream.dts[1:]):
        ekf.step(s, dt)
    pr.disable()
    buf = io.StringIO()
    pstats.Stats(pr, stream=buf).sort_stats("tottime").print_stats(top)
    return buf.getvalue()


# --- 2. SIL throughput ---------------------------------------------------------------------------------------------
def sil_throughput(filters_: tuple[str, ...], repeats: int, duration_s: float) -> dict:
    out: dict = {}
    vimu = Path(sys.executable).with_name("vimu")
    cli = [str(vimu)] if vimu.exists() else [sys.executable, "-m", "vimu"]
    with tempfile.TemporaryDirectory() as tmp:
        for name in filters_:
            lib, cmd = [], []
            for _ in range(repeats):
                res = simulation.simulate(scenarios.make("ride", seed=0), name, duration_s)
                lib.append(res.cycles_per_s)
                try:
                    proc = subprocess.run(
                        cli + ["simulate", "--scenario", "ride", "--filter", name, "--duration", f"{duration_s:g}",
                               "--out", str(Path(tmp) / f"{name}.csv"), "--json"],
                        capture_output=True, text=True, cwd=ROOT, timeout=600)
                    cmd.append(float(json.loads(proc.stdout.strip().splitlines()[-1])["cycles_per_s"]))
                except (subprocess.SubprocessError, ValueError, KeyError, IndexError, OSError):
                    cmd.append(float("nan"))
            lib_m, cmd_m = float(np.median(lib)), float(np.nanmedian(cmd)) if np.isfinite(cmd).any() else float("nan")
            out[name] = {"simulate_cycles_per_s": lib_m, "simulate_best": max(lib),
                         "cli_best": max(cmd) if np.isfinite(cmd).any() else float("nan"),
                         "simulate_x_real_time": lib_m / LOOP_HZ,
                         "cli_cycles_per_s": cmd_m, "cli_x_real_time": cmd_m / LOOP_HZ,
                         "simulate_runs": lib, "cli_runs": cmd}
    out["duration_s"], out["repeats"] = duration_s, repeats
    out["cli"] = " ".join(Path(c).name for c in cli[:1]) + " simulate --scenario ride --filter NAME --out X.csv --json"
    return out


# --- 3. the batch EKF ----------------------------------------------------------------------------------------------
def batch_not_available(reason: str) -> dict:
    """Placeholder while ``vimu.analysis.batch`` does not exist (or fails): reports "not available"."""
    return {"available": False, "reason": reason}


def batch_throughput(n_seeds: int, duration_s: float, filter_names: list[str]) -> dict:
    if importlib.util.find_spec("vimu.analysis.batch") is None:
        return batch_not_available("analysis/batch.py does not exist")
    runs = {name: _batch_one(n_seeds, duration_s, name) for name in filter_names}
    first = runs[filter_names[0]]
    if not first["available"]:
        return first
    return {**first, "runs": runs}


def _batch_one(n_seeds: int, duration_s: float, filter_name: str) -> dict:
    """``filter_name`` may end in ``/6`` for the thesis' 6-state model (no bias states)."""
    try:
        batch = importlib.import_module("vimu.analysis.batch")
        fn = batch.monte_carlo
        scenario = scenarios.make("ride", seed=0)
        name, _, states = filter_name.partition("/")
        bias = states != "6"
        res = fn(scenario, name, n_seeds=n_seeds, duration_s=duration_s, gyro_bias=bias, accel_bias=bias)
        steps = float(res.steps_per_s)
        from vimu.firmware_sim import kernels

        with kernels.disabled():  # the numpy-vectorised batch, as without numba
            plain = fn(scenarios.make("ride", seed=0), name, n_seeds=n_seeds, duration_s=duration_s,
                       gyro_bias=bias, accel_bias=bias)
    except Exception as exc:  # noqa: BLE001 - the batch path failing is reported as a figure, the rest still runs
        return batch_not_available(f"vimu.analysis.batch.monte_carlo failed: {type(exc).__name__}: {exc}")
    return {"available": True, "n_seeds": n_seeds, "duration_s": duration_s, "filter": filter_name,
            "steps_per_s": steps, "numpy_steps_per_s": float(plain.steps_per_s),
            "target_met": steps >= TARGET_BATCH_STEPS}


# --- the report ----------------------------------------------------------------------------------------------------
def _print_cost(res: dict) -> None:
    print(f"1. EKF step cost: ride seed 0, {res['steps']} steps ({res['gps_steps']} with a GPS fix) x "
          f"{res['repeats']} repeats, interleaved, gc off")
    rows = [("ours6", "ours, 6 states (thesis; course aiding off)"),
            ("filterpy6", f"filterpy {res['filterpy_version']} EKF, same 6-state model"),
            ("ours12", "ours, 12 states (default, course aiding on)")]
    for key, label in rows:
        if key not in res:
            print(f"   {label}: not run (pip install filterpy)")
            continue
        r = res[key]
        print(f"   {label:<46} median {r['median_us']:7.1f} us  p90 {r['p90_us']:7.1f} us   predict-only median "
              f"{r['predict_only_median_us']:6.1f} us, GPS cycle median {r['gps_cycle_median_us']:6.1f} us")
    if res["filterpy"]:
        sp = res["speedup_median"]
        reps = ", ".join(f"{v:.2f}" for v in res["speedup_repeat_medians"])
        print(f"   filterpy / ours (6 states): median {sp:.2f}x, p90 {res['speedup_p90']:.2f}x, GPS cycles "
              f"{res['speedup_gps_cycle_median']:.2f}x; per repeat {reps}   [target >= {TARGET_SPEEDUP:g}x: "
              f"{_ok(sp >= TARGET_SPEEDUP)}]")
        a = res["agreement"]
        print(f"   same trajectory: max |roll ours - filterpy| {a['max_roll_diff_deg']:.2e} deg (roll spans "
              f"{a['roll_range_deg'][0]:.1f}..{a['roll_range_deg'][1]:.1f} deg), "
              f"pitch {a['max_pitch_diff_deg']:.2e} deg, "
              f"yaw {a['max_yaw_diff_deg']:.2e} deg, velocity {a['max_vel_diff_ms']:.2e} m/s (gate opened: "
              f"{res['gate_rejections_open'].get('ours6', 0)} rejections)")
    g = res["gate_as_shipped"]
    print(f"   (gate as shipped, untimed: 6 states rejects {g['ours6']['rejected']} of {res['gps_steps']} GPS fixes "
          f"-- no bias states against the board's offsets; 12 states rejects {g['ours12']['rejected']})")


def _print_sil(res: dict) -> None:
    print(f"2. SIL throughput, ride seed 0, {res['duration_s']:g} s ({res['duration_s'] * LOOP_HZ:,.0f} cycles), "
          f"median of "
          f"{res['repeats']} runs; simulation.simulate and `{res['cli']}`:")
    for name in SIL_FILTERS:
        if name not in res:
            continue
        r = res[name]
        tgt = ""
        if name == "ekf-mag":
            met = min(r["simulate_cycles_per_s"], r["cli_cycles_per_s"]) >= TARGET_SIL_CPS
            tgt = f"   [target >= {TARGET_SIL_CPS:,.0f} cycles/s: {_ok(met)}]"
        print(f"   {name:<12} simulate {r['simulate_cycles_per_s']:7,.0f} cycles/s "
              f"({r['simulate_x_real_time']:5.1f}x real time, best {r['simulate_best']:,.0f})   "
              f"vimu simulate {r['cli_cycles_per_s']:7,.0f} cycles/s "
              f"({r['cli_x_real_time']:5.1f}x, best {r['cli_best']:,.0f}){tgt}")


def _print_batch(res: dict) -> None:
    if not res["available"]:
        print(f"3. batch EKF: not available ({res['reason']})")
        return
    print(f"3. batch EKF, vimu.analysis.batch.monte_carlo(ride seed 0, NAME, n_seeds={res['n_seeds']}, "
          f"duration_s={res['duration_s']:g}), its steps_per_s (filter steps only):")
    for name, r in res["runs"].items():
        if not r["available"]:
            print(f"   {name:<12} not available ({r['reason']})")
            continue
        tgt = f"   [target >= {TARGET_BATCH_STEPS:,.0f}: {_ok(r['target_met'])}]" if name.startswith("ekf-gps") \
            and "mag" not in name else ""
        label = name.replace("/6", " (6 states, thesis)") if "/6" in name else f"{name} (default, bias states)"
        print(f"   {label:<32} {r['steps_per_s']:12,.0f} filter steps/s (numpy-vectorised: "
              f"{r['numpy_steps_per_s']:,.0f}){tgt}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stream-s", type=float, default=60.0, help="seconds of ride recorded for the step cost")
    ap.add_argument("--repeats", type=int, default=5, help="repeats of the step-cost run")
    ap.add_argument("--sim-repeats", type=int, default=3, help="runs of each SIL throughput figure (median)")
    ap.add_argument("--sim-s", type=float, default=120.0, help="simulated seconds per SIL run")
    ap.add_argument("--batch-seeds", type=int, default=1000)
    ap.add_argument("--batch-s", type=float, default=10.0, help="simulated seconds of the batch run")
    ap.add_argument("--batch-filter", default="ekf-gps", help="the batch filter the target is read on")
    ap.add_argument("--profile", action="store_true", help="also print a cProfile of our 6-state EKF")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    load_before = os.getloadavg()
    stream = record_stream(args.stream_s)
    res: dict = {"step_cost": step_cost(stream, args.repeats),
           "sil": sil_throughput(SIL_FILTERS, args.sim_repeats, args.sim_s),
           "batch": batch_throughput(args.batch_seeds, args.batch_s,
                                     [args.batch_filter] + [f for f in BATCH_FILTERS if f != args.batch_filter])}
    sc = res["step_cost"]
    res["targets"] = {
        "step_speedup_2x": bool(sc.get("speedup_median", 0.0) >= TARGET_SPEEDUP) if sc["filterpy"] else None,
        "sil_ekf_mag_10k": bool(min(res["sil"]["ekf-mag"]["simulate_cycles_per_s"],
                                    res["sil"]["ekf-mag"]["cli_cycles_per_s"]) >= TARGET_SIL_CPS),
        "batch_1m": res["batch"].get("target_met") if res["batch"]["available"] else None,
    }
    res["host"] = {"cpus": os.cpu_count(), "loadavg_before": load_before, "loadavg_after": os.getloadavg(),
                   "python": sys.version.split()[0], "numpy": np.__version__}
    if args.profile:
        res["profile"] = profile_ours(stream)
    if args.json:
        print(json.dumps(res, indent=1))
        return 0
    h = res["host"]
    print(f"host: {h['cpus']} CPUs, load average {h['loadavg_before'][0]:.2f} before, "
          f"{h['loadavg_after'][0]:.2f} after "
          f"(other work on the host skews every figure); Python {h['python']}, numpy {h['numpy']}")
    _print_cost(sc)
    _print_sil(res["sil"])
    _print_batch(res["batch"])
    if args.profile:
        print("profile of our 6-state EKF over the stream (tottime):")
        print(res["profile"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
