"""The result of a PIL session (``vimu.hil.pil``): what a PIL test asserts on.

Per step the node's angles and flags (its PIL_State), the reference's (the firmware offline, float64, on the same
frames) and the truth; the figures (:meth:`PilResult.deviation` node vs reference, :meth:`PilResult.accuracy` node
vs truth, :meth:`PilResult.deviation_bound` what the session can promise) and the assert helpers
(:meth:`PilResult.assert_deviation`, :meth:`PilResult.assert_accuracy`): an AssertionError of one paragraph that
names the angle, the worst step and the CSV and PNG saved (:func:`write_csv`, :func:`plot`: ``vimu pil --out``
writes the same), in the test's ``tmp_path`` under the pytest plugin (``vimu.hil.artifacts``).
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from collections.abc import Sequence

import numpy as np

from vimu.firmware_sim.sensors.pil import FALLBACK, FLAG_BITS, VALID
from vimu.analysis.simulation import CONVERGENCE_S
from vimu.hil import artifacts

ANGLES = ("roll", "pitch", "yaw")
#: lockstep: the node's angle is the reference's rounded to float32, at most half a float32 step (2**-24 of the
#: angle) off; the bound is one step (2**-23 of the largest angle), should a last bit ever round the other way
FLOAT32_STEP = 2.0 ** -23
NO_PLOT = "no plot: matplotlib is not installed; pip install 'vimu[plot]'"


def _fig(x: float) -> str:
    return f"{x:.3g}"


def _wrap(d: np.ndarray) -> np.ndarray:
    """Angle differences to -180 ... 180 deg."""
    return (d + 180.0) % 360.0 - 180.0


class _Flag:
    """A flag per step as a bool array, of the node's (``flags``) or the reference's (``ref_flags``) PIL state."""

    def __init__(self, name: str, ref: bool = False) -> None:
        self.bit, self.attr = FLAG_BITS[name], ("ref_flags" if ref else "flags")

    def __get__(self, result: Any, owner: type | None = None) -> Any:
        return self if result is None else (getattr(result, self.attr) & self.bit) != 0


_FLAGS = ("valid", "fallback", "stale", "saturated", "step_lost")


def _empty(dtype: Any) -> Any:
    return field(default_factory=lambda: np.zeros(0, dtype))


@dataclass
class PilResult:
    """Per step (arrays over the steps sent): ``t`` (s), ``node`` and ``ref`` (roll, pitch, yaw in deg; ``node`` is
    NaN where no answer came), ``truth`` (NaN where unknown), ``filter_ms`` (the node's filter task), ``flags`` and
    ``ref_flags`` (``sensors.pil.FLAG_BITS``, read as bool arrays: ``valid``, ``fallback``, ``stale``,
    ``saturated``, ``step_lost``, ``ref_valid``, ...; False where no answer came), ``active`` (the filter whose
    angles the node sent). Per session: steps sent, answered, lost; late inputs (real time: ``late_steps``, the
    steps a cycle ran on again, from ``cycle_steps``); the node's PIL_Status counters (this session's: they start
    at 0)."""

    filter_name: str
    pacing: str
    t: np.ndarray
    node: np.ndarray
    ref: np.ndarray
    truth: np.ndarray
    filter_ms: np.ndarray
    sent: int
    answered: int
    lost: int
    late: int
    node_status: dict[str, int] = field(default_factory=dict)
    steps_per_s: float = 0.0
    flags: np.ndarray = _empty(np.uint8)
    ref_flags: np.ndarray = _empty(np.uint8)
    #: real time: the step each of the node's cycles ran on, in order (a step twice: a late cycle; one missing: lost)
    cycle_steps: np.ndarray = _empty(np.int64)
    #: real time: the node's host stalls during the session (s; its SIM_HostStatus): it held a reading longer
    node_stalls_s: np.ndarray = _empty(np.float64)
    #: the filter the node falls back to (PilFallback): "" for one without a backup
    backup: str = ""

    valid, fallback, stale, saturated, step_lost = (_Flag(n) for n in _FLAGS)
    ref_valid, ref_fallback, ref_stale, ref_saturated, ref_step_lost = (_Flag(n, ref=True) for n in _FLAGS)

    def __post_init__(self) -> None:
        """A result made without flags: none set."""
        n = len(self.t)
        self.flags = self.flags if len(self.flags) else np.zeros(n, np.uint8)
        self.ref_flags = self.ref_flags if len(self.ref_flags) else np.zeros(n, np.uint8)

    @property
    def has_answer(self) -> np.ndarray:
        """Per step: whether the node's state came."""
        return np.all(np.isfinite(self.node), axis=1)

    @property
    def active(self) -> np.ndarray:
        """Per step: the filter whose angles the node sent (its backup where it fell back; "" without an answer)."""
        backup = np.where(self.fallback, self.backup or self.filter_name, self.filter_name)
        return np.where(self.has_answer, backup, "")

    def _diff(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        d = a - b
        d[:, 0] = _wrap(d[:, 0])
        d[:, 2] = _wrap(d[:, 2])
        return d

    def deviation(self) -> dict[str, dict[str, float]]:
        """Node vs reference per angle, deg: max and RMS over the answered steps."""
        ok = self.has_answer
        d = self._diff(self.node[ok], self.ref[ok])
        return {name: {"max": float(np.max(np.abs(d[:, i]))) if len(d) else math.nan,
                       "rms": float(np.sqrt(np.mean(d[:, i] ** 2))) if len(d) else math.nan}
                for i, name in enumerate(ANGLES)}

    def accuracy(self, after_s: float = CONVERGENCE_S) -> dict[str, dict[str, float]] | None:
        """The node against the truth, deg: RMS and max after the convergence window (None without a truth)."""
        ok = self.has_answer & np.all(np.isfinite(self.truth[:, :2]), axis=1) & (self.t >= after_s)
        if not ok.any():
            return None
        d = self._diff(self.node[ok], self.truth[ok])
        return {name: {"rms": float(np.sqrt(np.nanmean(d[:, i] ** 2))), "max": float(np.nanmax(np.abs(d[:, i])))}
                for i, name in enumerate(ANGLES)}

    @property
    def late_steps(self) -> np.ndarray:
        """Real time: the step of each late cycle (one that found no new step and ran on this one again)."""
        c = self.cycle_steps
        return c[1:][c[1:] == c[:-1]]

    def deviation_bound(self) -> dict[str, float]:
        """What the node may deviate from the reference, deg per angle: what this session can promise.

        Lockstep: one float32 step at the largest angle (the state frames' float32 leaves half of it; nothing else
        differs). Real time, from what the session measured (the node runs on its own tick and its own clock):
        the reference's largest change in one step (its rate x dt: a tick up to a period late holds a reading that
        much longer), and as much again per step's time of the node's longest host stall (its SIM_HostStatus: the
        grid goes on, the next cycle catches up); plus the error of the cycles that ran on another step's
        readings: the node's integral of the rates it used against the reference's (a late cycle on the previous
        step's readings leaves it rate x dt off until a skipped step takes it back), as if the filter never
        corrected it; plus the largest jump of the reference (a filter switch, an initialisation: a change that is
        no rate) next to a lost or late step or to a step where the node's fallback or valid flag is not the
        reference's: there the node makes it a step apart (each side decides on its own clock)."""
        ref = np.nan_to_num(self.ref)
        if self.pacing != "realtime" or len(ref) < 3:
            return {a: float(np.max(np.abs(ref[:, i]), initial=0.0)) * FLOAT32_STEP for i, a in enumerate(ANGLES)}
        change = np.zeros_like(ref)
        change[1:] = self._diff(ref[1:], ref[:-1])  # the reference's change into each step
        # its rate x dt: a 3-step median (a one-step jump is no rate)
        rate = np.median(np.stack((np.roll(change, 1, 0), change, np.roll(change, -1, 0))), axis=0)
        speed = np.abs(rate)
        dt = float(np.median(np.diff(self.t)))
        held = speed.max(axis=0) * (1.0 + float(np.max(self.node_stalls_s, initial=0.0)) / dt)  # tick, stalls
        bound = held + self._held_error(rate) + self._jump_error(np.abs(change - rate), speed)
        return {a: float(bound[i]) for i, a in enumerate(ANGLES)}

    def _held_error(self, rate: np.ndarray) -> np.ndarray:
        """The largest gap, per angle, between the sum of the rates (x dt) the node's cycles ran on and the
        reference's, at each step's first cycle."""
        used = self.cycle_steps
        if not len(used):
            return np.zeros(3)
        steps, first = np.unique(used, return_index=True)
        gap = np.cumsum(rate[used], axis=0)[first] - np.cumsum(rate, axis=0)[steps]
        return np.abs(gap).max(axis=0)

    def _jump_error(self, jump: np.ndarray, speed: np.ndarray) -> np.ndarray:
        """The reference's largest jump (its change beyond its rate) into or out of a lost or late step or a step
        where the node's fallback or valid flag is not the reference's, plus the step's rate x dt (the node
        moves on while the reference jumps)."""
        apart = ((self.flags ^ self.ref_flags) & (VALID | FALLBACK)).astype(bool) & self.has_answer
        where = np.concatenate((np.flatnonzero(apart | ~self.has_answer), self.late_steps)).astype(int)
        if not len(where):
            return np.zeros(3)
        step = jump + speed
        return np.maximum(step, np.vstack((step[1:], step[-1:])))[where].max(axis=0)

    def summary(self) -> dict[str, Any]:
        fm = self.filter_ms[np.isfinite(self.filter_ms)]
        return {"filter": self.filter_name, "pacing": self.pacing, "steps_sent": self.sent,
                "steps_answered": self.answered, "steps_lost": self.lost, "inputs_late": self.late,
                "node_status": self.node_status, "steps_per_s": round(self.steps_per_s, 1),
                "deviation_deg": self.deviation(), "deviation_bound_deg": self.deviation_bound(),
                "accuracy_deg": self.accuracy(),
                "filter_task_ms": {"median": float(np.median(fm)) if len(fm) else math.nan,
                                   "max": float(np.max(fm)) if len(fm) else math.nan}}

    # --- the assert helpers -------------------------------------------------------------------------------------
    def assert_deviation(self, max_deg: float | None = None, angles: Sequence[str] = ANGLES) -> None:
        """AssertionError unless the node stays within ``max_deg`` of the reference at every answered step, each
        of ``angles``; without ``max_deg`` within :meth:`deviation_bound` (lockstep: float32; real time: derived
        from the session's late and lost steps). The message names the angle, the worst step's time and value,
        the CSV and the PNG saved."""
        __tracebackhide__ = True  # pytest: the failure points at the test's line
        if max_deg is None:
            bound, note = self.deviation_bound(), self._bound_note()
        else:
            bound, note = {a: float(max_deg) for a in ANGLES}, ""
        self._check("deviation", self.ref, _angles(angles), 0.0, bound, {}, note)

    def assert_accuracy(self, max_deg: float | None = None, rms_deg: float | None = None,
                        after_s: float = CONVERGENCE_S, angles: Sequence[str] = ("roll", "pitch")) -> None:
        """AssertionError unless the node is within ``max_deg`` of the truth at every answered step from
        ``after_s`` on and its RMS error within ``rms_deg``, each of ``angles`` (default roll and pitch: a yaw
        needs a heading aid). The message as :meth:`assert_deviation`'s."""
        __tracebackhide__ = True  # pytest: the failure points at the test's line
        if max_deg is None and rms_deg is None:
            raise ValueError("assert_accuracy needs a bound: max_deg, rms_deg or both")
        names = _angles(angles)
        maxb = {} if max_deg is None else {a: float(max_deg) for a in names}
        rmsb = {} if rms_deg is None else {a: float(rms_deg) for a in names}
        self._check("accuracy", self.truth, names, float(after_s), maxb, rmsb, "")

    def _bound_note(self) -> str:
        if self.pacing == "realtime":
            stalls = len(self.node_stalls_s)
            return f", derived from the session's {self.lost} lost and {self.late} late steps" + (
                f" and the node's {stalls} stalls of up to {1e3 * float(np.max(self.node_stalls_s)):.0f} ms" if stalls
                else "")
        return ", one float32 step"

    def _errors(self, against: np.ndarray, i: int, after_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(t, |node - against|) of angle ``i`` over the answered steps from ``after_s`` where ``against`` is known."""
        ok = self.has_answer & np.isfinite(against[:, i]) & (self.t >= after_s)
        d = self.node[ok, i] - against[ok, i]
        return self.t[ok], np.abs(d if i == 1 else _wrap(d))

    def _check(self, kind: str, against: np.ndarray, angles: list[str], after_s: float, maxb: dict[str, float],
               rmsb: dict[str, float], note: str) -> None:
        """Each angle's figures noted (JUnit properties under the plugin); on a failure the files saved and one
        AssertionError naming every angle out of its bounds."""
        __tracebackhide__ = True
        sink = artifacts.current()
        failed = [v for v in (self._verdict(kind, against, a, after_s, maxb, rmsb, note, sink) for a in angles)
                  if v is not None]
        sink.properties.extend([("vimu.steps_lost", self.lost), ("vimu.inputs_late", self.late)])
        if failed:
            angle, _, at = failed[0]
            files = self._save(sink, kind, angle, at)
            raise AssertionError("; ".join(clause for _, clause, _ in failed) + "; " + files)

    def _verdict(self, kind: str, against: np.ndarray, angle: str, after_s: float, maxb: dict[str, float],
                 rmsb: dict[str, float], note: str, sink: artifacts.Artifacts
                 ) -> tuple[str, str, float | None] | None:
        """One angle: its figures noted; (angle, the failure in words, the worst step's t) or None within bounds."""
        what = "reference" if kind == "deviation" else "truth"
        t, err = self._errors(against, ANGLES.index(angle), after_s)
        if not len(err):
            why = f" from t={after_s:g} s" if after_s else f" ({self.lost} of {self.sent} steps lost)"
            return angle, f"{angle}: no answered step to compare with the {what}{why}", None
        k = int(np.argmax(err))
        worst, rms = float(err[k]), float(np.sqrt(np.mean(err ** 2)))
        for key, value in (("max_deg", worst), ("rms_deg", rms), ("max_bound_deg", maxb.get(angle)),
                           ("rms_bound_deg", rmsb.get(angle))):
            if value is not None:
                sink.properties.append((f"vimu.{kind}.{angle}.{key}", round(value, 9)))
        clause = _clause(angle, what, worst, float(t[k]), rms, self._span(len(err), after_s), maxb.get(angle),
                         rmsb.get(angle), note)
        return None if clause is None else (angle, clause, float(t[k]))

    def _span(self, n: int, after_s: float) -> str:
        if after_s:
            return f"{n} steps from t={after_s:g} s"
        return f"{n} steps" if n == self.sent else f"{n} of {self.sent} steps"

    def _save(self, sink: artifacts.Artifacts, kind: str, angle: str, mark_t: float | None) -> str:
        """The CSV and (with matplotlib) the PNG of this result, saved for a failure: where, in words."""
        base = sink.base(f"pil-{kind}")
        data = base.with_suffix(".csv")
        write_csv(data, self)
        sink.files.append(data)
        sink.properties.append(("vimu.data", str(data)))
        png = base.with_suffix(".png")
        against = "ref" if kind == "deviation" else "truth"
        try:
            plot(png, self, f"PIL {self.pacing}: {self.filter_name}, {kind} of the {angle}", angle, against, mark_t)
        except ImportError:
            return f"data: {data} ({NO_PLOT})"
        sink.files.append(png)
        sink.properties.append(("vimu.plots", str(png)))
        return f"plots: {png}, data: {data}"


def _angles(angles: Sequence[str]) -> list[str]:
    names = [angles] if isinstance(angles, str) else list(angles)
    for a in names:
        if a not in ANGLES:
            raise ValueError(f"angles are roll, pitch and yaw, not {a!r}")
    return names


def _clause(angle: str, what: str, worst: float, at: float, rms: float, span: str, maxb: float | None,
            rmsb: float | None, note: str) -> str | None:
    """One angle's failure in words (None within its bounds): the worst step or the RMS, the bounds, the steps."""
    over_max = maxb is not None and not worst <= maxb
    over_rms = rmsb is not None and not rms <= rmsb
    if not (over_max or over_rms):
        return None
    rms_part = f"rms {_fig(rms)} deg" + (f", bound {_fig(rmsb)} deg," if rmsb is not None else "")
    if over_max:
        return f"{angle} deviates {_fig(worst)} deg from the {what} at t={at:.2f} s (bound {_fig(maxb or 0.0)} deg" \
               f"{note}; {rms_part} over {span})"
    max_part = f"; max {_fig(worst)} deg at t={at:.2f} s" + (f", bound {_fig(maxb)} deg" if maxb is not None else "")
    return f"{angle} deviates {_fig(rms)} deg rms from the {what} over {span} (bound {_fig(rmsb or 0.0)} deg" \
           f"{max_part})"


# --- the files: per step data and the plot ------------------------------------------------------------------------
def write_csv(path: Path, r: PilResult) -> None:
    """Per step: node, reference, truth (deg), the node's filter task (ms), its flags and the filter it ran."""
    flags = [r.valid, r.fallback, r.stale, r.saturated]
    active = r.active
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["step", "t", "roll_node", "pitch_node", "yaw_node", "roll_ref", "pitch_ref", "yaw_ref",
                    "roll_true", "pitch_true", "yaw_true", "filter_ms", "valid", "fallback", "stale", "saturated",
                    "filter"])
        for k in range(len(r.t)):
            vals = [*r.node[k], *r.ref[k], *r.truth[k]]
            answered = math.isfinite(r.node[k, 0])
            w.writerow([k, f"{r.t[k]:.6f}"] + ["" if not math.isfinite(v) else repr(float(v)) for v in vals]
                       + ["" if not math.isfinite(r.filter_ms[k]) else f"{r.filter_ms[k]:.3f}"]
                       + [int(f[k]) if answered else "" for f in flags] + [active[k]])


def plot(path: Path, r: PilResult, title: str, angle: str = "roll", against: str = "ref",
         mark_t: float | None = None) -> None:
    """Above: ``angle`` of the node, the reference and the truth overlaid; below: node minus ``against`` ("ref"
    or "truth") of each angle (thesis Figures 4.7, 4.12); a line at ``mark_t`` (the worst step). ImportError
    without matplotlib. No pyplot: the user's backend and figures stay as they are."""
    from matplotlib.figure import Figure

    i = ANGLES.index(angle)
    fig = Figure(figsize=(10, 6.5))
    top, bottom = fig.subplots(2, 1, sharex=True)
    top.plot(r.t, r.ref[:, i], lw=1.6, label="model (reference, float64)")
    top.plot(r.t, r.node[:, i], lw=0.9, ls="--", label="node (PIL, float32 state frames)")
    if np.isfinite(r.truth[:, i]).any():
        top.plot(r.t, r.truth[:, i], lw=0.7, color="0.5", alpha=0.7, label="truth")
    top.set_ylabel(f"{angle} (deg)")
    top.set_title(title)
    other = r.ref if against == "ref" else r.truth
    d = r._diff(r.node, other)
    for k, name in enumerate(ANGLES):
        bottom.plot(r.t, d[:, k], lw=0.8, label=name)
    bottom.set_ylabel(f"node - {'model' if against == 'ref' else 'truth'} (deg)")
    bottom.set_xlabel("t (s)")
    for ax in (top, bottom):
        if mark_t is not None:
            ax.axvline(mark_t, color="red", lw=0.8, alpha=0.6)
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
