"""The HIL report from a recording alone (``vimu hil``, ``vimu hil --analyze REC``): the IMU's angle frames against
the rig's, as in the thesis' Figures 4.9, 4.13 and 4.16.

From any recording python-can reads (.trc, .asc, .blf, .log, .csv), decoded through the DBC: the rig's
``RIG_State`` (the shaft angle), the IMU node's ``IMU_Angles`` at its base ID (its roll), ``GPS_Velocity``.

* **Error**: at each angle frame of the IMU, its roll less the rig's shaft angle at that frame's timestamp (linear
  between the rig's frames), wrapped to +-180 deg; RMS, max |.| and 99th percentile over the frames after
  convergence: ``settle_s`` after the first valid angle frame (the filter converged at rest before the rig moves).
* **Latency**: the shift of the IMU's roll against the rig's angle that makes them agree best (least RMS, searched
  over -50..+250 ms in 1 ms steps, on the moving part only: |rate| > 1 deg/s); positive: the IMU lags.
* **Frames lost**: from the rolling counters (RigCounter, AngleCounter, GpsCounter): the jumps less one.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from collections.abc import Iterable
from typing import Any

import can
import numpy as np

from vimu.firmware_sim.errors import VimuError
from vimu.firmware_sim.frames import DBC_BASE_ID, Frames

SETTLE_S = 5.0
LAG_RANGE_MS = (-50, 250)


class AnalysisError(VimuError, ValueError):
    """A recording that has no HIL run in it (no rig or no IMU angle frames), or that cannot be read."""


@dataclass
class Series:
    """One signal of a HIL run against time: ``t`` in s from the rig's start, ``v`` in deg."""

    t: np.ndarray
    v: np.ndarray


@dataclass
class HilReport:
    """The figures of one HIL run (degrees, seconds, milliseconds)."""

    source: str
    filter: str
    duration_s: float
    rig_frames: int
    imu_frames: int
    gps_frames: int
    gps_fixes: int
    lost: dict[str, int]
    settle_s: float
    compared: int
    rms_deg: float
    max_deg: float
    p99_deg: float
    latency_ms: float
    fallback_share: float
    rig_range_deg: tuple[float, float]
    series: dict[str, Series] = field(default_factory=dict, repr=False)

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("series")
        return d


def _lost(counters: list[int]) -> int:
    return int(sum((b - a - 1) % 256 for a, b in zip(counters, counters[1:])))


def read_frames(path: str | Path) -> list[can.Message]:
    """Every frame of a recording (python-can's reader for its suffix); AnalysisError when it cannot be read."""
    try:
        with can.LogReader(str(path)) as reader:
            return [m for m in reader if not m.is_error_frame]
    except (OSError, ValueError, EOFError, KeyError, IndexError, TypeError, can.CanError, UnicodeDecodeError) as exc:
        raise AnalysisError(f"{path}: cannot read the recording: {exc}") from None


def analyze(messages: Iterable[can.Message], base_id: int = DBC_BASE_ID, settle_s: float = SETTLE_S,
            source: str = "") -> HilReport:
    """The report of the frames in ``messages`` (one run; see the module docstring)."""
    frames = Frames(base_id)
    rig_id, gps_id = frames.frame_id("RIG_State"), frames.frame_id("GPS_Velocity")
    ang_id = frames.frame_id("IMU_Angles")
    from cantools.database.errors import DecodeError  # the DBC above loaded it: importing this module stays cheap

    rig_t: list[float] = []
    rig_a: list[float] = []
    rig_r: list[float] = []
    rig_c: list[int] = []
    rig_run: list[bool] = []
    imu_t: list[float] = []
    imu_r: list[float] = []
    imu_valid: list[bool] = []
    imu_fb: list[bool] = []
    imu_c: list[int] = []
    filt: list[str] = []
    gps_c: list[int] = []
    gps_fix = 0
    for m in messages:
        fid = m.arbitration_id
        if m.is_extended_id or m.is_remote_frame or fid not in (rig_id, gps_id, ang_id):
            continue
        try:
            d = frames.decode(m, decode_choices=True)
        except DecodeError:  # a frame that does not fit the DBC (too short): not part of the report
            continue
        if d is None:
            continue
        s = d.signals
        if fid == rig_id:
            rig_t.append(float(m.timestamp))
            rig_a.append(float(s["RigAngle"]))
            rig_r.append(float(s["RigRate"]))
            rig_c.append(int(s["RigCounter"]))
            rig_run.append(bool(int(s["RigRunning"])))
        elif fid == ang_id:
            imu_t.append(float(m.timestamp))
            imu_r.append(float(s["Roll"]))
            imu_valid.append(bool(int(s["AngleValid"])))
            imu_fb.append(bool(int(s["AngleFallback"])))
            imu_c.append(int(s["AngleCounter"]))
            filt.append(str(s["AngleFilter"]))
        else:
            gps_c.append(int(s["GpsCounter"]))
            gps_fix += str(s["GpsFix"]) != "none"
    if len(rig_t) < 2:
        raise AnalysisError(f"{source or 'the recording'}: no rig in it (RIG_State 0x{rig_id:03X}: {len(rig_t)} "
                            f"frames)")
    if not imu_t:
        raise AnalysisError(f"{source or 'the recording'}: no IMU angles in it (IMU_Angles at base 0x{base_id:03X}: "
                            f"0x{ang_id:03X}); another base ID? (--base-id)")
    rt, ra, rr, run = np.array(rig_t), np.array(rig_a), np.array(rig_r), np.array(rig_run)
    order = np.argsort(rt, kind="stable")
    rt, ra, rr, run = rt[order], ra[order], rr[order], run[order]
    it, ir = np.array(imu_t), np.array(imu_r)
    valid = np.array(imu_valid)
    # the time origin: the rig's start (its first frame running; the first frame when it never ran)
    t0 = float(rt[run][0]) if run.any() else float(rt[0])
    first_valid = it[valid][0] if valid.any() else it[-1]
    keep = (it >= first_valid + settle_s) & (it >= rt[0]) & (it <= rt[-1])
    err = np.array([], dtype=float)
    if keep.any():
        err = (ir[keep] - np.interp(it[keep], rt, ra) + 180.0) % 360.0 - 180.0
    rms = float(np.sqrt(np.mean(err ** 2))) if err.size else math.nan
    mx = float(np.max(np.abs(err))) if err.size else math.nan
    p99 = float(np.percentile(np.abs(err), 99)) if err.size else math.nan
    latency = _latency_ms(it[keep], ir[keep], rt, ra, rr)
    fb = np.array(imu_fb)
    series = {"rig": Series(rt - t0, ra), "imu": Series(it - t0, ir),  # seconds from the rig's start
              "error": Series(it[keep] - t0, err)}
    return HilReport(
        source=source, filter=max(set(filt), key=filt.count) if filt else "?",
        duration_s=float(max(rt[-1], it[-1]) - min(rt[0], it[0])), rig_frames=len(rt), imu_frames=len(it),
        gps_frames=len(gps_c),
        gps_fixes=gps_fix, lost={"rig": _lost(rig_c), "imu": _lost(imu_c), "gps": _lost(gps_c)}, settle_s=settle_s,
        compared=int(err.size), rms_deg=rms, max_deg=mx, p99_deg=p99, latency_ms=latency,
        fallback_share=float(np.mean(fb[keep])) if keep.any() else math.nan,
        rig_range_deg=(float(ra.min()), float(ra.max())), series=series)


def _latency_ms(t: np.ndarray, roll: np.ndarray, rt: np.ndarray, ra: np.ndarray, rr: np.ndarray) -> float:
    """The shift (ms) of the IMU's roll against the rig's angle with the least RMS difference, while moving."""
    if t.size < 10:
        return math.nan
    moving = np.abs(np.interp(t, rt, rr)) > 1.0
    if moving.sum() < 10:
        return math.nan
    tm, rm = t[moving], roll[moving]
    lags = np.arange(LAG_RANGE_MS[0], LAG_RANGE_MS[1] + 1) * 1e-3
    costs = []
    for lag in lags:
        e = (rm - np.interp(tm - lag, rt, ra) + 180.0) % 360.0 - 180.0
        costs.append(float(np.mean(e * e)))
    return float(lags[int(np.argmin(costs))] * 1e3)


def analyze_file(path: str | Path, base_id: int = DBC_BASE_ID, settle_s: float = SETTLE_S) -> HilReport:
    return analyze(read_frames(path), base_id=base_id, settle_s=settle_s, source=str(path))


def plot(reports: list[HilReport], path: str | Path, title: str = "") -> Path:
    """A PNG like thesis Figures 4.9, 4.13 and 4.16: the rig's angle and each filter's IMU roll (top), the error
    (bottom), filters layered."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(11, 6.5), sharex=True, gridspec_kw={"height_ratios": [3, 2]})
    rig = reports[0].series["rig"]
    ax1.plot(rig.t, rig.v, color="black", lw=1.6, label="rig (shaft angle)")
    for r in reports:
        s, e = r.series["imu"], r.series["error"]
        line, = ax1.plot(s.t, s.v, lw=0.9, label=f"IMU {r.filter}")
        ax2.plot(e.t, e.v, lw=0.8, color=line.get_color(),
                 label=f"{r.filter}: RMS {r.rms_deg:.2f}, max {r.max_deg:.2f} deg")
    ax1.set_ylabel("roll (deg)")
    ax2.set_ylabel("IMU - rig (deg)")
    ax2.set_xlabel("time from the rig's start (s)")
    ax1.legend(loc="upper right", fontsize=8)
    ax2.legend(loc="upper right", fontsize=8)
    ax2.axhline(0.0, color="grey", lw=0.6)
    ax1.grid(alpha=0.3)
    ax2.grid(alpha=0.3)
    fig.suptitle(title or "HIL: the IMU on the stepper rig")
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
