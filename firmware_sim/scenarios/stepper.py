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

A **step list** (:func:`read_steps`, ``vimu rig --profile FILE``, ``vimu simulate --scenario stepper --profile
FILE``) replaces the sweeps: rows of ``angle_deg rate_dps dwell_s`` (comma or blank separated, ``#`` comments), each a
move from where the shaft is to ``angle`` at ``rate`` (the same trapezoidal profile) and a dwell; the shaft starts
at 0 deg at rest. A list that ends at 0 deg repeats like the sweeps; one that ends elsewhere holds its last angle.
"""
from __future__ import annotations

import bisect
import math
import os

import numpy as np

from vimu.firmware_sim.samples import Truth
from vimu.firmware_sim.scenarios.base import Scenario
from vimu.firmware_sim.units import DEG, G0

FULL_STEP_DEG = 1.8
MICROSTEPS = 16
MICROSTEP_DEG = FULL_STEP_DEG / MICROSTEPS  # 0.1125
_ZERO = np.zeros(3)


#: the largest shaft rate a step list may ask for (RIG_State carries +-327 deg/s)
MAX_RATE_DPS = 300.0
#: the largest angle (RIG_State carries +-327 deg)
MAX_ANGLE_DEG = 180.0


class StepListError(ValueError):
    """A step list that cannot be run: its file and line say where."""


def read_steps(path: str | os.PathLike[str]) -> list[tuple[float, float, float]]:
    """The rows ``(angle_deg, rate_dps, dwell_s)`` of a step-list file (see the module docstring)."""
    try:
        with open(path, encoding="utf-8") as f:
            lines = f.read().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise StepListError(f"{path}: cannot read the step list: {exc}") from None
    rows: list[tuple[float, float, float]] = []
    for n, line in enumerate(lines, 1):
        text = line.split("#", 1)[0].replace(",", " ").split()
        if not text:
            continue
        try:
            if len(text) != 3:
                raise ValueError(f"3 values (angle_deg rate_dps dwell_s), not {len(text)}")
            angle, rate, dwell = (float(v) for v in text)
            check_step(angle, rate, dwell)
        except ValueError as exc:
            raise StepListError(f"{path}:{n}: {exc}") from None
        rows.append((angle, rate, dwell))
    if not rows:
        raise StepListError(f"{path}: no steps (rows of angle_deg rate_dps dwell_s)")
    return rows


def check_step(angle: float, rate: float, dwell: float) -> None:
    if not all(math.isfinite(v) for v in (angle, rate, dwell)):
        raise ValueError("values must be finite")
    if abs(angle) > MAX_ANGLE_DEG:
        raise ValueError(f"angle {angle:g} deg beyond +-{MAX_ANGLE_DEG:g}")
    if not 0.0 < rate <= MAX_RATE_DPS:
        raise ValueError(f"rate {rate:g} deg/s: 0 < rate <= {MAX_RATE_DPS:g}")
    if dwell < 0.0:
        raise ValueError(f"dwell {dwell:g} s is negative")


class Stepper(Scenario):
    """The HIL rig's roll sweeps ``0 -> +A -> -A -> 0`` in 1/16 microsteps, trapezoidal rate profile, dwells at
    the end points (or the ``steps`` given)."""

    name = "stepper"
    duration: float

    def __init__(self, seed: int = 0, amplitude_deg: float = 45.0, sweeps: int = 3, rate_dps: float | None = None,
                 accel_dps2: float = 200.0, dwell_s: float = 4.0, ripple: float = 0.3,
                 ambient_c: float = 25.0, steps: list[tuple[float, float, float]] | None = None) -> None:
        super().__init__(seed)
        if sweeps < 1 or accel_dps2 <= 0 or dwell_s < 0 or not 0.0 <= ripple <= 1.0:
            raise ValueError("sweeps >= 1, accel_dps2 > 0, dwell_s >= 0 and 0 <= ripple <= 1 are required")
        for row in steps or ():
            check_step(*row)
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
        if steps:  # a step list: from 0 at rest, each row a move and a dwell
            self.steps = list(steps)
            self.rates_dps = [r for _, r, _ in steps]
            for angle, rate, dwell_row in steps:
                target = float(round(angle / MICROSTEP_DEG))
                if target != c:
                    move(target, rate / MICROSTEP_DEG)
                dwell_s = dwell_row
                dwell()
            self.amplitude_deg = max(abs(a) for a, _, _ in steps)
        else:
            self.steps = []
            for rate in rates:
                r = rate / MICROSTEP_DEG
                dwell()
                move(amp, r)
                dwell()
                move(-amp, r)
                dwell()
                move(0.0, r)
            dwell()
        #: the sequence repeats (it ends level at rest) or holds its end
        self.repeats = c == 0.0
        segs.append((t, c, 0.0, 0.0))
        self._t0 = [s[0] for s in segs]
        self._segs = segs
        self.duration = t
        # the microstep ripple pulsates at the microstep rate (hundreds of Hz): above the loop's Nyquist
        self.bandwidth_hz = 2.0 * max(self.rates_dps) / MICROSTEP_DEG if self.ripple > 0 else None

    @classmethod
    def from_file(cls, path: str | os.PathLike[str], seed: int = 0, **kw: float) -> Stepper:
        """A step list from ``path`` (:func:`read_steps`)."""
        return cls(seed=seed, steps=read_steps(path), **kw)  # type: ignore[arg-type]

    def command(self, t: float) -> tuple[float, float]:
        """The commanded angle and rate in microsteps and microsteps/s."""
        i = max(0, bisect.bisect_right(self._t0, t) - 1)
        t0, c0, v0, a = self._segs[i]
        if i == len(self._segs) - 1:
            return c0, 0.0
        tau = t - t0
        return c0 + v0 * tau + 0.5 * a * tau * tau, v0 + a * tau

    def joins(self, until: float) -> list[float]:
        if not self.repeats:
            return []
        return [k * self.duration for k in range(1, int(until / self.duration) + 1)]

    def angle_rate(self, t: float) -> tuple[float, float]:
        """The shaft's roll (rad) and rate (rad/s) at ``t`` (the ripple included)."""
        if t > self.duration:
            t = t % self.duration if self.repeats else self.duration
        c, cdot = self.command(t)
        k = math.floor(c + 1e-9)
        u = max(0.0, c - k)
        w = 2.0 * math.pi * u
        ripple = self.ripple
        return self.q * (k + u - ripple / (2.0 * math.pi) * math.sin(w)), self.q * cdot * (1.0 - ripple * math.cos(w))

    def sample(self, t: float) -> Truth:
        phi, p = self.angle_rate(t)
        sf, cf = math.sin(phi), math.cos(phi)
        return Truth(t, np.array([phi, 0.0, 0.0]), np.array([p, 0.0, 0.0]), np.array([0.0, -G0 * sf, -G0 * cf]),
                     _ZERO, self.ambient_c)
