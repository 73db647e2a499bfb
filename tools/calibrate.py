"""``vimu calibrate``: fit the temperature compensation (eq. 3.15) or the magnetometer's hard iron, and upload it.

    vimu run --scenario magcal --hard-iron -60,-40,-60 &   # a board with hard iron, turned in all directions
    vimu calibrate mag --upload                # records the node's IMU_MagRaw frames, fits, uploads, verifies
    vimu calibrate mag --emulated --hard-iron -60,-40,-60  # the method on an in-process board, no node
    vimu calibrate temp --upload               # the thermal scenario (0 -> 80 degC at rest), emulated
    vimu calibrate temp --telemetry sweep.csv --upload -i socketcan -c vcan0

mag, by default, calibrates the node on the bus, as the vendor tool does the real board: it records the node's
raw magnetometer frames (IMU_MagRaw, base+6) and its compensated ones (IMU_Mag, base+5) for ``--duration``
seconds while the board is turned in all directions (run the node with ``--scenario magcal``), fits a sphere (and an
ellipsoid) to the raw readings, and prints the centre (the mag-offset-x/y/z values) and the residual before (the
node's compensated field against the fitted radius, with the offsets it has now). ``--upload`` writes the offsets
(unlock, write, read back, save), then records ``--verify`` seconds of compensated frames and prints the residual
after. A fit that covers the sphere poorly is not uploaded.

temp, and mag with ``--emulated``, fit an emulated board in virtual time instead; ``--seed N`` picks the same device
(offsets, drift) as ``vimu run --seed N``, ``--hard-iron``/``--soft-iron`` its magnetometer. (An emulated
magnetometer is not the node's: an emulated mag fit is never uploaded.) A telemetry CSV has a header with the
columns t, ax, ay, az, gx, gy, gz, temp (g, deg/s, degC; a level board at rest) and mx, my, mz (uT) for mag. temp
prints the 24 TempComp values (quantity, range, axis, coef, float32) and the fit residuals; mag the sphere centre,
its radius and residuals, and an ellipsoid fit (soft iron: reported, there is no parameter for it).

Exit codes: 0 done; 1 the node answered NACK or read back another value, or a fit not uploaded; 2 bad input or no
bus; 3 no node answered.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any
from collections.abc import Iterator

import numpy as np

from vimu.firmware_sim import params, scenarios
from vimu.tools import argtypes
from vimu.analysis import calibration as cal
from vimu.tools.busargs import add_bus_arguments
from vimu.firmware_sim.errors import ProtocolError, ResponseTimeoutError, VimuError
from vimu.firmware_sim.frames import DBC_BASE_ID, Frames
from vimu.firmware_sim.params import TC_RANGES
from vimu.firmware_sim.scenarios.base import Scenario
from vimu.firmware_sim.sensors.bmi160 import drift_at
from vimu.firmware_sim.sensors.board import SensorBoard
from vimu.hil.client import DEFAULT_TIMEOUT_S, ConfigClient
from vimu.hil.recorder import collect
from vimu.tools.common import NO_NODE, open_bus_of

PROG = "vimu calibrate"
SCENARIO = {"temp": "thermal", "mag": "magcal"}
#: the hard iron of an emulated magnetometer when none is given: what the thesis measured (uT)
DEFAULT_HARD_IRON = (-60.0, -40.0, -60.0)
#: below this sphere coverage the fit is not uploaded (the board was not turned in all directions)
MIN_COVERAGE = 0.2
#: fewer raw samples than this are no calibration
MIN_SAMPLES = 100
#: the fitted radius must be the Earth field the node expects (parameters mag-field-n/e/d) within this share
RADIUS_TOLERANCE = 0.3


class InputError(VimuError, ValueError):
    """Bad input (or a fit without enough data): :func:`vimu.tools.cli.main` prints it in one line and exits 2."""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("calibrate", help="fit the temperature compensation or the magnetometer offsets, and upload",
                       description=__doc__, formatter_class=argtypes.RawDescriptionHelpFormatter)
    # the bus options also before the kind, as `vimu config` takes them on either side of its operation
    add_bus_arguments(p)
    p.add_argument("--timeout", type=argtypes.positive_seconds, default=DEFAULT_TIMEOUT_S, metavar="S",
                   help="seconds to wait for each response")
    kinds = p.add_subparsers(dest="kind", required=True, metavar="KIND")
    temp = kinds.add_parser("temp", help="eq. 3.15 coefficients, fitted on the emulated thermal sweep or a recording",
                            description="Fit the temperature compensation (eq. 3.15) of the accelerometer and the "
                                        "gyroscope: on an emulated board in the thermal scenario (0 -> 80 degC at "
                                        "rest), or on a recording (--telemetry); --upload writes the 24 TempComp "
                                        "values to the node over 0x0E5 and saves them.")
    temp.add_argument("--accel-range", type=int, default=8, choices=TC_RANGES["accel"],
                      help="the accelerometer range whose coefficients are fitted, g (default 8)")
    temp.add_argument("--gyro-range", type=int, default=250, choices=TC_RANGES["gyro"],
                      help="the gyroscope range whose coefficients are fitted, deg/s (default 250)")
    temp.add_argument("--degree", type=int, default=3, choices=(0, 1, 2, 3), help="polynomial degree (default 3)")
    _add_common(temp, "thermal")
    # what the shared code reads of a mag run
    temp.set_defaults(emulated=True, hard_iron=None, soft_iron=None, fit="sphere")
    mag = kinds.add_parser("mag", help="the magnetometer's hard-iron offsets, from the node's frames or emulated",
                           description="Fit the magnetometer's hard iron (sphere, and an ellipsoid for soft iron): "
                                       "from the node's IMU_MagRaw frames while it is turned in all directions "
                                       "(vimu run --scenario magcal), on an emulated board (--emulated), or on a "
                                       "recording (--telemetry); --upload writes mag-offset-x/y/z, saves them and "
                                       "checks the compensated field.")
    mag.add_argument("--emulated", action="store_true",
                     help="fit an in-process emulated board instead of the node on the bus")
    mag.add_argument("--duration", type=argtypes.positive_seconds, default=60.0, metavar="S",
                     help="from the bus: seconds of frames to record (default 60, one magcal lap)")
    mag.add_argument("--verify", type=argtypes.nonnegative_seconds, default=10.0, metavar="S",
                     help="from the bus, after --upload: seconds of compensated frames to check (default 10; 0: "
                          "no check)")
    mag.add_argument("--base-id", type=argtypes.base_id, default=DBC_BASE_ID, metavar="ID",
                     help="the node's output base ID (parameter can-id; default 0x100)")
    mag.add_argument("--hard-iron", type=argtypes.vector(3, "numbers X,Y,Z"), metavar="X,Y,Z",
                     help="emulated: hard iron of the magnetometer, uT (default -60,-40,-60, what the thesis "
                          "measured)")
    mag.add_argument("--soft-iron", type=argtypes.vector(9, "numbers, the matrix row by row"), metavar="M11,...,M33",
                     help="emulated: soft-iron matrix of the magnetometer, 9 numbers row by row (default identity)")
    mag.add_argument("--fit", choices=("sphere", "ellipsoid"), default="sphere",
                     help="whose centre becomes the offsets (default sphere; ellipsoid when there is soft iron)")
    _add_common(mag, "magcal")
    mag.set_defaults(accel_range=8, gyro_range=250, degree=3)  # the emulated board's ranges
    p.set_defaults(func=main)


def _add_common(p: argparse.ArgumentParser, scenario: str) -> None:
    """The options of both kinds: the emulated device, a recording, the output, the upload and its bus."""
    emulated = "" if scenario == "thermal" else "emulated: "
    p.add_argument("--seed", type=argtypes.seed, default=0,
                   help=f"{emulated}the emulated device and scenario (as vimu run --seed; default 0)")
    p.add_argument("--scenario-duration", type=argtypes.positive_seconds, metavar="S",
                   help=f"{emulated}seconds of the {scenario} scenario (default: its own length)")
    p.add_argument("--telemetry", metavar="FILE.csv", help="fit recorded readings instead of the emulated board")
    p.add_argument("--every", type=argtypes.count(1), default=10, metavar="N",
                   help=f"{emulated}keep every N-th 10 ms sample (default 10)")
    p.add_argument("--read-path", choices=("board", "node"), default="board",
                   help=f"{emulated}board (default): the chips' readings directly (fast); node: run the whole "
                        f"firmware in virtual time")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--plot", metavar="OUT.png", help="plot data and fit (needs matplotlib)")
    p.add_argument("--upload", action="store_true", help="write the result to the node over 0x0E5 and save it")
    add_bus_arguments(p, again=True)
    p.add_argument("--timeout", type=argtypes.positive_seconds, default=argparse.SUPPRESS, metavar="S",
                   help=f"seconds to wait for each response (default {DEFAULT_TIMEOUT_S:g})")


# --- the calibration motion and the device ----------------------------------------------------------------------
def calibration_scenario(name: str, seed: int = 0, duration: float | None = None) -> Scenario:
    """``scenarios.make(name, seed)`` ("thermal" or "magcal"), ``duration`` seconds long when given."""
    return scenarios.make(name, seed, **({} if duration is None else {"duration": duration}))


def emulated_board(seed: int, hard_iron: np.ndarray, soft_iron: np.ndarray | None = None) -> SensorBoard:
    """The device ``vimu run --seed N --hard-iron ... --soft-iron ...`` emulates (same random stream)."""
    return SensorBoard.default(np.random.default_rng(seed), hard_iron=hard_iron, soft_iron=soft_iron)


# --- helpers ----------------------------------------------------------------------------------------------------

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

    def __call__(self, n: float) -> None:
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


def _json_figures(value: Any, key: str = "") -> Any:
    """The result for JSON, each figure at its resolution: float32 coefficients in their shortest form (the same
    float32 when written back; what `vimu config tempcomp get` prints), other figures to 6 significant digits
    (uT to the 0.001 of the offsets and better): no 47.00580659962948."""
    if isinstance(value, dict):
        return {k: _json_figures(v, k if key not in ("coefficients",) else key) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_figures(v, key) for v in value]
    if isinstance(value, float):
        if key in ("coefficients", "value"):
            return float(str(np.float32(value)))
        return float(f"{value:.6g}")
    return value


def _dump(result: dict[str, Any]) -> str:
    return json.dumps(_json_figures({k: v for k, v in result.items() if not k.startswith("_")}))


def _err(text: str) -> None:
    print(f"{PROG}: error: {text}", file=sys.stderr)


# --- the work ---------------------------------------------------------------------------------------------------
def _record(args: argparse.Namespace, hard_iron: np.ndarray, soft_iron: np.ndarray | None
            ) -> tuple[cal.Recording, SensorBoard | None]:
    if args.telemetry:
        return cal.load_recording_csv(args.telemetry, need=("temp",) if args.kind == "temp" else ("mag",)), None
    try:
        sc = calibration_scenario(SCENARIO[args.kind], args.seed, args.scenario_duration)
    except ValueError as exc:
        raise InputError(f"--scenario-duration {args.scenario_duration:g}: {exc}") from None
    board = emulated_board(args.seed, hard_iron, soft_iron)
    duration = cal.scenario_duration(sc)
    n = cal.samples(duration, args.every)
    if n < MIN_SAMPLES:
        raise InputError(f"--every {args.every}: {n} samples of the {duration:g} s {sc.name} scenario, at least "
                         f"{MIN_SAMPLES} are needed (a smaller --every, or a longer --scenario-duration)")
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
        print("  emulated hard iron " + ", ".join(f"{v:g}" for v in t["hard_iron"])
              + f" uT: {result['offsets_from']} centre error "
              + ", ".join(f"{v:+.3f}" for v in t["center_error"]) + f" uT; field {t['field_ut']:.3f} uT")
    print(f"parameters ({result['offsets_from']} centre): "
          + ", ".join(f"{n} = {v:.3f} uT" for n, v in result["offsets"].items()))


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


def _write(client: ConfigClient, result: dict[str, Any], report: dict[str, Any]) -> int:
    """Write the result over 0x0E5 (unlock, write, read back, save); 0, or 1 after a one-line error."""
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


def _upload(args: argparse.Namespace, result: dict[str, Any]) -> int:
    bus, choice = open_bus_of(args, "calibrate")
    report: dict[str, Any] = {"written": 0, "verified": False, "saved": False}
    result["upload"] = report
    try:
        return _write(ConfigClient(bus, timeout=args.timeout), result, report)
    except ProtocolError as exc:  # NackError is one: "node refused ...: NACK n (Reason)"
        report["error"] = str(exc)
        _err(str(exc))
        return NO_NODE if isinstance(exc, ResponseTimeoutError) else 1
    finally:
        bus.shutdown()


# --- mag from the bus ---------------------------------------------------------------------------------------------
def _field(samples: list[tuple[float, dict[str, Any]]], prefix: str) -> np.ndarray:
    return np.array([[d[f"{prefix}X"], d[f"{prefix}Y"], d[f"{prefix}Z"]] for _, d in samples], dtype=float)


def _norm_residual(m: np.ndarray, radius: float) -> float:
    """RMS of |m| - radius (uT): how far the compensated field is from a sphere about 0 of the field's radius."""
    if m.size == 0:
        return math.nan
    return float(np.sqrt(np.mean((np.linalg.norm(m, axis=1) - radius) ** 2)))


def _record_bus(bus: Any, frames: Frames, names: list[str], duration: float, desc: str
                ) -> dict[str, list[tuple[float, dict[str, Any]]]]:
    bar = _Bar(int(math.ceil(duration)), desc)
    acc = {"s": 0.0, "shown": 0}

    def progress(dt: float) -> None:
        acc["s"] += dt
        whole = min(int(acc["s"]), int(math.ceil(duration)))
        if whole > acc["shown"]:
            bar(whole - acc["shown"])
            acc["shown"] = whole

    try:
        return collect(bus, frames, names, duration, progress)
    finally:
        bar.close()


def _mag_from_bus(args: argparse.Namespace) -> int:
    plt = _pyplot() if args.plot else None
    bus, choice = open_bus_of(args, "calibrate")
    frames = Frames(args.base_id)
    result: dict[str, Any] = {"kind": "mag"}
    try:
        client = ConfigClient(bus, timeout=args.timeout)
        before = {f"mag-offset-{a}": client.get(f"mag-offset-{a}") for a in "xyz"}
        field = math.sqrt(sum(client.get(f"mag-field-{a}") ** 2 for a in "ned"))
        got = _record_bus(bus, frames, ["IMU_MagRaw", "IMU_Mag"], args.duration, "recording IMU_MagRaw")
        raw_s = got["IMU_MagRaw"]
        raw, comp = _field(raw_s, "MagRaw"), _field(got["IMU_Mag"], "Mag")
        span = raw_s[-1][0] - raw_s[0][0] if len(raw_s) > 1 else 0.0
        source = (f"node at 0x{args.base_id:03X} on {choice.interface} {choice.channel}: {len(raw)} IMU_MagRaw "
                  f"frames over {span:.1f} s")
        if len(raw) < MIN_SAMPLES:
            _err(f"{source}: at least {MIN_SAMPLES} are needed")
            return 1
        rec = cal.Recording(np.array([t for t, _ in raw_s]), np.zeros((len(raw), 3)), np.zeros((len(raw), 3)),
                            np.full(len(raw), math.nan), raw, source=source)
        try:
            result = _mag(args, rec, None)
        except ValueError as exc:  # a fit without enough data
            raise InputError(str(exc)) from None
        sphere = result["_fits"]["sphere"]
        chosen = result["_fits"]["ellipsoid"] if result["offsets_from"] == "ellipsoid" else sphere
        result["offsets_before"] = before
        result["field_expected_ut"] = round(field, 2)
        result["residual_before"] = round(_norm_residual(comp, sphere.radius), 3)
        result["residual_after_predicted"] = round(_norm_residual(raw - chosen.center, sphere.radius), 3)
        code = 0
        if args.upload:
            turn = "run the node with --scenario magcal, or turn the board in all directions, for longer (--duration)"
            if field > 0 and abs(sphere.radius - field) > RADIUS_TOLERANCE * field:
                _err(f"not uploaded: the fitted sphere's radius {sphere.radius:.1f} uT is not the Earth field the "
                     f"node expects ({field:.1f} uT, parameters mag-field-n/e/d): the board was not turned enough; "
                     f"{turn}")
                code = 1
            elif sphere.coverage < MIN_COVERAGE:
                _err(f"not uploaded: the readings cover the sphere poorly (coverage {sphere.coverage:.2f} < "
                     f"{MIN_COVERAGE}): {turn}")
                code = 1
            else:
                report: dict[str, Any] = {"written": 0, "verified": False, "saved": False}
                result["upload"] = report
                code = _write(client, result, report)
                if code == 0 and args.verify > 0:
                    after = _record_bus(bus, frames, ["IMU_Mag"], args.verify, "verifying IMU_Mag")
                    result["residual_after"] = round(_norm_residual(_field(after["IMU_Mag"], "Mag"),
                                                                    sphere.radius), 3)
        if not args.json:
            _print_mag(result)
            _print_residuals(result)
        if plt is not None:
            _plot(plt, result, rec, args.plot)
            if not args.json:
                print(f"plot: {args.plot}")
        if args.json:
            print(_dump(result))
        return code
    except ProtocolError as exc:  # no node, a NACK
        _err(str(exc))
        return NO_NODE if isinstance(exc, ResponseTimeoutError) else 1
    finally:
        bus.shutdown()


def _print_residuals(result: dict[str, Any]) -> None:
    before = ", ".join(f"{v:g}" for v in result["offsets_before"].values())
    print(f"residual (|compensated field| - radius, RMS): before {result['residual_before']:.3f} uT with the "
          f"node's offsets {before} uT", end="")
    if "residual_after" in result:
        print(f"; after {result['residual_after']:.3f} uT with the uploaded ones")
    else:
        print(f"; {result['residual_after_predicted']:.3f} uT expected with the fitted ones"
              + ("" if "upload" in result else " (--upload writes them)"))


def main(args: argparse.Namespace) -> int:
    if args.kind == "mag" and not args.emulated and args.telemetry is None:
        return _mag_from_bus(args)
    try:
        if args.kind == "mag" and args.emulated and args.upload:
            raise InputError("--emulated fits an in-process magnetometer, not the node's: its offsets would "
                             "mis-calibrate the node. Calibrate the node from the bus (vimu calibrate mag --upload, "
                             "with the node running --scenario magcal)")
        hard_iron = np.array(args.hard_iron if args.hard_iron is not None else DEFAULT_HARD_IRON, dtype=float)
        soft_iron = np.array(args.soft_iron, dtype=float).reshape(3, 3) if args.soft_iron else None
        if soft_iron is not None and not np.linalg.det(soft_iron) > 0:
            raise InputError("--soft-iron: the matrix must have a positive determinant")
        plt = _pyplot() if args.plot else None
        rec, board = _record(args, hard_iron, soft_iron)
        result = (_temp if args.kind == "temp" else _mag)(args, rec, board)
        if plt is not None:
            try:
                _plot(plt, result, rec, args.plot)
            except OSError as exc:
                raise InputError(f"--plot: cannot write {args.plot}: {exc.strerror or exc}") from None
    except ValueError as exc:  # InputError, TelemetryError, ConfigError, a fit without enough data
        raise exc if isinstance(exc, VimuError) else InputError(str(exc)) from None
    if not args.json:
        (_print_temp if args.kind == "temp" else _print_mag)(result)
        if args.plot:
            print(f"plot: {args.plot}")
    code = _upload(args, result) if args.upload else 0
    if args.json:
        print(_dump(result))
    return code
