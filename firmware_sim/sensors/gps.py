"""A motorsport GPS receiver: NED velocity at 10 Hz (thesis 3.3), on the board's model of the bus.

A fix arrives every ``1 / rate_hz`` seconds of scenario time with white noise ``vel_sigma`` per axis, or is lost
with probability ``dropout``. With ``lean_degraded`` the antenna's sky view at high lean is modelled as the thesis
saw it: above ``lean_limit_deg`` of roll the noise is multiplied by ``lean_noise_factor`` and fixes drop out with
probability ``lean_dropout``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vimu.firmware_sim.samples import Truth
from vimu.firmware_sim.units import DEG


@dataclass
class Gps:
    """A GPS receiver's velocity fix at ``rate_hz`` (NED, m/s) with its noise, dropouts and the loss of accuracy at
    large lean."""
    rng: np.random.Generator
    rate_hz: float = 10.0
    vel_sigma: float = 0.1
    dropout: float = 0.0
    lean_degraded: bool = False
    lean_limit_deg: float = 40.0
    lean_noise_factor: float = 10.0
    lean_dropout: float = 0.3
    #: (start, end) windows of scenario time without any fix (a tunnel, a lost antenna)
    outages: tuple[tuple[float, float], ...] = ()

    def __post_init__(self) -> None:
        self._next_fix: float | None = None
        self.fixes = 0
        self.lost = 0

    def read(self, truth: Truth) -> np.ndarray | None:
        """The NED velocity of a fix that arrives at ``truth.t``, else None."""
        period = 1.0 / self.rate_hz
        if self._next_fix is None:
            self._next_fix = truth.t
        if truth.t + 1e-9 < self._next_fix:
            return None
        self._next_fix += period * max(1, math.floor((truth.t - self._next_fix) / period + 1e-9) + 1)
        sigma, p_lost = self.vel_sigma, self.dropout
        if self.lean_degraded and abs(truth.euler[0]) > self.lean_limit_deg * DEG:
            sigma *= self.lean_noise_factor
            p_lost = max(p_lost, self.lean_dropout)
        u = self.rng.random()
        noise = self.rng.standard_normal(3)
        if (p_lost and u < p_lost) or any(a <= truth.t < b for a, b in self.outages):
            self.lost += 1
            return None
        self.fixes += 1
        return np.asarray(truth.velocity, dtype=float) + noise * sigma


def gps_stream(seed: int) -> np.random.Generator:
    """The GPS receiver's own noise stream of a board seeded ``seed``: the second child of the seed's sequence (the
    first is the wheel-speed sensor's). A GPS node on the bus (``vimu gps --seed N``) draws the same fixes as the
    board's own GPS model would."""
    return np.random.default_rng(seed).spawn(2)[1]


class BusGps:
    """The GPS receiver's fixes from the bus (``GPS_Velocity``, sent by ``vimu gps`` or a real receiver's gateway):
    what the board reads instead of its own GPS model in HIL mode (``vimu run --hil``). ``read`` gives each fix
    once, in the first cycle after it came; a frame without a fix (GpsFix 0) is counted and gives nothing."""

    def __init__(self) -> None:
        self._fix: np.ndarray | None = None
        self.frames = 0
        self.fixes = 0
        self.no_fix = 0
        #: frames the counter says were lost on the bus
        self.lost = 0
        self.degraded = 0
        self._counter: int | None = None

    def accept(self, vn: float, ve: float, vd: float, fix: int, counter: int) -> None:
        self.frames += 1
        if self._counter is not None:
            self.lost += (counter - self._counter - 1) % 256
        self._counter = counter
        if fix == 0:
            self.no_fix += 1
            return
        if fix == 2:
            self.degraded += 1
        self.fixes += 1
        self._fix = np.array([vn, ve, vd], dtype=float)

    def read(self, truth: Truth) -> np.ndarray | None:
        fix, self._fix = self._fix, None
        return fix
