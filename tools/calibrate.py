"""``vimu calibrate``: fit the temperature compensation (eq. 3.15) or the magnetometer's hard iron, and upload it.

    vimu calibrate temp                        # the thermal scenario (0 -> 80 degC at rest) on the emulated board
    vimu calibrate mag --hard-iron -60,-40,-60 # the magcal scenario (rotated in all directions)
    vimu calibrate temp --telemetry sweep.csv --upload -i socketcan -c vcan0

Without --telemetry the data come from the emulated board in virtual time; ``--seed N`` picks the same device
(offsets, drift) as ``vimu run --seed N``. A telemetry CSV has a header with the columns t, ax, ay, az, gx, gy, gz,
temp (g, deg/s, degC; a level board at rest) and mx, my, mz (uT) for mag. temp prints the 24 TempComp values
(quantity, range, axis, coef, float32) and the fit residuals; mag the sphere centre (the mag-offset-x/y/z values),
its radius and residuals, and an ellipsoid fit (soft iron: reported, there is no parameter for it). --upload
writes them over 0x0E5 (unlock, write, read back, save).

Exit codes: 0 done; 1 the node answered NACK, did not answer, or read back another value; 2 bad input or no bus.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any, Iterator

import numpy as np

from firmware_sim import calibration as cal
from firmware_sim import params, scenarios
from firmware_sim.bus import add_bus_arguments
from firmware_sim.errors import NackError, ProtocolError
from firmware_sim.params import TC_RANGES
from firmware_sim.scenarios.base import Scenario
from firmware_sim.sensors.bm1422 import Bm1422
from firmware_sim.sensors.bmi160 import drift_at
from firmware_sim.sensors.board import SensorBoard
from hil.client import DEFAULT_TIMEOUT_S, ConfigClient
from tools.common import open_bus_or_report

PROG = "vimu calibrate"
SCENARIO = {"temp": "thermal", "mag": "magcal"}
DEFAULT_HARD_IRON = "-60,-40,-60"


class InputError(ValueError):
    """Bad input: a one-line error and exit code 2, before anything is sent."""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("calibrate", help="fit the temperature compensation or the magnetometer offsets, and upload",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("kind", choices=("temp", "mag"), help="temp: eq. 3.15 coefficients; mag: hard-iron offsets")
    p.add_argument("--seed", type=int, default=0, help="the emulated device and scenario (as vimu run --seed)")
    p.add_argument("--scenario-duration", type=float, metavar="S", help="seconds of the thermal/magcal scenario")
    p.add_argument("--telemetry", metavar="FILE.csv", help="fit recorded readings instead of the emulated board")
    p.add_argument("--accel-range", type=int, default=8, choices=TC_RANGES["accel"], help="g (default 8)")
    p.add_argument("--gyro-range", type=int, default=250, choices=TC_RANGES["gyro"], help="deg/s (default 250)")
    p.add_argument("--hard-iron", default=DEFAULT_HARD_IRON, metavar="X,Y,Z",
                   help=f"hard iron of the emulated magnetometer, uT (default {DEFAULT_HARD_IRON})")
    p.add_argument("--soft-iron", metavar="M11,...,M33",
                   help="soft-iron matrix of the emulated magnetometer, 9 numbers row by row (default identity)")
    p.add_argument("--every", type=int, default=10, metavar="N", help="keep every N-th 10 ms sample (default 10)")
    p.add_argument("--read-path", choices=("board", "node"), default="board",
                   help="board: the chips' readings directly (fast); node: run the whole firmware in virtual time")
    p.add_argument("--degree", type=int, default=3, choices=(0, 1, 2, 3), help="temp: polynomial degree (default 3)")
    p.add_argument("--fit", choices=("sphere", "ellipsoid"), default="sphere",
                   help="mag: whose centre becomes the offsets (default sphere; ellipsoid when there is soft iron)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--plot", metavar="OUT.png", help="plot data and fit (needs matplotlib)")
    p.add_argument("--upload", action="store_true", help="write the result to the node over 0x0E5 and save it")
    add_bus_arguments(p)
    p.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S, help="seconds to wait for each response")
    p.set_defaults(func=main)


# --- the calibration motion and the device ----------------------------------------------------------------------
def calibration_scenario(name: str, seed: int = 0, duration: float | None = None) -> Scenario:
    """``scenarios.make(name, seed)`` ("thermal" or "magcal"), ``duration`` seconds long when given."""
    return scenarios.make(name, seed, **({} if duration is None else {"duration": duration}))


def emulated_board(seed: int, hard_iron: np.ndarray, soft_iron: np.ndarray | None = None) -> SensorBoard:
    """The device ``vimu run --seed N`` emulates (same random stream), with the given magnetometer iron."""
    rng = np.random.default_rng(seed)
    board = SensorBoard.default(rng, hard_iron=hard_iron)
    if soft_iron is not None:
        assert board.mag is not None
        board.mag = Bm1422(rng, field_ned=board.mag.field_ned, hard_iron=hard_iron, soft_iron=soft_iron,
                           white_ut=board.mag.white_ut)
    return board


# --- helpers ----------------------------------------------------------------------------------------------------
def _vector(text: str, n: int, option: str) -> np.ndarray:
    parts = [s for s in text.replace(";", ",").split(",")]
    try:
        values = np.array([float(s) for s in parts])
    except ValueError:
        raise InputError(f"{option}: {text!r} is not {n} comma-separated numbers") from None
    if values.size != n or not np.all(np.isfinite(values)):
        raise InputError(f"{option}: {text!r} is not {n} comma-separated finite numbers")
    return values


def _pyplot() -> Any:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise InputError("--plot needs matplotlib, which is not installed (pip install 'vimu[plot]')") from None
    return plt


class _Bar:
    """tqdm on stderr when it is installed (and stderr is a terminal), else nothing."""

    def __init__(self, total: int, desc: str) -> None:
        try:
            from tqdm import tqdm  # type: ignore[import-untyped]
        except ImportError:
            self._bar = None
        else:
            self._bar = tqdm(total=total, desc=desc, unit="sample", leave=False, disable=None, file=sys.stderr)

    def __call__(self, n: int) -> None:
        if self._bar is not None:
            self._bar.update(n)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


def _iter_bar(items: list[Any], desc: str) -> Iterator[Any]:
    bar = _Bar(len(items), desc)
    try:
        for item in items:
            yield item
            bar(1)
    finally:
        bar.close()


def _err(text: str) -> None:
    print(f"{PROG}: error: {text}", file=sys.stderr)


# --- the work ---------------------------------------------------------------------------------------------------
def _record(args: argparse.Namespace, hard_iron: np.ndarray, soft_iron: np.ndarray | None
            ) -> tuple[cal.Recording, SensorBoard | None]:
    if args.telemetry:
        return cal.load_recording_csv(args.telemetry, need=("temp",) if args.kind == "temp" else ("mag",)), None
    sc = calibration_scenario(SCENARIO[args.kind], args.seed, args.scenario_duration)
    board = emulated_board(args.seed, hard_iron, soft_iron)
    duration = cal.scenario_duration(sc)
    n = cal.samples(duration, args.every)
    bar = _Bar(n, f"{sc.name} scenario")
    try:
        if args.read_path == "node":
            rec = cal.record_node(sc, board, every=args.every, accel_range=args.accel_range,
                                  gyro_range=args.gyro_range, progress=bar)
        else:
            rec = cal.record_board(sc, board, every=args.every, accel_range=args.accel_range,
                                   gyro_range=args.gyro_range, progress=bar)
    finally:
        bar.close()
    rec.source = (f"scenario {sc.name} seed {args.seed}, {duration:g} s, every {args.every} cycles, "
                  f"{args.read_path} read path")
    return rec, board


def _temp(args: argparse.Namespace, rec: cal.Recording, board: SensorBoard | None) -> dict[str, Any]:
    fits = {
        "accel": cal.fit_temperature(rec.temp_c, rec.accel_g, quantity="accel", range_value=args.accel_range,
                                     degree=args.degree),
        "gyro": cal.fit_temperature(rec.temp_c, rec.gyro_dps, quantity="gyro", range_value=args.gyro_range,
                                    degree=args.degree),
    }
    result: dict[str, Any] = {"kind": "temp", "source": rec.source, "samples": len(rec),
                              "fits": {q: f.to_dict() for q, f in fits.items()},
                              "uploads": [dict(zip(("quantity", "range", "axis", "coef", "value"), u))
                                          for f in fits.values() for u in f.uploads()]}
    if board is not None:  # the emulated device's own Comp(T): constant offset + drift
        imu = board.imu
        grid = np.linspace(max(0.0, rec.temp_c.min()), min(80.0, rec.temp_c.max()), 161)
        truth = {"accel": (imu.accel_offset, imu.accel_drift), "gyro": (imu.gyro_offset, imu.gyro_drift)}
        result["truth"] = {}
        for q, (offset, drift) in truth.items():
            true_curve = np.array([offset + drift_at(drift, t) for t in grid])
            err = np.max(np.abs(fits[q].comp(grid) - true_curve), axis=0)
            result["truth"][q] = {"max_curve_error": dict(zip("xyz", err.tolist())),
                                  "temp_span_c": [float(grid[0]), float(grid[-1])]}
    result["_fits"] = fits
    return result


def _mag(args: argparse.Namespace, rec: cal.Recording, board: SensorBoard | None) -> dict[str, Any]:
    if rec.mag_ut is None:
        raise InputError(f"{rec.source}: no magnetometer readings")
    sphere = cal.fit_sphere(rec.mag_ut)
    result: dict[str, Any] = {"kind": "mag", "source": rec.source, "samples": len(rec), "sphere": sphere.to_dict()}
    try:
        ellipsoid: cal.EllipsoidFit | None = cal.fit_ellipsoid(rec.mag_ut)
        result["ellipsoid"] = ellipsoid.to_dict()  # type: ignore[union-attr]
    except ValueError as exc:
        if args.fit == "ellipsoid":
            raise
        ellipsoid = None
        result["ellipsoid"] = {"error": str(exc)}
    chosen = ellipsoid if args.fit == "ellipsoid" and ellipsoid is not None else sphere
    result["offsets_from"] = args.fit
    result["offsets"] = dict(chosen.offsets())
    if board is not None and board.mag is not None:
        result["truth"] = {"hard_iron": board.mag.hard_iron.tolist(), "soft_iron": board.mag.soft_iron.tolist(),
                           "field_ut": float(np.linalg.norm(board.mag.field_ned)),
                           "center_error": (chosen.center - board.mag.hard_iron).tolist()}
    for name, value in chosen.offsets():  # in range for the parameter? checked before anything is sent
        try:
            params.get(name).to_raw(value)
        except ValueError as exc:
            raise InputError(str(exc)) from None
    result["_fits"] = {"sphere": sphere, "ellipsoid": ellipsoid}
    return result


def _print_temp(result: dict[str, Any]) -> None:
    print(f"temperature compensation from {result['samples']} samples ({result['source']})")
    for q, fit in result["_fits"].items():
        scale, unit = (1000.0, "mg") if q == "accel" else (1.0, "deg/s")
        rms = " ".join(f"{a} {v * scale:.4g}" for a, v in zip("xyz", fit.residual_rms))
        worst = " ".join(f"{a} {v * scale:.4g}" for a, v in zip("xyz", fit.residual_max))
        print(f"{q} range {fit.range_value} {cal.UNITS[q]}, {fit.temp_min:.2f}..{fit.temp_max:.2f} degC: "
              f"residual RMS {rms} {unit}; max {worst} {unit}")
        if fit.temp_max - fit.temp_min < 20.0:
            print(f"  warning: a span of {fit.temp_max - fit.temp_min:.1f} degC extrapolates poorly "
                  f"(sweep 0..80 degC, or a lower --degree)")
        if "truth" in result:
            err = result["truth"][q]["max_curve_error"]
            lo, hi = result["truth"][q]["temp_span_c"]
            print(f"  vs the emulated device's own offset+drift over {lo:.1f}..{hi:.1f} degC: max error "
                  + " ".join(f"{a} {v * scale:.3g}" for a, v in err.items()) + f" {unit}")
    print("TempComp (0x0E5 command 0x20), Comp(T) = A T^3 + B T^2 + C T + D, T in degC:")
    print(f"{'quantity':<8} {'range':>5} {'axis':<4} {'coef':<4} {'value (float32)':>16}")
    for u in result["uploads"]:
        print(f"{u['quantity']:<8} {u['range']:>5} {u['axis']:<4} {u['coef']:<4} {u['value']:>16.9g}")


def _print_mag(result: dict[str, Any]) -> None:
    s = result["sphere"]
    print(f"magnetometer from {result['samples']} samples ({result['source']})")
    print("sphere: centre (hard iron) " + ", ".join(f"{v:.3f}" for v in s["center"])
          + f" uT, radius {s['radius']:.3f} uT, residual RMS {s['residual_rms']:.3f} uT, max "
          f"{s['residual_max']:.3f} uT, coverage {s['coverage']:.2f}")
    if s["coverage"] < 0.2:
        print("  warning: the readings cover the sphere poorly: rotate the board in all directions")
    e = result["ellipsoid"]
    if "error" in e:
        print(f"ellipsoid: {e['error']}")
    else:
        print("ellipsoid: centre " + ", ".join(f"{v:.3f}" for v in e["center"]) + f" uT, radius {e['radius']:.3f}"
              f" uT, semi-axes " + ", ".join(f"{v:.3f}" for v in e["semi_axes"])
              + f" uT, residual RMS {e['residual_rms']:.3f} uT")
        print("  soft iron (reported, not uploaded: no parameter), W (m - c) lies on the sphere:")
        for row in e["soft_iron"]:
            print("    [" + " ".join(f"{v:+.5f}" for v in row) + "]")
        if result["offsets_from"] == "sphere" and e["residual_rms"] < 0.8 * s["residual_rms"]:
            print("  note: the ellipsoid fits clearly better (soft iron): --fit ellipsoid takes its centre")
    if "truth" in result:
        t = result["truth"]
        print("  emulated hard iron " + ", ".join(f"{v:g}" for v in t["hard_iron"]) + f" uT: {result['offsets_from']} centre error "
              + ", ".join(f"{v:+.3f}" for v in t["center_error"]) + f" uT; field {t['field_ut']:.3f} uT")
    print(f"parameters ({result['offsets_from']} centre): " + ", ".join(f"{n} = {v:.3f} uT" for n, v in result["offsets"].items()))


def _plot(plt: Any, result: dict[str, Any], rec: cal.Recording, path: str) -> None:
    if result["kind"] == "temp":
        fig, axes = plt.subplots(2, 3, figsize=(13, 7), sharex=True)
        grid = np.linspace(rec.temp_c.min(), rec.temp_c.max(), 200)
        for row, (q, fit) in enumerate(result["_fits"].items()):
            data = (rec.accel_g if q == "accel" else rec.gyro_dps) - fit.expected
            scale, unit = (1000.0, "mg") if q == "accel" else (1.0, "deg/s")
            for a in range(3):
                ax = axes[row, a]
                ax.plot(rec.temp_c, data[:, a] * scale, ".", ms=1, alpha=0.3, label="reading - expected")
                ax.plot(grid, fit.comp(grid)[:, a] * scale, "r-", label="Comp(T) fit")
                ax.set_title(f"{q} {'xyz'[a]}")
                ax.set_ylabel(unit)
                ax.grid(True)
                if row == 1:
                    ax.set_xlabel("die temperature (degC)")
        axes[0, 0].legend(loc="best")
    else:
        assert rec.mag_ut is not None
        m = rec.mag_ut[np.all(np.isfinite(rec.mag_ut), axis=1)]
        c = np.asarray(result["sphere"]["center"])
        fig, axes = plt.subplots(1, 3, figsize=(14, 5))
        for k, (i, j) in enumerate(((0, 1), (0, 2), (1, 2))):
            ax = axes[k]
            ax.plot(m[:, i], m[:, j], ".", ms=1, alpha=0.4, label="raw")
            ax.plot(m[:, i] - c[i], m[:, j] - c[j], ".", ms=1, alpha=0.4, label="hard iron removed")
            ax.plot([c[i]], [c[j]], "k+", ms=12)
            ax.set_xlabel(f"m{'xyz'[i]} (uT)")
            ax.set_ylabel(f"m{'xyz'[j]} (uT)")
            ax.set_aspect("equal")
            ax.grid(True)
        axes[0].legend(loc="best", markerscale=8)
    fig.suptitle(f"vimu calibrate {result['kind']}: {result['source']}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _upload(args: argparse.Namespace, result: dict[str, Any]) -> int:
    opened = open_bus_or_report(args, "calibrate")
    if opened is None:
        return 2
    bus, choice = opened
    report: dict[str, Any] = {"written": 0, "verified": False, "saved": False}
    result["upload"] = report
    try:
        client = ConfigClient(bus, timeout=args.timeout)
        client.unlock()
        mismatches: list[str] = []
        if result["kind"] == "temp":
            items = [(u["quantity"], u["range"], u["axis"], u["coef"], u["value"]) for u in result["uploads"]]
            for q, r, a, c, v in _iter_bar(items, "writing TempComp"):
                client.tc_set(q, r, a, c, v, unlock=False)
                report["written"] += 1
            for q, r, a, c, v in _iter_bar(items, "reading back"):
                back = client.tc_get(q, r, a, c)
                if back != v:
                    mismatches.append(f"{q} {r} {a} {c}: wrote {v!r}, read {back!r}")
        else:
            raws = [(name, params.get(name).to_raw(value)) for name, value in result["offsets"].items()]
            for name, raw in raws:
                client.set_raw(name, raw, unlock=False)
                report["written"] += 1
            for name, raw in raws:
                back = client.get_raw(name)
                if back != raw:
                    p = params.get(name)
                    mismatches.append(f"{name}: wrote {p.format_raw(raw)}, read {p.format_raw(back)}")
        if mismatches:
            report["mismatches"] = mismatches
            _err("read-back differs: " + "; ".join(mismatches))
            return 1
        report["verified"] = True
        client.unlock()  # the lock returns 30 s after the last write: make sure Save is accepted
        client.save()
        report["saved"] = True
        print(f"{PROG}: {report['written']} values written, read back and saved", file=sys.stderr)
        return 0
    except NackError as exc:
        report["error"] = str(exc)
        print(f"{PROG}: {exc}", file=sys.stderr)
        return 1
    except ProtocolError as exc:
        report["error"] = str(exc)
        _err(str(exc))
        return 1
    finally:
        bus.shutdown()


def main(args: argparse.Namespace) -> int:
    try:
        hard_iron = _vector(args.hard_iron, 3, "--hard-iron")
        soft_iron = _vector(args.soft_iron, 9, "--soft-iron").reshape(3, 3) if args.soft_iron else None
        if soft_iron is not None and not np.linalg.det(soft_iron) > 0:
            raise InputError("--soft-iron: the matrix must have a positive determinant")
        if args.scenario_duration is not None and not (math.isfinite(args.scenario_duration)
                                                       and args.scenario_duration > 0):
            raise InputError(f"--scenario-duration: {args.scenario_duration:g} is not a positive number of seconds")
        if args.every < 1:
            raise InputError(f"--every: {args.every} is not a positive number of cycles")
        if not (math.isfinite(args.timeout) and args.timeout > 0):
            raise InputError(f"--timeout: {args.timeout:g} is not a positive number of seconds")
        plt = _pyplot() if args.plot else None
        rec, board = _record(args, hard_iron, soft_iron)
        result = (_temp if args.kind == "temp" else _mag)(args, rec, board)
        if plt is not None:
            try:
                _plot(plt, result, rec, args.plot)
            except OSError as exc:
                raise InputError(f"--plot: cannot write {args.plot}: {exc.strerror or exc}") from None
    except ValueError as exc:  # InputError, TelemetryError, ConfigError, a fit without enough data
        _err(str(exc))
        return 2
    if not args.json:
        (_print_temp if args.kind == "temp" else _print_mag)(result)
        if args.plot:
            print(f"plot: {args.plot}")
    code = _upload(args, result) if args.upload else 0
    if args.json:
        print(json.dumps({k: v for k, v in result.items() if not k.startswith("_")}))
    return code
