"""Where time comes from: the only two clocks the firmware knows.

Both count integer nanoseconds. ``RealClock`` follows ``time.perf_counter_ns`` and sleeps to absolute deadlines
(sleeping to a margin before the deadline, then spinning, for low jitter). ``VirtualClock`` only moves
when the scheduler sleeps or a task consumes emulated execution time: deterministic and as fast as the host allows.
"""
from __future__ import annotations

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


class RealClock(Clock):
    """``time.perf_counter_ns`` with absolute deadlines.

    ``sleep_until_ns`` sleeps until ``spin_ns`` before the deadline, then spins. With ``spin_ns=None`` (auto) the
    margin follows the host: the 99th percentile of the last 512 overshoots of ``time.sleep`` (each clipped at 1 ms:
    a stall of the host is not an overshoot spinning could absorb) plus 50 us, between 50 us and 2 ms, updated
    every 64 sleeps (a virtualised host can overshoot by 250 us or more).
    ``spin_ns=0`` only sleeps.
    """

    AUTO_MIN_NS = 50_000
    AUTO_MAX_NS = 2_000_000
    AUTO_GUARD_NS = 50_000
    AUTO_QUANTILE = 0.99
    AUTO_CLIP_NS = 1_000_000
    AUTO_EVERY = 64

    def __init__(self, spin_ns: int | None = None) -> None:
        self.auto = spin_ns is None
        self.spin_ns = 300_000 if spin_ns is None else max(0, int(spin_ns))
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
