"""A motorbike ride on a flat track: straights, braking, corners to 55 deg of lean and fast chicanes.

Physics (point mass at the IMU, rigid bike, no tyre slip, flat track):

* The rider's two inputs are smooth time profiles, each a chain of holds and quintic smoothstep transitions
  (``s(u) = 10u^3 - 15u^4 + 6u^5``, C2 at every knot): the longitudinal acceleration ``a(t)`` (throttle and brake,
  accelerations to 0.3-0.5 g, braking to 0.8-1.0 g) and the lean angle ``phi(t)``.
* Speed ``V = V0 + int a dt``, within 15..60 m/s. Every corner is a balanced (coordinated) turn: the path
  curvature is ``kappa = g tan(phi) / V^2``, so the heading rate is ``psi_dot = V kappa = g tan(phi) / V`` and the
  lean obeys ``phi = atan(V psi_dot / g)`` at every instant. Prescribing the lean and deriving the curvature is the
  same relation read the other way; the corner radius is ``V^2 / (g tan phi)`` (about 15 m in a 15 m/s hairpin,
  100-200 m in fast corners).
* With no sideslip the velocity points along the heading: ``v_ned = V [cos psi, sin psi, 0]`` and, analytically,
  ``a_ned = [a cos psi - V psi_dot sin psi, a sin psi + V psi_dot cos psi, 0]`` (the centripetal part is
  ``V psi_dot = g tan phi``).
* Pitch from the suspension: ``theta = k a / g`` (``k = pitch_per_g_deg``, 0.5 deg by default: nose down when
  braking, up when accelerating), ``theta_dot = k a_dot / g``; both smooth because ``a`` is C2.
* Body rates from the analytic Euler angle rates through the inverse of eq. 2.2 (``body_rates``); the specific
  force ``f = R(Theta) (a_ned - g)`` (eq. 2.5). In a balanced turn with ``theta = 0`` the lateral component is
  ``f_y = cos(phi) (V psi_dot - g tan phi) = 0``: an accelerometer alone sees "upright" at any lean, which is what
  defeats accel-only roll estimates. The pitch adds a few thousandths of a g.

The trajectory is built lap by lap on a fine grid (1 kHz by default): ``V`` and ``psi`` are cumulative trapezoid
integrals of their analytic rates, every other quantity is analytic on the grid. ``sample(t)`` interpolates the
stored table linearly (a few microseconds). The ride never ends: every lap ends upright on a straight at constant
speed, and the next lap (seeded by the seed and its number) starts from that state, with the heading, position and
speed carried on, so the truth stays physically consistent for any duration (a few laps are kept in memory).

The seed varies the track: the order of the corners (a 15 m/s hairpin at 50-55 deg, a deep corner at 45-55 deg, a
chicane, then random corners, sweepers and chicanes), their speeds, leans, turn angles, roll rates (corner entry
35-60 deg/s, chicane flicks 70-90 deg/s), straight lengths and top speeds, and the initial heading. Every seed
reaches 60 m/s on the first straight and 15 m/s in the hairpin, and leans past 50 deg; with the default 120 s the
ride always holds the hairpin, the deep corner and the chicane (they come first, in a seeded order). The later laps
draw corners, sweepers and chicanes from the same ranges.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from vimu.firmware_sim.samples import Truth
from vimu.firmware_sim.scenarios.base import ChunkedTruth, Scenario, TruthTable
from vimu.firmware_sim.units import DEG, G0

__all__ = ["Ride", "Knots"]

#: peak slope of the quintic smoothstep (at u = 1/2)
_S5_PEAK = 15.0 / 8.0


def cumtrapz(y: np.ndarray, dt: float, y0: float = 0.0) -> np.ndarray:
    """Cumulative trapezoid integral of ``y`` sampled every ``dt``, starting at ``y0``."""
    out = np.empty_like(y)
    out[0] = y0
    np.cumsum((y[1:] + y[:-1]) * (0.5 * dt), out=out[1:])
    out[1:] += y0
    return out


# --- smooth piecewise profiles --------------------------------------------------------------------------------
class Knots:
    """A profile through knots ``(t_k, y_k)``: quintic smoothstep between consecutive knots (a hold where two
    consecutive values are equal), constant before the first and after the last knot. C2 everywhere."""

    def __init__(self, t0: float = 0.0, y0: float = 0.0) -> None:
        self.t = [float(t0)]
        self.y = [float(y0)]

    @property
    def end(self) -> float:
        return self.t[-1]

    @property
    def last(self) -> float:
        return self.y[-1]

    def to(self, t: float, y: float) -> float:
        """Move to ``y`` by time ``t`` (after the last knot); returns ``t``."""
        if t <= self.t[-1] + 1e-12:
            if abs(y - self.y[-1]) > 1e-12:
                raise ValueError(f"knot at {t} not after {self.t[-1]}")
            return self.t[-1]
        self.t.append(float(t))
        self.y.append(float(y))
        return t

    def hold_until(self, t: float) -> float:
        """Hold the last value until ``t`` (no-op if ``t`` is not later)."""
        if t > self.t[-1]:
            self.to(t, self.y[-1])
        return max(t, self.t[-1])

    def eval(self, tt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Value and first derivative on the times ``tt``."""
        kt, ky = np.array(self.t), np.array(self.y)
        if len(kt) == 1:
            return np.full_like(tt, ky[0]), np.zeros_like(tt)
        idx = np.clip(np.searchsorted(kt, tt, side="right") - 1, 0, len(kt) - 2)
        h = kt[idx + 1] - kt[idx]
        u = np.clip((tt - kt[idx]) / h, 0.0, 1.0)
        dy = ky[idx + 1] - ky[idx]
        s = u * u * u * (10.0 + u * (-15.0 + 6.0 * u))
        ds = 30.0 * u * u * (1.0 - u) * (1.0 - u)
        return ky[idx] + dy * s, dy * ds / h


def _pulse(acc: Knots, t0: float, dv: float, a_peak: float, ramp: float) -> float:
    """Append an acceleration pulse starting at ``t0`` (the profile is 0 there) that changes the speed by exactly
    ``dv``: smoothstep ramp to +-a_peak, hold, smoothstep back to 0 (integral ``A (ramp + hold)``). Returns the end."""
    acc.hold_until(t0)
    if abs(dv) < 1e-9:
        return acc.end
    if abs(dv) >= a_peak * ramp:
        level, hold = math.copysign(a_peak, dv), abs(dv) / a_peak - ramp
    else:
        level, hold = dv / ramp, 0.0
    t = acc.to(acc.end + ramp, level)
    if hold > 1e-9:
        t = acc.to(t + hold, level)
    return acc.to(t + ramp, 0.0)


#: the ride is tabulated this many samples at a time (5 s at 1 kHz: a few milliseconds of numpy, within one cycle)
PIECE_SAMPLES = 5000


@dataclass(frozen=True)
class _Lap:
    """One lap's rider inputs: the throttle/brake and lean profiles on the lap's own time, and where it starts."""

    index: int
    start: int  # first sample of the lap on the ride's grid
    samples: int  # the lap's length in samples; both profiles are at rest (0) from there on
    acc: Knots
    lean: Knots
    plan: list[str]
    v_end: float  # the speed the lap ends at (its last corner's), where the next lap's plan starts


@dataclass(frozen=True)
class _Piece:
    """A piece of the table: ``samples`` intervals of lap ``lap`` from its sample ``offset``, and the state it starts
    from (speed, unwrapped heading, position), carried on from the piece before."""

    lap: int
    offset: int
    samples: int
    speed: float
    heading: float
    position: tuple[float, float]


class Ride(Scenario):
    """A seeded ride that goes on for ever (see the module docstring for the physics).

    ``duration`` is the length of the first lap, what ``vimu simulate`` runs by default. Each lap is a seeded chain
    of straights and corners whose rider inputs start from the state the previous lap ended in (upright, on a
    straight, at constant speed: throttle, lean and their rates all zero, so the join is C2). The first lap holds the
    hairpin, the deep corner and the chicane and reaches 60 m/s; the later ones are drawn from the seed and the lap
    number. The truth is tabulated in pieces of 5 s (:class:`ChunkedTruth`), each integrating the speed, heading and
    position on from where the piece before ended, so that a run of hours never pauses to build a lap. The arrays
    ``t_grid``, ``speed``, ``accel_long``, ``accel_ned``, ``position_ned``, ``euler_unwrapped``, ``table`` and
    ``plan`` describe the first lap (0 to ``lap_end``, at or after ``duration``), computed when first asked for.
    """

    name = "ride"
    wheels = True
    duration: float

    def __init__(self, seed: int = 0, duration: float = 120.0, dt: float = 0.001, pitch_per_g_deg: float = 0.5,
                 ambient_c: float = 25.0) -> None:
        super().__init__(seed)
        if not (duration > 0 and dt > 0):
            raise ValueError("duration and dt must be positive")
        self.duration = float(duration)
        self.dt = float(dt)
        self.pitch_k = pitch_per_g_deg * DEG / G0
        self.ambient_c = float(ambient_c)
        rng = np.random.default_rng(seed)  # the first lap: the same stream as ever
        acc, lean, v0, psi0, plan, v_end = _plan(rng, self.duration)
        self._laps = [_Lap(0, 0, self._samples(acc, lean), acc, lean, plan, v_end)]
        self._pieces = [_Piece(0, 0, min(PIECE_SAMPLES, self._laps[0].samples), v0, psi0, (0.0, 0.0))]
        self._chunks = ChunkedTruth(self._build_piece, keep=4)
        self.lap_end = self._laps[0].samples * self.dt

    def sample(self, t: float) -> Truth:
        return self._chunks.truth(t)

    def joins(self, until: float) -> list[float]:
        """The starts of the laps after the first, up to ``until``."""
        while self._laps[-1].start * self.dt <= until:
            self._lap(len(self._laps))
        return [lap.start * self.dt for lap in self._laps[1:] if lap.start * self.dt <= until]

    @property
    def plans(self) -> list[list[str]]:
        """The element lists of the laps planned so far."""
        return [lap.plan for lap in self._laps]

    # --- laps and pieces ----------------------------------------------------------------------------------
    def _samples(self, acc: Knots, lean: Knots) -> int:
        return int(math.ceil(max(acc.end, lean.end) / self.dt - 1e-9))

    def _lap(self, k: int) -> _Lap:
        """Lap ``k`` (planning the laps before it first)."""
        while len(self._laps) <= k:
            prev = self._laps[-1]
            n = len(self._laps)
            acc, lean, _, _, plan, v_end = _plan(np.random.default_rng([self.seed, n]), self.duration,
                                                 v_start=prev.v_end, first=False)
            self._laps.append(_Lap(n, prev.start + prev.samples, self._samples(acc, lean), acc, lean, plan, v_end))
        return self._laps[k]

    def _build_piece(self, n: int) -> tuple[TruthTable, float]:
        piece = self._pieces[n]
        arrays = self._evaluate(piece, full=False)
        if len(self._pieces) == n + 1:  # where the next piece starts: the state this one ends in
            lap = self._lap(piece.lap)
            offset = piece.offset + piece.samples
            k = piece.lap if offset < lap.samples else piece.lap + 1
            offset = offset if k == piece.lap else 0
            left = self._lap(k).samples - offset
            pos = arrays["position_end"]
            self._pieces.append(_Piece(k, offset, min(PIECE_SAMPLES, left), float(arrays["speed"][-1]),
                                       float(arrays["heading_end"]), (float(pos[0]), float(pos[1]))))
        return arrays["table"], piece.samples * self.dt

    def _evaluate(self, piece: _Piece, full: bool = True) -> dict[str, Any]:
        """The truth of a piece on its grid (time 0 at its start), integrated from its start state: the table and
        the state it ends in; with ``full`` also the whole arrays (speed, acceleration, position, angles).

        The columns are written straight into the table, each trigonometric function taken once: the same
        operations as ``kinematics.body_rates_v`` and ``specific_force_v`` on these arrays (bit-identical)."""
        lap = self._lap(piece.lap)
        dt = self.dt
        n = piece.samples + 1
        t_lap = (piece.offset + np.arange(n)) * dt
        a, a_dot = lap.acc.eval(t_lap)
        phi, phi_dot = lap.lean.eval(t_lap)
        speed = cumtrapz(a, dt, piece.speed)
        psi_dot = G0 * np.tan(phi) / speed
        psi = cumtrapz(psi_dot, dt, piece.heading)
        theta, theta_dot = self.pitch_k * a, self.pitch_k * a_dot
        cpsi, spsi = np.cos(psi), np.sin(psi)
        cf, sf = np.cos(phi), np.sin(phi)
        ct, st = np.cos(theta), np.sin(theta)
        centripetal = speed * psi_dot
        acc_n = a * cpsi - centripetal * spsi
        acc_e = a * spsi + centripetal * cpsi
        tab = np.empty((n, 12))
        tab[:, 0], tab[:, 1], tab[:, 2] = phi, theta, psi
        # body rates (inverse of eq. 2.2)
        tab[:, 3] = phi_dot - st * psi_dot
        tab[:, 4] = cf * theta_dot + sf * ct * psi_dot
        tab[:, 5] = -sf * theta_dot + cf * ct * psi_dot
        # specific force R(Theta) (a - g), eqs. 2.4, 2.5: a - g = [acc_n, acc_e, -g0] on the flat track
        dd = 0.0 - G0
        tab[:, 6] = cpsi * ct * acc_n + spsi * ct * acc_e - st * dd
        tab[:, 7] = (cpsi * st * sf - cf * spsi) * acc_n + (cf * cpsi + sf * spsi * st) * acc_e + ct * sf * dd
        tab[:, 8] = (sf * spsi + cf * cpsi * st) * acc_n + (cf * spsi * st - cpsi * sf) * acc_e + cf * ct * dd
        vel_n, vel_e = speed * cpsi, speed * spsi
        tab[:, 9], tab[:, 10], tab[:, 11] = vel_n, vel_e, 0.0
        p0 = piece.position
        pos_n, pos_e = cumtrapz(vel_n, dt, p0[0]), cumtrapz(vel_e, dt, p0[1])
        out: dict[str, Any] = {"speed": speed, "table": TruthTable(dt, tab, self.ambient_c),
                               "position_end": (pos_n[-1], pos_e[-1]), "heading_end": psi[-1]}
        if full:
            zero = np.zeros(n)
            out.update({"t": t_lap, "a": a, "accel_ned": np.column_stack((acc_n, acc_e, zero)),
                        "position": np.column_stack((pos_n, pos_e, zero)),
                        "euler": np.column_stack((phi, theta, psi))})
        return out

    # --- the first lap as whole arrays (tests, benchmarks, plots) -----------------------------------------
    @cached_property
    def _first_lap(self) -> dict[str, Any]:
        first = self._pieces[0]
        return self._evaluate(_Piece(0, 0, self._laps[0].samples, first.speed, first.heading, (0.0, 0.0)))

    @property
    def t_grid(self) -> np.ndarray:
        return self._first_lap["t"]

    @property
    def speed(self) -> np.ndarray:
        return self._first_lap["speed"]

    @property
    def accel_long(self) -> np.ndarray:
        return self._first_lap["a"]

    @property
    def accel_ned(self) -> np.ndarray:
        return self._first_lap["accel_ned"]

    @property
    def position_ned(self) -> np.ndarray:
        return self._first_lap["position"]

    @property
    def euler_unwrapped(self) -> np.ndarray:
        return self._first_lap["euler"]

    @property
    def table(self) -> TruthTable:
        return self._first_lap["table"]

    @property
    def plan(self) -> list[str]:
        return self._laps[0].plan


def _plan(rng: np.random.Generator, duration: float, v_start: float | None = None, first: bool = True
          ) -> tuple[Knots, Knots, float, float, list[str], float]:
    """The acceleration and lean profiles of a seeded lap of at least ``duration`` seconds; also the start speed,
    heading, the element list and the end speed. The first lap starts at 25-35 m/s and holds the mandatory corners;
    a later one (``first=False``) starts at ``v_start`` and draws all its elements. Both profiles end at 0
    (upright, no throttle) at the end of the last element; every pulse changes the speed by exactly its share, so
    the lap ends at its last corner's speed."""
    g = G0
    acc, lean = Knots(), Knots()
    drawn = float(rng.uniform(25.0, 35.0))
    v = v_start = drawn if v_start is None else float(v_start)
    psi0 = float(rng.uniform(-math.pi, math.pi))
    mandatory = ["hairpin", "deep", "chicane"] if first else []
    rng.shuffle(mandatory)
    plan: list[str] = []
    t_throttle = float(rng.uniform(1.0, 2.0))  # when the next acceleration may start
    t_free = 0.0  # when the bike is upright again
    top_first = first  # the first straight of the ride reaches 60 m/s
    while min(acc.end, lean.end) < duration:
        kind = mandatory.pop(0) if mandatory else str(rng.choice(["corner", "corner", "sweeper", "chicane"]))
        plan.append(kind)
        sign = 1.0 if rng.random() < 0.5 else -1.0
        if kind == "hairpin":
            v_c, lean_deg, turn_deg = 15.0, rng.uniform(50.0, 55.0), rng.uniform(150.0, 180.0)
        elif kind == "deep":
            v_c, lean_deg, turn_deg = rng.uniform(28.0, 42.0), rng.uniform(45.0, 55.0), rng.uniform(70.0, 140.0)
        elif kind == "corner":
            v_c, lean_deg, turn_deg = rng.uniform(18.0, 40.0), rng.uniform(35.0, 55.0), rng.uniform(50.0, 150.0)
        elif kind == "sweeper":
            v_c, lean_deg, turn_deg = rng.uniform(38.0, 48.0), rng.uniform(25.0, 45.0), rng.uniform(40.0, 90.0)
        else:  # chicane
            v_c = rng.uniform(22.0, 32.0)
            lean_deg, turn_deg = 0.0, 0.0
        # the straight: throttle from the previous exit up to the top speed, hold, then brake to the corner speed
        v_top = 60.0 if top_first else float(rng.uniform(max(45.0, v_c + 10.0), 60.0))
        top_first = False
        t_acc_end = _pulse(acc, t_throttle, v_top - v, rng.uniform(0.3, 0.5) * g, 0.5)
        t_brake = max(t_acc_end + rng.uniform(0.5, 2.5), t_free + 1.0)
        t_brake_end = _pulse(acc, t_brake, v_c - v_top, rng.uniform(0.8, 1.0) * g, 0.3)
        v = float(v_c)
        t_in = max(t_brake_end - rng.uniform(0.0, 0.5), t_free)  # trail braking into the turn
        lean.hold_until(t_in)
        if kind == "chicane":
            a1, a2 = rng.uniform(35.0, 48.0), rng.uniform(35.0, 48.0)
            t1 = lean.to(lean.end + _S5_PEAK * a1 / rng.uniform(50.0, 70.0), sign * a1 * DEG)
            t1 = lean.hold_until(t1 + rng.uniform(0.2, 0.5))
            t2 = lean.to(t1 + _S5_PEAK * (a1 + a2) / rng.uniform(70.0, 90.0), -sign * a2 * DEG)
            t_exit = lean.hold_until(t2 + rng.uniform(0.3, 0.8))
            t_out = _S5_PEAK * a2 / rng.uniform(45.0, 65.0)
        else:
            t_turn = _S5_PEAK * lean_deg / rng.uniform(35.0, 60.0)
            t_out = _S5_PEAK * lean_deg / rng.uniform(35.0, 60.0)
            psi_rate = g * math.tan(lean_deg * DEG) / v_c
            hold = max(0.3, turn_deg * DEG / psi_rate - 0.5 * (t_turn + t_out))
            t1 = lean.to(lean.end + t_turn, sign * lean_deg * DEG)
            t_exit = lean.hold_until(t1 + hold)
        acc.hold_until(t_exit)
        t_free = lean.to(t_exit + t_out, 0.0)
        t_throttle = t_exit + 0.3 * t_out
    return acc, lean, v_start, psi0, plan, v
