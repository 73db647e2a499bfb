"""Soak: the node for an hour of real time on python-can's virtual bus, and for 24 hours of virtual time.

    python bench/soak.py --real [HOURS]      [--scenario ride] [--json]   (default 1 h of wall-clock time)
    python bench/soak.py --virtual [HOURS]   [--scenario ride] [--json]   (default 24 h of virtual time)

1. ``--real``: the node on ``RealClock`` in one thread, on an in-process ``virtual`` bus (never udp_multicast); a
   second thread is the client on its own bus instance of the same channel. The client decodes every frame through
   the DBC (``Frames``), tracks each ID's period against the DBC's cycle time, checks the rolling counters
   (IMU_Angles AngleCounter, IMU_Mag MagCounter, IMU_MagRaw MagRawCounter: 8 bits; IMU_Status FrameCounter: 6
   bits) for a gap, a repeat and their wraps, and checks every status frame (the active filter, the mode, the error
   flags, the ConfigCrc). Through ``vimu.hil.client.ConfigClient`` it reads parameters and identifies the node every
   ``--get-every`` s, and every ``--lock-every`` s unlocks, waits past the lock timeout
   (``protocol.LOCK_TIMEOUT_S``, 30 s) and checks that the node locked itself again: the status frames'
   ConfigUnlocked goes 1 -> 0 ``LOCK_TIMEOUT_S`` after the unlock (within one status period), and a write is
   refused with ``Locked``. The last lock check ends shortly before the end of the run.
2. ``--virtual``: the same node (the ride: an endless chain of laps, each drawn from the seed and its number) in
   virtual time, frames to a sink that feeds the same checker; the same client (``ConfigClient`` over an adapter
   whose ``recv`` runs the node's cycles) on the same schedule in virtual time.

Both modes: the node's timer grid from its scheduler (every cycle: the start-to-start period, the tick it served,
that every tick lies on ``T0 + n P``; the mean period against the nominal, p50/p99 of the period and of the
lateness), the filter's float state (every ndarray and float of the filter and the filters it holds, the angles)
checked finite every ``--finite-every`` cycles, its EKF resets (a non-finite state the EKF caught) counted, and the
process's RSS (``/proc/self/status`` VmRSS) sampled every ``--rss-every`` s of the run's own time (wall clock, or
virtual); its growth is the least-squares slope over the samples after the warm-up (the first 10 % of the run,
at least 5 min, at most half), in MB per hour of that time. Every loop is bounded in count and in time.

Targets: RSS growth < 1 MB/h after warm-up; mean period within 1 us of 10 ms, every tick on the grid; the counters
without a gap or a repeat, wrapping; the state finite; the lock timeout 30 s (within a status period) at every
check and the last; every status frame right. Figures are printed (``--json``: one JSON object on stdout), never
asserted here; ``tests/test_soak.py`` runs a 10 min virtual slice and a short real-time one through this code.
"""
from __future__ import annotations

import argparse
import json
import math
import resource
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import can
import numpy as np
from cantools.database.errors import DecodeError

from vimu.firmware_sim import protocol, scenarios
from vimu.firmware_sim.clock import RealClock, VirtualClock
from vimu.firmware_sim.errors import NackError, ProtocolError
from vimu.firmware_sim.filters.base import Filter
from vimu.firmware_sim.frames import CONFIG_ID, Frames
from vimu.firmware_sim.node import Node
from vimu.firmware_sim.scheduler import Scheduler
from vimu.hil.client import ConfigClient

#: frame -> its rolling counter signal (the DBC gives the width: 8 bits, FrameCounter 6)
COUNTERS = {"IMU_Angles": "AngleCounter", "IMU_Mag": "MagCounter", "IMU_MagRaw": "MagRawCounter",
            "IMU_Status": "FrameCounter"}
#: private attributes of a filter that are its state (the compiled AHRS's quaternion and biases)
PRIVATE_STATE = ("_st",)
STATUS_FLAGS = ("ErrSendFailed", "ErrStoreCorrupt", "ErrStoreWrite")
#: the lock timeout measured from the status frames (10 Hz) is right within this (s)
LOCK_TOLERANCE_S = 0.15
#: how long after the lock timeout the client checks (s)
LOCK_SETTLE_S = 1.0
RSS_GOAL_MB_H = 1.0
DRIFT_GOAL_NS = 1000
REAL_CHANNEL = "vimu-soak"


# --- memory -------------------------------------------------------------------------------------------------------
def rss_kb() -> int:
    """The process's resident set (kB): VmRSS, else the peak from getrusage."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)


def warmup_s(duration_s: float) -> float:
    """The first 10 % of the run, at least 5 min, at most half the run."""
    return min(max(0.1 * duration_s, 300.0), 0.5 * duration_s)


class RssTrack:
    """VmRSS samples against the run's own time (s); growth after the warm-up."""

    def __init__(self, duration_s: float, every_s: float) -> None:
        self.warm_s = warmup_s(duration_s)
        self.every_s = float(every_s)
        n = int(duration_s / self.every_s) + 16
        self.t = np.full(n, np.nan)  # touched now: the samples themselves must not grow the RSS
        self.kb = np.full(n, np.nan)
        self.n = 0
        self.next_s = 0.0

    def maybe(self, t_s: float) -> None:
        if t_s >= self.next_s and self.n < len(self.t):
            self.t[self.n], self.kb[self.n] = t_s, rss_kb()
            self.n += 1
            self.next_s = t_s + self.every_s

    def figures(self) -> dict[str, Any]:
        t, kb = self.t[:self.n], self.kb[:self.n]
        out: dict[str, Any] = {"rss_samples": int(self.n), "rss_warmup_s": self.warm_s,
                               "rss_start_mb": float(kb[0] / 1024) if self.n else math.nan,
                               "rss_end_mb": float(kb[-1] / 1024) if self.n else math.nan}
        after = t >= self.warm_s
        if after.sum() >= 3 and np.ptp(t[after]) > 0:
            th, mb = t[after] / 3600.0, kb[after] / 1024.0
            out["rss_warm_mb"] = float(mb[0])
            out["rss_growth_mb_per_h"] = float(np.polyfit(th, mb, 1)[0])
            out["rss_delta_after_warmup_mb"] = float(mb[-1] - mb[0])
            out["rss_max_after_warmup_mb"] = float(mb.max())
        else:
            out["rss_growth_mb_per_h"] = math.nan
        return out


# --- timing -------------------------------------------------------------------------------------------------------
class Histogram:
    """Counts of non-negative ns values in 1 us bins (the last bin holds everything beyond), allocated up front."""

    def __init__(self, max_us: int = 100_000) -> None:
        self.bins = np.full(max_us + 1, 0, dtype=np.int64)
        self.n = 0
        self.max_ns = 0

    def add(self, ns: int) -> None:
        i = ns // 1000
        self.bins[0 if i < 0 else (i if i < len(self.bins) else len(self.bins) - 1)] += 1
        self.n += 1
        if ns > self.max_ns:
            self.max_ns = ns

    def quantile_us(self, q: float) -> float:
        """The bin (its lower edge, us) where the share ``q`` of the values is reached."""
        if not self.n:
            return math.nan
        i = int(np.searchsorted(np.cumsum(self.bins), q * self.n, side="left"))
        return float(i)


class NodeWatch:
    """The node's scheduler hook: the timer grid every cycle, the filter's float state every ``finite_every``."""

    def __init__(self, node: Node, finite_every: int = 100) -> None:
        self.node = node
        self.period_ns = node.scheduler.period_ns
        self.finite_every = max(1, int(finite_every))
        self.cycles = 0
        self.first_start = self.last_start = 0
        self.first_tick = self.last_tick = 0
        self.off_grid = 0
        self.periods = Histogram()
        self.lateness = Histogram()
        self.finite_checks = 0
        self.nonfinite = 0
        self.first_nonfinite: str | None = None
        self._chained = node.scheduler.on_cycle
        node.scheduler.on_cycle = self

    def __call__(self, s: Scheduler) -> None:
        start = s.cycle_start_ns
        late = s.stats.last_lateness_ns
        tick = start - late
        if self.cycles == 0:
            self.first_start, self.first_tick = start, tick
        else:
            self.periods.add(start - self.last_start)
            if (tick - self.first_tick) % self.period_ns:
                self.off_grid += 1
        self.lateness.add(late)
        self.last_start, self.last_tick = start, tick
        self.cycles += 1
        if self.cycles % self.finite_every == 0:
            self.check_finite()
        if self._chained is not None:
            self._chained(s)

    def check_finite(self) -> None:
        self.finite_checks += 1
        bad = nonfinite_state(self.node)
        if bad:
            self.nonfinite += 1
            if self.first_nonfinite is None:
                self.first_nonfinite = f"cycle {self.cycles}: {', '.join(bad[:5])}"

    def figures(self) -> dict[str, Any]:
        p = self.period_ns
        n = self.cycles
        span = self.last_start - self.first_start
        ticks = (self.last_tick - self.first_tick) // p
        mean = span / (n - 1) if n > 1 else math.nan
        out: dict[str, Any] = {
            "cycles": n, "nominal_period_us": p / 1e3, "mean_period_us": mean / 1e3,
            "mean_period_error_us": (mean - p) / 1e3, "per_tick_period_us": span / ticks / 1e3 if ticks else math.nan,
            "dropped_ticks": int(ticks - (n - 1)), "off_grid_ticks": self.off_grid,
            "cycle_p50_us": self.periods.quantile_us(0.5), "cycle_p99_us": self.periods.quantile_us(0.99),
            "cycle_max_us": self.periods.max_ns / 1e3,
            "late_p50_us": self.lateness.quantile_us(0.5), "late_p99_us": self.lateness.quantile_us(0.99),
            "late_max_us": self.lateness.max_ns / 1e3,
            "finite_checks": self.finite_checks, "nonfinite_checks": self.nonfinite,
            "first_nonfinite": self.first_nonfinite,
        }
        st = self.node.scheduler.stats
        out.update(overruns=st.overruns, host_stalls=st.host_stalls, filter_resets=filter_resets(self.node.filter))
        return out


def _filters_of(f: Any) -> list[Any]:
    """``f`` and the filters it holds (a supervisor's EKF and backup), breadth first, bounded."""
    out: list[Any] = []
    todo: deque[Any] = deque([f])
    while todo and len(out) < 16:
        o = todo.popleft()
        if o is None or any(o is x for x in out):
            continue
        out.append(o)
        todo.extend(v for v in vars(o).values() if isinstance(v, Filter))
    return out


def nonfinite_state(node: Node) -> list[str]:
    """The names of the float state that is not finite: the filters' public ndarrays and floats (the EKF's x and P
    among them; the private ones are work buffers, some with inf or NaN as a sentinel, but for the compiled AHRS's
    state ``_st``), the output angles."""
    bad = []
    for o in _filters_of(node.filter):
        for k, v in vars(o).items():
            if k.startswith("_") and k not in PRIVATE_STATE:
                continue
            if isinstance(v, np.ndarray) and v.dtype.kind in "fc" and not np.isfinite(v).all():
                bad.append(f"{type(o).__name__}.{k}")
            elif isinstance(v, float) and not math.isfinite(v):
                bad.append(f"{type(o).__name__}.{k}")
    a = node.attitude
    if not all(math.isfinite(x) for x in (a.roll, a.pitch, a.yaw)):
        bad.append("attitude")
    return bad


def filter_resets(f: Any) -> int:
    """The resets (a non-finite state caught and the filter started again) of the filters ``f`` holds."""
    return sum(int(getattr(o, "resets", 0)) for o in _filters_of(f))


# --- the client's view of the bus -----------------------------------------------------------------------------------
class IdTrack:
    def __init__(self, name: str, cycle_ms: int | None, counter: str | None, modulus: int) -> None:
        self.name = name
        self.cycle_ms = cycle_ms
        self.counter = counter
        self.modulus = modulus
        self.count = 0
        self.first_t = self.last_t = math.nan
        self.max_gap_s = 0.0
        self.first_counter: int | None = None
        self.last_counter: int | None = None
        self.gaps = self.repeats = self.lost = self.wraps = 0

    def figures(self) -> dict[str, Any]:
        mean = (self.last_t - self.first_t) / (self.count - 1) if self.count > 1 else math.nan
        out: dict[str, Any] = {"count": self.count, "mean_period_ms": mean * 1e3, "max_gap_ms": self.max_gap_s * 1e3}
        if self.cycle_ms:
            out["mean_period_error_us"] = (mean * 1e3 - self.cycle_ms) * 1e3
        if self.counter:
            out.update(counter=self.counter, modulus=self.modulus, first_counter=self.first_counter,
                       last_counter=self.last_counter, counter_gaps=self.gaps, counter_repeats=self.repeats,
                       counter_lost=self.lost, counter_wraps=self.wraps)
        return out


class Monitor:
    """Every frame the client sees, decoded through the DBC: periods per ID, rolling counters, status checks."""

    def __init__(self, expect_filter: int, expect_mode: int = 0) -> None:
        self.frames = Frames()
        self.expect_filter = expect_filter
        self.expect_mode = expect_mode
        self.ids: dict[int, IdTrack] = {}
        self.decode_errors = self.unknown = self.config_frames = 0
        self.status_frames = self.status_bad = 0
        self.first_status_problem: str | None = None
        self.last_status: dict[str, Any] | None = None
        self.last_status_ok = False
        self.crc: int | None = None
        self.crc_changes = 0
        self.unlocked: int | None = None
        self.rises = self.falls = 0
        self.rise_t = self.fall_t = math.nan
        self.angles_nonfinite = 0
        self.angle_periods = Histogram()
        self.cycle_time_last = Histogram()

    def _track(self, fid: int, name: str) -> IdTrack:
        msg = self.frames.message(name)
        counter = COUNTERS.get(name)
        modulus = 1 << msg.get_signal_by_name(counter).length if counter else 0
        tr = self.ids[fid] = IdTrack(name, msg.cycle_time or None, counter, modulus)
        return tr

    def feed(self, msg: can.Message, t: float) -> None:
        fid = msg.arbitration_id
        if fid == CONFIG_ID:
            self.config_frames += 1
            return
        try:
            d = self.frames.decode(msg, decode_choices=False)
        except DecodeError:  # a frame the DBC cannot read
            self.decode_errors += 1
            return
        if d is None:
            self.unknown += 1
            return
        tr = self.ids.get(fid) or self._track(fid, d.name)
        if tr.count:
            gap = t - tr.last_t
            if gap > tr.max_gap_s:
                tr.max_gap_s = gap
            if d.name == "IMU_Angles":
                self.angle_periods.add(int(round(gap * 1e9)))
        else:
            tr.first_t = t
        tr.count += 1
        tr.last_t = t
        sig = d.signals
        if tr.counter:
            v = int(sig[tr.counter])
            last = tr.last_counter
            if last is None:
                tr.first_counter = v
            else:
                expect = (last + 1) % tr.modulus
                if v == last:
                    tr.repeats += 1
                elif v != expect:
                    tr.gaps += 1
                    tr.lost += (v - expect) % tr.modulus
                if v < last:
                    tr.wraps += 1
            tr.last_counter = v
        if d.name == "IMU_Status":
            self._status(sig, t)
        elif d.name == "IMU_StatusTasks":
            crc = int(sig["ConfigCrc"])
            if self.crc is not None and crc != self.crc:
                self.crc_changes += 1
            self.crc = crc
        elif d.name == "IMU_Angles":
            if not all(math.isfinite(float(sig[k])) for k in ("Roll", "Pitch", "Yaw")):
                self.angles_nonfinite += 1

    def _status(self, sig: dict[str, Any], t: float) -> None:
        self.status_frames += 1
        problems = []
        if int(sig["ActiveFilter"]) != self.expect_filter:
            problems.append(f"ActiveFilter {sig['ActiveFilter']} (expected {self.expect_filter})")
        if int(sig["Mode"]) != self.expect_mode:
            problems.append(f"Mode {sig['Mode']}")
        problems += [f"{k} set" for k in STATUS_FLAGS if int(sig[k])]
        if not math.isfinite(float(sig["CycleTimeLast"])):
            problems.append("CycleTimeLast not finite")
        self.cycle_time_last.add(int(round(float(sig["CycleTimeLast"]) * 1e6)))
        if problems:
            self.status_bad += 1
            if self.first_status_problem is None:
                self.first_status_problem = f"t={t:.3f}: {'; '.join(problems)}"
        self.last_status_ok = not problems
        self.last_status = dict(sig)
        u = int(sig["ConfigUnlocked"])
        if self.unlocked is not None and u != self.unlocked:
            if u:
                self.rises += 1
                self.rise_t = t
            else:
                self.falls += 1
                self.fall_t = t
        self.unlocked = u

    def figures(self) -> dict[str, Any]:
        by_name = {tr.name: tr.figures() for tr in self.ids.values()}
        last = self.last_status or {}
        return {"frames": by_name, "decode_errors": self.decode_errors, "unknown_frames": self.unknown,
                "config_frames": self.config_frames, "status_frames": self.status_frames,
                "status_bad": self.status_bad, "first_status_problem": self.first_status_problem,
                "last_status_ok": self.last_status_ok,
                "last_status": {k: (float(v) if isinstance(v, float) else int(v)) for k, v in last.items()},
                "status_cycle_time_p50_ms": self.cycle_time_last.quantile_us(0.5) / 1e3,
                "config_crc": self.crc, "config_crc_changes": self.crc_changes,
                "unlock_rises": self.rises, "unlock_falls": self.falls,
                "angles_nonfinite": self.angles_nonfinite,
                "rx_angle_period_p50_us": self.angle_periods.quantile_us(0.5),
                "rx_angle_period_p99_us": self.angle_periods.quantile_us(0.99)}


class Prober:
    """The client's script: reads and Identify every ``get_every_s``; every ``lock_every_s`` an Unlock, then, past
    the lock timeout, the check that the node locked itself again. ``poll`` does at most one step; the times are
    ``now()``'s (the frames' timebase)."""

    def __init__(self, client: ConfigClient, monitor: Monitor, now: Callable[[], float], end_t: float,
                 get_every_s: float, lock_every_s: float, first_lock_s: float, expect: dict[str, float],
                 tolerance_s: float = LOCK_TOLERANCE_S) -> None:
        self.tolerance_s = tolerance_s
        self.client, self.monitor, self.now, self.end_t = client, monitor, now, end_t
        self.get_every_s, self.lock_every_s, self.first_lock_s = get_every_s, lock_every_s, first_lock_s
        #: the schedule starts with the node's first frame (its first cycle may wait for compiled kernels to load)
        self.started = False
        self.t0 = math.nan
        self.next_get = self.next_lock = math.inf
        self.expect = expect
        self.unlock_t: float | None = None
        self.rises_before = 0
        self.gets = self.get_failures = self.identifies = 0
        self.first_get_failure: str | None = None
        self.lock_checks = self.lock_ok = 0
        self.lock_measured: list[float] = []
        self.lock_last: dict[str, Any] | None = None
        self.first_lock_failure: str | None = None

    @staticmethod
    def timeout_s() -> float:
        return float(protocol.LOCK_TIMEOUT_S)

    def poll(self) -> None:
        t = self.now()
        if not self.started:
            if not self.monitor.ids:
                return
            self.started, self.t0 = True, t
            self.next_get, self.next_lock = t + 0.5, t + self.first_lock_s
        if self.unlock_t is not None and t >= self.unlock_t + self.timeout_s() + LOCK_SETTLE_S:
            self._check_lock()
            return
        if self.unlock_t is None and t >= self.next_lock and t + self.timeout_s() + LOCK_SETTLE_S + 1.0 <= self.end_t:
            self.rises_before = self.monitor.rises
            try:
                self.client.unlock()
            except ProtocolError as exc:
                self._lock_failed(f"{t - self.t0:.1f} s in: unlock: {exc}")
                self.next_lock = t + self.lock_every_s
                return
            self.unlock_t = self.now()
            return
        if t >= self.next_get and t + 2.0 <= self.end_t:  # no request as the node stops
            self.next_get = max(self.next_get + self.get_every_s, t)
            self._gets()

    def _gets(self) -> None:
        try:
            for name, value in self.expect.items():
                got = self.client.get(name)
                self.gets += 1
                if got != value:
                    raise ValueError(f"{name} = {got}, expected {value}")
            self.client.identify()
            self.identifies += 1
        except (ProtocolError, ValueError) as exc:
            self.get_failures += 1
            if self.first_get_failure is None:
                self.first_get_failure = f"{self.now() - self.t0:.1f} s in: {exc}"

    def _lock_failed(self, why: str) -> None:
        self.lock_checks += 1
        self.lock_last = {"ok": False, "why": why}
        if self.first_lock_failure is None:
            self.first_lock_failure = why

    def _check_lock(self) -> None:
        assert self.unlock_t is not None
        m, t0, timeout = self.monitor, self.unlock_t, self.timeout_s()
        self.unlock_t = None
        self.next_lock = self.now() + self.lock_every_s
        problems = []
        rose = m.rises == self.rises_before + 1 and m.rise_t >= t0 - 0.2
        fell = rose and m.falls == m.rises and m.fall_t > m.rise_t
        measured = m.fall_t - t0 if fell else math.nan
        if not rose:
            problems.append("ConfigUnlocked did not go to 1 once after the unlock")
        if not fell:
            problems.append("ConfigUnlocked did not go back to 0")
        elif abs(measured - timeout) > self.tolerance_s:
            problems.append(f"locked after {measured:.3f} s, expected {timeout:g} s")
        refused = ""
        try:  # a write without unlocking, of the value it has: refused while locked (harmless if not)
            raw = self.client.get_raw("rate")
            self.client.set_raw("rate", raw, unlock=False)
            problems.append("a write was accepted after the lock timeout")
        except NackError as exc:
            refused = exc.reason
            if exc.reason != "Locked":
                problems.append(f"the write was refused with {exc.reason}, not Locked")
        except ProtocolError as exc:
            problems.append(f"write check: {exc}")
        self.lock_checks += 1
        if math.isfinite(measured):
            self.lock_measured.append(measured)
        self.lock_last = {"ok": not problems, "measured_s": measured, "refused": refused,
                          "problems": problems}
        if problems:
            if self.first_lock_failure is None:
                self.first_lock_failure = f"unlock {t0 - self.t0:.1f} s in: {'; '.join(problems)}"
        else:
            self.lock_ok += 1

    def figures(self) -> dict[str, Any]:
        lm = self.lock_measured
        return {"gets": self.gets, "identifies": self.identifies, "get_failures": self.get_failures,
                "first_get_failure": self.first_get_failure, "lock_timeout_s": self.timeout_s(),
                "lock_checks": self.lock_checks, "lock_ok": self.lock_ok,
                "lock_measured_min_s": min(lm) if lm else math.nan, "lock_measured_max_s": max(lm) if lm else math.nan,
                "lock_last": self.lock_last, "first_lock_failure": self.first_lock_failure,
                "lock_pending": self.unlock_t is not None}


class TeeBus:
    """The client's bus for ConfigClient: every frame it receives also goes to the monitor (at its timestamp)."""

    def __init__(self, bus: can.BusABC, monitor: Monitor) -> None:
        self.bus, self.monitor = bus, monitor

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.bus.send(msg, timeout)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        msg = self.bus.recv(timeout)
        if msg is not None:
            self.monitor.feed(msg, msg.timestamp)
        return msg


class VirtualTimeBus:
    """ConfigClient's bus in virtual time: a request goes to the node's inbox; ``recv`` with a timeout runs the node's
    cycles (at most ``max_cycles``) until an answer on 0x0E5 came out of its sink."""

    def __init__(self, node: Node, max_cycles: int = 100) -> None:
        self.node = node
        self.max_cycles = max_cycles
        self.answers: deque[can.Message] = deque(maxlen=64)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.node.inject(msg)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        for _ in range(self.max_cycles if timeout else 0):
            if self.answers:
                break
            self.node.scheduler.run_cycle()
        return self.answers.popleft() if self.answers else None


# --- the two runs ---------------------------------------------------------------------------------------------------
def _progress(label: str, done: float, total: float, t0: float, extra: str = "") -> None:
    el = time.perf_counter() - t0
    k = int(30 * min(done / total, 1.0)) if total else 30
    eta = el * (total - done) / done if done > 0 else 0.0
    line = f"[{'#' * k}{'.' * (30 - k)}] {label} {done / 3600:6.3f} / {total / 3600:g} h  {el / 60:5.1f} min, " \
           f"eta {eta / 60:5.1f} min  {extra}"
    if sys.stderr.isatty():
        sys.stderr.write("\r" + line)
    else:
        sys.stderr.write(line + "\n")
    sys.stderr.flush()


def _expect(node: Node) -> dict[str, float]:
    return {"rate": float(node.config.value("rate")), "filter": float(node.config.value("filter"))}


def _summary(mode: str, duration_s: float, watch: NodeWatch, monitor: Monitor, prober: Prober, rss: RssTrack,
             node: Node, wall_s: float, extra: dict[str, Any]) -> dict[str, Any]:
    g, m, p = watch.figures(), monitor.figures(), prober.figures()
    res: dict[str, Any] = {"mode": mode, "duration_s": duration_s, "wall_s": wall_s, **extra, **g, **m, **p,
                           **rss.figures(), "node_frames_sent": node.frames_sent, "node_send_errors": node.send_errors}
    frames = m["frames"]
    ang = frames.get("IMU_Angles", {})
    counters_ok = all(f.get("counter_gaps", 0) == 0 and f.get("counter_repeats", 0) == 0 for f in frames.values())
    # the values run first, first + 1, ... modulo M: they wrap (fall) once per M frames after the first's
    wraps_ok = all(f["counter_wraps"] == (f["first_counter"] + f["count"] - 1) // f["modulus"]
                   for f in frames.values() if "counter" in f)
    res["checks"] = {
        "grid": abs(g["mean_period_error_us"]) * 1e3 <= DRIFT_GOAL_NS and g["off_grid_ticks"] == 0,
        "counters": counters_ok and wraps_ok and all(n in frames for n in COUNTERS)
        and ang.get("count") == g["cycles"],
        "finite": g["nonfinite_checks"] == 0 and g["filter_resets"] == 0 and m["angles_nonfinite"] == 0
        and g["finite_checks"] > 0,
        "lock": p["lock_checks"] > 0 and p["lock_ok"] == p["lock_checks"] and bool(p["lock_last"])
        and bool(p["lock_last"]["ok"]) and m["last_status"].get("ConfigUnlocked") == 0,
        "status": m["status_bad"] == 0 and m["last_status_ok"] and m["status_frames"] > 0
        and m["config_crc_changes"] == 0 and m["decode_errors"] == 0 and m["unknown_frames"] == 0,
        "config": p["get_failures"] == 0 and p["gets"] > 0,
        "rss": bool(res["rss_growth_mb_per_h"] < RSS_GOAL_MB_H),
    }
    return res


def run_virtual(hours: float = 24.0, scenario: str = "ride", seed: int = 0, get_every_s: float = 60.0,
                lock_every_s: float = 1800.0, first_lock_s: float = 60.0, rss_every_s: float = 300.0,
                finite_every: int = 100, progress: bool = False,
                lock_tolerance_s: float = LOCK_TOLERANCE_S) -> dict[str, Any]:
    """``hours`` of virtual time; the client's steps and the RSS samples between chunks of one virtual second."""
    duration_s = hours * 3600.0
    clock = VirtualClock()
    vbus: VirtualTimeBus | None = None
    monitor: Monitor | None = None

    def sink(msg: can.Message) -> None:
        assert monitor is not None and vbus is not None
        t = clock.now_ns() * 1e-9
        monitor.feed(msg, t)
        if msg.arbitration_id == CONFIG_ID:
            vbus.answers.append(msg)

    node = Node(clock, scenario=scenarios.make(scenario, seed=seed), seed=seed, sink=sink)
    assert node.filter is not None
    monitor = Monitor(node.filter.code)
    vbus = VirtualTimeBus(node)
    watch = NodeWatch(node, finite_every)
    client = ConfigClient(vbus)  # type: ignore[arg-type]
    end_t = clock.now_ns() * 1e-9 + duration_s
    prober = Prober(client, monitor, lambda: clock.now_ns() * 1e-9, end_t, get_every_s, lock_every_s,
                    first_lock_s, _expect(node), lock_tolerance_s)
    rss = RssTrack(duration_s, rss_every_s)
    period = node.scheduler.period_ns
    chunk = max(1, round(1e9 / period))  # one virtual second
    total = int(round(duration_s * 1e9 / period))  # cycles: one at 0, the last a period before the end
    t_start = clock.now_ns()
    wall0 = time.perf_counter()
    next_progress = wall0
    for _ in range(int(duration_s) + 10):  # bounded: one chunk per virtual second (the client's cycles count too)
        left = total - watch.cycles
        if left <= 0:
            break
        node.run(cycles=min(chunk, left))
        prober.poll()
        rss.maybe((clock.now_ns() - t_start) * 1e-9)
        if progress and time.perf_counter() >= next_progress:
            next_progress = time.perf_counter() + (5.0 if sys.stderr.isatty() else 60.0)
            done = (clock.now_ns() - t_start) * 1e-9
            _progress("virtual", done, duration_s, wall0,
                      f"{watch.cycles / max(time.perf_counter() - wall0, 1e-9):,.0f} cycles/s  "
                      f"RSS {rss_kb() / 1024:.1f} MB")
    if progress:
        sys.stderr.write("\n")
    watch.check_finite()
    rss.next_s = 0.0  # one sample at the end
    rss.maybe((clock.now_ns() - t_start) * 1e-9)
    wall = time.perf_counter() - wall0
    return _summary("virtual", duration_s, watch, monitor, prober, rss, node, wall,
                    {"scenario": scenario, "seed": seed, "cycles_per_s": watch.cycles / max(wall, 1e-9)})


def run_real(hours: float = 1.0, scenario: str = "ride", seed: int = 0, get_every_s: float = 10.0,
             lock_every_s: float = 300.0, first_lock_s: float = 5.0, rss_every_s: float = 30.0,
             finite_every: int = 100, progress: bool = False, channel: str = REAL_CHANNEL,
             lock_tolerance_s: float = LOCK_TOLERANCE_S) -> dict[str, Any]:
    """``hours`` of wall-clock time: the node in one thread, the client in another, on the virtual bus."""
    duration_s = hours * 3600.0
    stop = threading.Event()
    errors: list[str] = []
    with can.Bus(interface="virtual", channel=channel) as node_bus, \
            can.Bus(interface="virtual", channel=channel) as client_bus:
        node = Node(RealClock(), port=node_bus, scenario=scenarios.make(scenario, seed=seed), seed=seed)
        assert node.filter is not None
        monitor = Monitor(node.filter.code)
        watch = NodeWatch(node, finite_every)
        tee = TeeBus(client_bus, monitor)
        client = ConfigClient(tee)  # type: ignore[arg-type]
        t_begin = time.time()
        prober = Prober(client, monitor, time.time, t_begin + duration_s, get_every_s, lock_every_s, first_lock_s,
                        _expect(node), lock_tolerance_s)
        node_done = threading.Event()

        def node_main() -> None:
            try:
                node.run(duration_s=duration_s, should_stop=stop.is_set)
            except BaseException as exc:  # noqa: BLE001 - reported, the run ends
                errors.append(f"node: {exc!r}")
            finally:
                node_done.set()

        def client_main() -> None:
            hard_end = time.monotonic() + duration_s + 60.0
            try:
                for _ in range(int((duration_s + 60.0) * 1000)):  # bounded; each pass waits up to 20 ms
                    if stop.is_set() or time.monotonic() > hard_end:
                        break
                    if node_done.is_set():
                        for _ in range(100_000):  # what the node sent last
                            if tee.recv(0.05) is None:
                                break
                        break
                    if tee.recv(0.02) is not None:
                        for _ in range(1000):  # what else is there, then the client's next step
                            if tee.recv(0.0) is None:
                                break
                    prober.poll()
            except BaseException as exc:  # noqa: BLE001
                errors.append(f"client: {exc!r}")
                stop.set()

        client_thread = threading.Thread(target=client_main, name="soak-client", daemon=True)
        node_thread = threading.Thread(target=node_main, name="soak-node", daemon=True)
        rss = RssTrack(duration_s, rss_every_s)
        wall0 = time.perf_counter()
        client_thread.start()
        node_thread.start()
        next_progress = wall0
        step = min(1.0, rss_every_s)
        for _ in range(int((duration_s + 120.0) / step) + 10):  # bounded in count and time
            if node_done.wait(step):
                break
            el = time.perf_counter() - wall0
            rss.maybe(el)
            if el > duration_s + 120.0:
                errors.append("the node did not stop in time")
                break
            if progress and time.perf_counter() >= next_progress:
                next_progress = time.perf_counter() + (5.0 if sys.stderr.isatty() else 60.0)
                _progress("real", el, duration_s, wall0,
                          f"p50 {watch.periods.quantile_us(0.5):.1f} us  late p99 "
                          f"{watch.lateness.quantile_us(0.99):.0f} us  RSS {rss_kb() / 1024:.1f} MB  "
                          f"lock {prober.lock_ok}/{prober.lock_checks}")
        rss.next_s = 0.0  # one sample at the end
        rss.maybe(time.perf_counter() - wall0)
        stop.set()
        node_thread.join(10.0)
        client_thread.join(10.0)
        if progress:
            sys.stderr.write("\n")
        watch.check_finite()
        wall = time.perf_counter() - wall0
        res = _summary("real", duration_s, watch, monitor, prober, rss, node, wall,
                       {"scenario": scenario, "seed": seed, "channel": channel, "errors": errors,
                        "spin_us": node.clock.spin_ns / 1e3 if isinstance(node.clock, RealClock) else None})
        res["checks"]["no_errors"] = not errors
        return res


# --- report -----------------------------------------------------------------------------------------------------
def _ok(flag: bool) -> str:
    return "ok" if flag else "MISSED"


def report(res: dict[str, Any]) -> None:
    c = res["checks"]
    mode = res["mode"]
    unit = "wall-clock" if mode == "real" else "virtual"
    print(f"soak, {mode}: {res['duration_s'] / 3600:g} h of {unit} time, scenario {res['scenario']}, "
          f"{res['cycles']:,} cycles in {res['wall_s'] / 60:.1f} min of wall-clock time")
    print(f"  RSS: {res['rss_start_mb']:.1f} MB at the start, {res.get('rss_warm_mb', math.nan):.1f} MB after the "
          f"warm-up ({res['rss_warmup_s'] / 60:.0f} min), {res['rss_end_mb']:.1f} MB at the end "
          f"({res['rss_samples']} samples); growth {res['rss_growth_mb_per_h']:+.3f} MB per {unit} hour "
          f"(end - warm-up {res.get('rss_delta_after_warmup_mb', math.nan):+.2f} MB)"
          f"   [target < {RSS_GOAL_MB_H:g} MB/h: {_ok(c['rss'])}]")
    print(f"  timer grid: mean period {res['mean_period_us']:.4f} us (error {res['mean_period_error_us']:+.4f} us), "
          f"{res['per_tick_period_us']:.4f} us per tick, {res['dropped_ticks']} ticks dropped, "
          f"{res['off_grid_ticks']} off the grid   [target |error| <= 1 us, on the grid: {_ok(c['grid'])}]")
    print(f"  cycle (start to start) p50 {res['cycle_p50_us']:.1f} us  p99 {res['cycle_p99_us']:.1f} us  max "
          f"{res['cycle_max_us']:.1f} us; lateness p50 {res['late_p50_us']:.1f} us  p99 {res['late_p99_us']:.1f} us"
          f"  max {res['late_max_us']:.1f} us; overruns {res['overruns']}, host stalls {res['host_stalls']}")
    print(f"  {'frame':<16} {'count':>10} {'period ms':>10} {'err us':>9} {'max gap ms':>10} {'counter':>14} "
          f"{'first':>5} {'last':>5} {'wraps':>7} {'gaps':>5} {'repeats':>7}")
    for name, f in sorted(res["frames"].items()):
        cnt = f.get("counter")
        tail = (f"{cnt + '/' + str(f['modulus']):>14} {f['first_counter']:>5} {f['last_counter']:>5} "
                f"{f['counter_wraps']:>7} {f['counter_gaps']:>5} {f['counter_repeats']:>7}") if cnt else ""
        print(f"  {name:<16} {f['count']:>10,} {f['mean_period_ms']:>10.5f} "
              f"{f.get('mean_period_error_us', 0.0):>+9.3f} "
              f"{f['max_gap_ms']:>10.2f} {tail}")
    print(f"  counters: no gap, no repeat, wrapping, one angle frame per cycle: {_ok(c['counters'])}")
    print(f"  float state: {res['finite_checks']:,} checks, {res['nonfinite_checks']} not finite, filter resets "
          f"{res['filter_resets']}, angle frames not finite {res['angles_nonfinite']}: {_ok(c['finite'])}"
          + (f" ({res['first_nonfinite']})" if res["first_nonfinite"] else ""))
    last = res["lock_last"] or {}
    print(f"  lock timeout {res['lock_timeout_s']:g} s: {res['lock_ok']}/{res['lock_checks']} checks right, measured "
          f"{res['lock_measured_min_s']:.3f}..{res['lock_measured_max_s']:.3f} s; the last "
          f"{last.get('measured_s', math.nan):.3f} s, write then refused: {last.get('refused') or '-'}: "
          f"{_ok(c['lock'])}"
          + (f" ({res['first_lock_failure']})" if res["first_lock_failure"] else ""))
    ls = res["last_status"]
    print(f"  status: {res['status_frames']:,} frames, {res['status_bad']} wrong, the last "
          f"{'right' if res['last_status_ok'] else 'WRONG'} (filter {ls.get('ActiveFilter')}, mode {ls.get('Mode')}, "
          f"unlocked {ls.get('ConfigUnlocked')}, overruns {ls.get('OverrunCount')}, CycleTimeLast p50 "
          f"{res['status_cycle_time_p50_ms']:.3f} ms), ConfigCrc 0x{res['config_crc'] or 0:04X} changed "
          f"{res['config_crc_changes']} times: {_ok(c['status'])}"
          + (f" ({res['first_status_problem']})" if res["first_status_problem"] else ""))
    print(f"  config client: {res['gets']} reads, {res['identifies']} Identify, {res['get_failures']} failures: "
          f"{_ok(c['config'])}" + (f" ({res['first_get_failure']})" if res["first_get_failure"] else ""))
    if mode == "real":
        print(f"  client's view: angle frame period p50 {res['rx_angle_period_p50_us']:.1f} us  p99 "
              f"{res['rx_angle_period_p99_us']:.1f} us; errors: {res['errors'] or 'none'}")
    else:
        print(f"  {res['cycles_per_s']:,.0f} cycles/s")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--real", type=float, nargs="?", const=1.0, metavar="HOURS",
                   help="wall-clock hours on the virtual bus, node and client threads (default 1)")
    g.add_argument("--virtual", type=float, nargs="?", const=24.0, metavar="HOURS",
                   help="hours of virtual time (default 24)")
    ap.add_argument("--scenario", default="ride", choices=scenarios.NAMES)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--get-every", type=float, default=None, help="s between the client's reads (10 real, 60 virtual)")
    ap.add_argument("--lock-every", type=float, default=None,
                    help="s between lock-timeout checks (300 real, 1800 virtual)")
    ap.add_argument("--rss-every", type=float, default=None, help="s between RSS samples (30 real, 300 virtual)")
    ap.add_argument("--finite-every", type=int, default=100, help="cycles between checks of the float state")
    ap.add_argument("--json", action="store_true", help="one JSON object on stdout instead of the table")
    args = ap.parse_args(argv)
    opts = {k: v for k, v in (("get_every_s", args.get_every), ("lock_every_s", args.lock_every),
                              ("rss_every_s", args.rss_every)) if v is not None}
    common = dict(scenario=args.scenario, seed=args.seed, finite_every=args.finite_every, progress=True, **opts)
    if args.real is not None:
        res = run_real(args.real, **common)  # type: ignore[arg-type]
    else:
        res = run_virtual(args.virtual, **common)  # type: ignore[arg-type]
    if args.json:
        print(json.dumps(res, indent=1, default=str))
    else:
        report(res)
    return 0 if all(res["checks"].values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
