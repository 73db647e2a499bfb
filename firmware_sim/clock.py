"""Where time comes from: the only two clocks the firmware knows.

Both count integer nanoseconds. ``RealClock`` follows ``time.perf_counter_ns`` and sleeps to absolute deadlines
(optionally sleeping to ``spin_ns`` before the deadline, then spinning, for low jitter). ``VirtualClock`` only moves
when the scheduler sleeps or a task consumes emulated execution time: deterministic and as fast as the host allows.
"""
from __future__ import annotations

import time
from abc import ABC, abstractmethod


class Clock(ABC):
    """``now_ns`` reads the time, ``sleep_until_ns`` waits for an absolute deadline, ``consume_ns`` emulates work."""

    @abstractmethod
    def now_ns(self) -> int: ...

    @abstractmethod
    def sleep_until_ns(self, deadline_ns: int) -> None: ...

    @abstractmethod
    def consume_ns(self, duration_ns: int) -> None:
        """Let ``duration_ns`` of emulated execution time pass (a slower CPU than the host)."""

    def now(self) -> float:
        return self.now_ns() * 1e-9

    @property
    def is_virtual(self) -> bool:
        return False


class RealClock(Clock):
    def __init__(self, spin_ns: int = 300_000) -> None:
        self.spin_ns = max(0, int(spin_ns))

    def now_ns(self) -> int:
        return time.perf_counter_ns()

    def sleep_until_ns(self, deadline_ns: int) -> None:
        remaining = deadline_ns - time.perf_counter_ns()
        coarse = remaining - self.spin_ns
        if coarse > 0:
            time.sleep(coarse * 1e-9)
        while time.perf_counter_ns() < deadline_ns:
            pass

    def consume_ns(self, duration_ns: int) -> None:
        if duration_ns > 0:
            self.sleep_until_ns(time.perf_counter_ns() + int(duration_ns))


class VirtualClock(Clock):
    def __init__(self, start_ns: int = 0) -> None:
        self._t = int(start_ns)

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

    @property
    def is_virtual(self) -> bool:
        return True
