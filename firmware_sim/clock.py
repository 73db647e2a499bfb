"""Where time comes from: the only two clocks the firmware knows.

Both count integer nanoseconds. ``RealClock`` follows ``time.perf_counter_ns`` and sleeps to absolute deadlines
(with the thread's timer slack shrunk, so that the sleep itself wakes close to the deadline; a small margin before
it is spun). ``VirtualClock`` only moves when the scheduler sleeps or a task consumes emulated execution time:
deterministic and as fast as the host allows.
"""
from __future__ import annotations

import sys
import threading
import time
from collections import deque
from abc import ABC, abstractmethod


class Clock(ABC):
    """``now_ns`` reads the time, ``sleep_until_ns`` waits for an absolute deadline, ``consume_ns`` emulates work,
    ``work_ns`` counts the firmware's own execution time (what a cycle costs the board, without the host's stalls)."""

    @abstractmethod
    def now_ns(self) -> int: ...

    @abstractmethod
    def sleep_until_ns(self, deadline_ns: int) -> None: ...

    @abstractmethod
    def consume_ns(self, duration_ns: int) -> None:
        """Let ``duration_ns`` of emulated execution time pass (a slower CPU than the host)."""

    def work_ns(self) -> int:
        """A counter of execution time (ns) whose differences are what the firmware's code took to run: on the
        real clock the thread's CPU time plus the emulated time consumed, on the virtual clock the time itself
        (less the stalls)."""
        return self.now_ns()

    @abstractmethod
    def stall_ns(self, duration_ns: int) -> None:
        """Let ``duration_ns`` pass that the firmware does not run: the host stalls (the clock-stall fault). Unlike
        ``consume_ns`` it is not the firmware's work: a cycle it makes overrun is a host stall."""

    def now(self) -> float:
        return self.now_ns() * 1e-9

    @property
    def is_virtual(self) -> bool:
        return False


#: the most a wait's overshoot is carried into the next emulated wait (a longer host stall stays the host's)
CONSUME_CARRY_MAX_NS = 20_000_000
#: Linux's prctl option and the timer slack (ns) a sleeping thread of the node gets (the default is 50 us)
PR_SET_TIMERSLACK = 29
TIMER_SLACK_NS = 1


def shrink_timer_slack(slack_ns: int = TIMER_SLACK_NS) -> bool:
    """Set the calling thread's timer slack (Linux ``prctl(PR_SET_TIMERSLACK)``): the kernel may delay a sleep's
    wake-up by up to the slack (50 us by default) to group timers; with 1 ns the sleep wakes at its deadline, as
    closely as the scheduler can, and needs no spin to be precise. False where there is no such call."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        import ctypes

        return int(ctypes.CDLL(None, use_errno=True).prctl(PR_SET_TIMERSLACK, int(slack_ns), 0, 0, 0)) == 0
    except (OSError, AttributeError):
        return False


def freeze_heap() -> int:
    """Move everything built so far out of Python's cyclic garbage collector (``gc.freeze``): a program calls it
    once, after its start-up and before its real-time loop. The start-up leaves ~120,000 tracked objects (numpy,
    cantools' DBC, python-can); a full collection scanned them all, 45 ms on this host and over half a second on
    the vcan VM's emulated CPU, a stall the 10 ms cycle cannot absorb. The loop's own garbage is still collected.
    A library user's process (tests building many nodes) does not call it: frozen objects are never freed. The
    number of objects frozen."""
    import gc

    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


class RealClock(Clock):
    """``time.perf_counter_ns`` with absolute deadlines.

    ``sleep_until_ns`` sleeps until ``spin_ns`` before the deadline, then spins; the sleeping thread's timer slack
    is shrunk to 1 ns first (:func:`shrink_timer_slack`), so that the sleep alone wakes within the scheduler's
    latency of its deadline. With ``spin_ns=None`` (auto) the margin follows the host within a CPU budget: the
    median of the last 512 overshoots of ``time.sleep`` (each clipped at 1 ms), at most 50 us (0.5 % of a 10 ms
    cycle), updated every 64 sleeps: the sleep's typical overshoot is taken out of the lateness, and a host whose
    sleeps overshoot more costs no more CPU (a spin of a ms in every cycle cost 10 % of a core, and nodes sharing a
    core starved each other). ``spin_ns=0`` only sleeps.
    """

    AUTO_MIN_NS = 0
    AUTO_MAX_NS = 50_000
    AUTO_GUARD_NS = 0
    AUTO_QUANTILE = 0.5
    AUTO_CLIP_NS = 1_000_000
    AUTO_EVERY = 64

    def __init__(self, spin_ns: int | None = None) -> None:
        self.auto = spin_ns is None
        self.spin_ns = self.AUTO_MAX_NS if spin_ns is None else max(0, int(spin_ns))
        #: the thread whose timer slack was shrunk (the one that sleeps)
        self._slack_thread: int | None = None
        self._overshoots: deque[int] = deque(maxlen=512)
        self._sleeps = 0
        self._consumed_ns = 0
        #: how far the last emulated wait overshot (the next one is shorter by as much)
        self._carry_ns = 0

    def now_ns(self) -> int:
        return time.perf_counter_ns()

    def work_ns(self) -> int:
        """The calling thread's CPU time (the host's preemptions do not count) plus the emulated execution time
        consumed so far (``consume_ns``)."""
        return time.thread_time_ns() + self._consumed_ns

    def sleep_until_ns(self, deadline_ns: int) -> None:
        if self._slack_thread != threading.get_ident():
            self._slack_thread = threading.get_ident()
            shrink_timer_slack()
        if self.auto and self._sleeps % self.AUTO_EVERY == self.AUTO_EVERY - 1 and self._overshoots:
            ranked = sorted(self._overshoots)
            q = ranked[min(len(ranked) - 1, int(self.AUTO_QUANTILE * len(ranked)))]
            self.spin_ns = int(min(self.AUTO_MAX_NS, max(self.AUTO_MIN_NS, q + self.AUTO_GUARD_NS)))
        wake = deadline_ns - self.spin_ns
        remaining = wake - time.perf_counter_ns()
        if remaining > 0:
            time.sleep(remaining * 1e-9)
            self._sleeps += 1
            if self.auto:  # a stall of the host (ms) is no sleep overshoot that spinning could absorb: clip it
                self._overshoots.append(min(time.perf_counter_ns() - wake, self.AUTO_CLIP_NS))
        while time.perf_counter_ns() < deadline_ns:
            pass

    def consume_ns(self, duration_ns: int) -> None:
        """Hold the thread for ``duration_ns`` of emulated work. A wait that overshoots (a sleep that woke late, a
        preemption) makes the next wait shorter by as much, up to :data:`CONSUME_CARRY_MAX_NS`: the tasks of a
        cycle take their emulated time in total, however sloppy the host's sleep is (on a slow VM's timer the
        overshoot of every task's wait would add up otherwise)."""
        if duration_ns <= 0:
            return
        wait = int(duration_ns) - self._carry_ns
        cpu0 = time.thread_time_ns()
        if wait <= 0:
            self._carry_ns = -wait
        else:
            t0 = time.perf_counter_ns()
            self.sleep_until_ns(t0 + wait)
            self._carry_ns = min(CONSUME_CARRY_MAX_NS, max(0, time.perf_counter_ns() - t0 - wait))
        # the emulated time counts as work; the CPU the wait itself spent spinning must not count twice
        self._consumed_ns += int(duration_ns) - (time.thread_time_ns() - cpu0)

    def stall_ns(self, duration_ns: int) -> None:
        """Sleep ``duration_ns`` (wall time, no CPU: the scheduler counts it as the host's)."""
        if duration_ns > 0:
            time.sleep(duration_ns * 1e-9)


class VirtualClock(Clock):
    """Virtual time: ``sleep`` and consumed work advance it at once, so cycles, overruns and stalls run as fast as
    the host computes, deterministically."""
    def __init__(self, start_ns: int = 0) -> None:
        self._t = int(start_ns)
        self._stalled_ns = 0

    def now_ns(self) -> int:
        return self._t

    def sleep_until_ns(self, deadline_ns: int) -> None:
        if deadline_ns > self._t:
            self._t = int(deadline_ns)

    def consume_ns(self, duration_ns: int) -> None:
        if duration_ns > 0:
            self._t += int(duration_ns)

    def advance_ns(self, duration_ns: int) -> None:
        self.consume_ns(duration_ns)

    def stall_ns(self, duration_ns: int) -> None:
        if duration_ns > 0:
            self._t += int(duration_ns)
            self._stalled_ns += int(duration_ns)

    def work_ns(self) -> int:
        return self._t - self._stalled_ns

    @property
    def is_virtual(self) -> bool:
        return True
