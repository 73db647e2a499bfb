"""The truth a scenario gives at each instant, for any duration.

A generated scenario never leaves physics: past its nominal ``duration`` it goes on (a generator that keeps
riding, a rig that repeats its sweeps, a chamber that cycles), so that its truth stays kinematically consistent
(the attitude integrates from the body rates, the velocity from the specific force and gravity) at every instant
and across every join. Only a recording (telemetry) ends.
"""
from __future__ import annotations

import bisect
import math
from abc import ABC, abstractmethod
from collections import OrderedDict
from collections.abc import Callable

import numpy as np

from vimu.firmware_sim.samples import Readings, Truth

_TWO_PI = 2.0 * math.pi


class Scenario(ABC):
    """A motion source. ``sample(t)`` is the truth at time ``t`` (s since the start), fed to the sensor models.

    A recorded scenario (telemetry) already holds the sensor readings: ``recorded`` is True and ``readings(t)``
    gives them; its ``sample(t)`` gives what truth the recording has (NaN where it has none).
    """

    name: str = "?"
    #: the nominal length in seconds (one lap, one sweep sequence: what ``vimu simulate`` runs by default); a
    #: generated scenario goes on past it, physically consistent; None: no natural length (static, sine)
    duration: float | None = None
    #: True for a recording (telemetry): it has readings, not a motion model
    recorded: bool = False
    #: True for a vehicle on wheels (the ride): the ECU reports its wheel speeds (``ECU_WheelSpeed``)
    wheels: bool = False
    #: the highest frequency in the motion, Hz, when it may exceed the loop's Nyquist (None: it does not)
    bandwidth_hz: float | None = None

    def __init__(self, seed: int = 0) -> None:
        self.seed = seed

    @abstractmethod
    def sample(self, t: float) -> Truth: ...

    def sample_mean(self, t0: float, t1: float, k: int) -> Truth:
        """The truth at ``t1`` with the rates and the specific force averaged over ``k`` instants of (t0, t1]:
        what a sensor that samples far faster than the loop and filters before decimating (the BMI160 at its
        1600/3200 Hz output data rate) sees of motion above the loop's Nyquist."""
        last = self.sample(t1)
        if k <= 1:
            return last
        omega = last.omega.copy()
        force = last.specific_force.copy()
        for i in range(1, k):
            tr = self.sample(t1 - (t1 - t0) * i / k)
            omega += tr.omega
            force += tr.specific_force
        return Truth(last.t, last.euler, omega / k, force / k, last.velocity, last.ambient_c)

    def readings(self, t: float) -> Readings:
        raise NotImplementedError(f"scenario {self.name} has no recorded readings")

    @property
    def end(self) -> float | None:
        """When the source has nothing more to give (s), or None when it goes on forever (every generated
        scenario; a looped recording)."""
        return None

    def joins(self, until: float) -> list[float]:
        """The instants in (0, ``until``] where the scenario joins one piece of its motion to the next (a new lap,
        a repeated sweep, the turn of a temperature cycle): where a discontinuity would show if there were one."""
        return []


# --- tabulated truth ------------------------------------------------------------------------------------------
class TruthTable:
    """A trajectory stored on a uniform time grid, sampled by linear interpolation.

    ``table`` is (N, 12): ``[phi, theta, psi, p, q, r, f_x, f_y, f_z, v_n, v_e, v_d]`` at ``t = i * dt``. The
    angles are stored unwrapped (so that interpolation never crosses a +-pi jump); the columns in ``wrap`` are
    wrapped to [-pi, pi) after interpolation. Outside the grid the first or last row holds.
    """

    def __init__(self, dt: float, table: np.ndarray, ambient_c: float = 25.0, wrap: tuple[int, ...] = (2,)) -> None:
        self.dt = float(dt)
        self.table = np.ascontiguousarray(table, dtype=float)
        self.n = len(self.table)
        self._inv_dt = 1.0 / self.dt
        self.ambient_c = float(ambient_c)
        self.wrap = tuple(wrap)
        #: row i + 1 less row i, once for the whole table (the same differences a lookup would take: bit-identical)
        self._step = self.table[1:] - self.table[:-1]

    def row(self, t: float) -> np.ndarray:
        """The interpolated row at ``t`` (a new array)."""
        x = t * self._inv_dt
        tab = self.table
        if x <= 0.0:
            r = tab[0].copy()
        else:
            i = int(x)
            if i >= self.n - 1:
                r = tab[-1].copy()
            else:
                r = tab[i] + (x - i) * self._step[i]
        for k in self.wrap:
            r[k] = (float(r[k]) + math.pi) % _TWO_PI - math.pi
        return r

    def truth(self, t: float) -> Truth:
        r = self.row(t)
        return Truth(t, r[0:3], r[3:6], r[6:9], r[9:12], self.ambient_c)


class ChunkedTruth:
    """An endless trajectory tabulated chunk by chunk, so that a run of hours keeps a few chunks in memory.

    ``build(k)`` returns chunk ``k`` as ``(table, length)``: a :class:`TruthTable` whose time 0 is the chunk's
    start, valid on ``[0, length]``. Chunks are built in order (chunk ``k`` may start from the state where chunk
    ``k - 1`` ended, which ``build`` keeps itself), their start times are remembered for good, and at most ``keep``
    tables are held (the least recently used is dropped, and rebuilt when asked for again: ``build`` must be
    deterministic). Before 0 the first row holds.
    """

    def __init__(self, build: Callable[[int], tuple[TruthTable, float]], keep: int = 3) -> None:
        self._build = build
        self.keep = max(2, int(keep))
        self.starts: list[float] = [0.0]
        self._tables: OrderedDict[int, TruthTable] = OrderedDict()
        self._last: tuple[int, float, float, TruthTable, float] | None = None  # chunk, start, end, table, t0

    def chunk(self, k: int) -> TruthTable:
        """Chunk ``k``'s table (building every chunk before it first)."""
        while len(self.starts) <= k + 1:
            n = len(self.starts) - 1
            table, length = self._build(n)
            self.starts.append(self.starts[-1] + length)
            self._remember(n, table)
        kept = self._tables.get(k)
        if kept is None:
            kept, _ = self._build(k)
            self._remember(k, kept)
        else:
            self._tables.move_to_end(k)
        return kept

    def _remember(self, k: int, table: TruthTable) -> None:
        self._tables[k] = table
        self._tables.move_to_end(k)
        while len(self._tables) > self.keep:
            self._tables.popitem(last=False)

    def locate(self, t: float) -> int:
        """The chunk that holds ``t`` (chunk 0 before the start)."""
        while t >= self.starts[-1]:
            self.chunk(len(self.starts) - 1)
        return max(0, bisect.bisect_right(self.starts, t) - 1)

    def truth(self, t: float) -> Truth:
        last = self._last
        if last is None or not last[1] <= t < last[2]:
            k = self.locate(t)
            table = self.chunk(k)
            last = self._last = (k, self.starts[k], self.starts[k + 1], table, self.starts[k])
            if k == 0:
                last = self._last = (0, -math.inf, self.starts[1], table, 0.0)
        tr = last[3].truth(t - last[4])
        tr.t = t
        return tr

    def joins(self, until: float) -> list[float]:
        self.locate(until)
        return [s for s in self.starts[1:] if s <= until]
