"""The thesis' hardware-in-the-loop rig: the board on a stepper motor that rolls it about its x axis.

The motor has 1.8 deg full steps driven at 1/16 microstepping: ``q = 0.1125 deg`` per microstep. The driver
commands sweeps ``0 -> +A -> -A -> 0`` (``A = 45 deg`` by default, rounded to whole microsteps) with a dwell at
each end point; each move follows a trapezoidal step-rate profile (linear ramp at ``accel_dps2`` up to the sweep's
rate, 20-30 deg/s drawn from the seed unless ``rate_dps`` is given), so the commanded angle ``c(t)`` is C1.

The rotor goes from one microstep to the next with a smooth motion: with ``c / q = k + u`` (``k`` whole, ``u`` in
[0, 1)) the roll is ``phi = q (k + u - ripple / (2 pi) sin(2 pi u))``: it passes through every microstep position
``k q`` exactly and sits on one during the dwells, and its rate ``phi_dot = c_dot (1 - ripple cos(2 pi u))``
pulsates around the commanded rate (``ripple = 0``: continuous motion; ``1``: the rotor stops at every microstep).
The motion is smooth (C1 at the ramp ends, C-infinity in between).

Roll only, about an axis through the IMU, the rig at rest: ``theta = psi = 0``, velocity 0, body rates
``[phi_dot, 0, 0]``, specific force ``R(phi) (-g) = [0, -g sin(phi), -g cos(phi)]`` exactly (no lever arm).

The sequence starts and ends level and at rest in a dwell, so the rig repeats it for ever: the truth at ``t`` is
the sequence's at ``t mod duration`` (the joins fall in the middle of a dwell at 0 deg).
"""
from __future__ import annotations

import bisect
import math

import numpy as np

from firmware_sim.samples import Truth
from firmware_sim.scenarios.base import Scenario
from firmware_sim.units import DEG, G0

FULL_STEP_DEG = 1.8
MICROSTEPS = 16
MICROSTEP_DEG = FULL_STEP_DEG / MICROSTEPS  # 0.1125
_ZERO = np.zeros(3)


class Stepper(Scenario):
    name = "stepper"
    duration: float

    def __init__(self, seed: int = 0, amplitude_deg: float = 45.0, sweeps: int = 3, rate_dps: float | None = None,
                 accel_dps2: float = 200.0, dwell_s: float = 4.0, ripple: float = 0.3,
                 ambient_c: float = 25.0) -> None:
        super().__init__(seed)
        if sweeps < 1 or accel_dps2 <= 0 or dwell_s < 0 or not 0.0 <= ripple <= 1.0:
            raise ValueError("sweeps >= 1, accel_dps2 > 0, dwell_s >= 0 and 0 <= ripple <= 1 are required")
        rng = np.random.default_rng(seed)
        self.q = MICROSTEP_DEG * DEG
        self.amplitude_steps = int(round(amplitude_deg / MICROSTEP_DEG))
        self.amplitude_deg = self.amplitude_steps * MICROSTEP_DEG
        rates = [float(rate_dps)] * sweeps if rate_dps is not None else rng.uniform(20.0, 30.0, sweeps).tolist()
        self.rates_dps = rates
        self.ripple = float(ripple)
        self.ambient_c = float(ambient_c)
        # segments of the commanded angle (microsteps): (t0, c0, v0, acc) with c(t) = c0 + v0 tau + acc tau^2 / 2
        segs: list[tuple[float, float, float, float]] = []
        t, c = 0.0, 0.0
        acc = accel_dps2 / MICROSTEP_DEG  # microsteps / s^2
        self.dwells: list[tuple[float, float, float]] = []  # (start, end, roll deg) of every dwell

        def dwell() -> None:
            nonlocal t
            segs.append((t, c, 0.0, 0.0))
            self.dwells.append((t, t + dwell_s, c * MICROSTEP_DEG))
            t += dwell_s

        def move(target: float, rate: float) -> None:
            nonlocal t, c
            dist = target - c
            d, s = abs(dist), math.copysign(1.0, dist)
            vmax = min(rate, math.sqrt(d * acc))  # triangular profile on short moves
            t_ramp = vmax / acc
            d_ramp = 0.5 * acc * t_ramp * t_ramp
            t_cruise = (d - 2.0 * d_ramp) / vmax
            segs.append((t, c, 0.0, s * acc))
            t, c = t + t_ramp, c + s * d_ramp
            if t_cruise > 1e-12:
                segs.append((t, c, s * vmax, 0.0))
                t, c = t + t_cruise, c + s * vmax * t_cruise
            segs.append((t, c, s * vmax, -s * acc))
            t, c = t + t_ramp, float(target)

        amp = float(self.amplitude_steps)
        for rate in rates:
            r = rate / MICROSTEP_DEG
            dwell()
            move(amp, r)
            dwell()
            move(-amp, r)
            dwell()
            move(0.0, r)
        dwell()
        segs.append((t, c, 0.0, 0.0))
        self._t0 = [s[0] for s in segs]
        self._segs = segs
        self.duration = t
        # the microstep ripple pulsates at the microstep rate (hundreds of Hz): above the loop's Nyquist
        self.bandwidth_hz = 2.0 * max(self.rates_dps) / MICROSTEP_DEG if self.ripple > 0 else None

    def command(self, t: float) -> tuple[float, float]:
        """The commanded angle and rate in microsteps and microsteps/s."""
        i = max(0, bisect.bisect_right(self._t0, t) - 1)
        t0, c0, v0, a = self._segs[i]
        if i == len(self._segs) - 1:
            return c0, 0.0
        tau = t - t0
        return c0 + v0 * tau + 0.5 * a * tau * tau, v0 + a * tau

    def joins(self, until: float) -> list[float]:
        return [k * self.duration for k in range(1, int(until / self.duration) + 1)]

    def sample(self, t: float) -> Truth:
        c, cdot = self.command(t % self.duration if t > self.duration else t)
        k = math.floor(c + 1e-9)
        u = max(0.0, c - k)
        w = 2.0 * math.pi * u
        ripple = self.ripple
        phi = self.q * (k + u - ripple / (2.0 * math.pi) * math.sin(w))
        p = self.q * cdot * (1.0 - ripple * math.cos(w))
        sf, cf = math.sin(phi), math.cos(phi)
        return Truth(t, np.array([phi, 0.0, 0.0]), np.array([p, 0.0, 0.0]), np.array([0.0, -G0 * sf, -G0 * cf]),
                     _ZERO, self.ambient_c)
