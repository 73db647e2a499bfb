"""Software in the loop (thesis 4.2.2): the node's own read-sensors and filter tasks on the virtual clock, no bus.

``simulate`` builds the same :class:`~firmware_sim.node.Node` that ``vimu run`` runs, with a virtual clock and no
port, leaves out the CAN task (it does not touch the angles) and records the angles each cycle, beside the truth
when the scenario knows it. The node in virtual time with its CAN task gives bit-identical angles (a test).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from firmware_sim import filters
from firmware_sim.clock import VirtualClock
from firmware_sim.config import Config
from firmware_sim.node import Node
from firmware_sim.scenarios import Scenario
from firmware_sim.scheduler import Scheduler
from firmware_sim.sensors.bmi160 import Bmi160Noise
from firmware_sim.sensors.board import SensorBoard
from firmware_sim.units import RAD, wrap_deg

CONVERGENCE_S = 5.0


@dataclass
class SimResult:
    t: np.ndarray
    est: np.ndarray  # (n, 3) roll, pitch, yaw in deg
    true: np.ndarray | None  # (n, 3) or None
    fallback: np.ndarray  # (n,) bool
    filter_name: str
    cycles_per_s: float = 0.0
    extra: dict[str, float] = field(default_factory=dict)

    def errors(self, after_s: float = CONVERGENCE_S) -> np.ndarray | None:
        if self.true is None:
            return None
        keep = self.t >= after_s
        e = self.est[keep] - self.true[keep]
        e[:, 0] = (e[:, 0] + 180.0) % 360.0 - 180.0  # roll and yaw wrap (the board may turn upside down)
        e[:, 2] = (e[:, 2] + 180.0) % 360.0 - 180.0
        return e

    def metrics(self, after_s: float = CONVERGENCE_S) -> dict[str, float]:
        """Roll and pitch RMS / max / p99 error (deg) after the convergence window, and the fallback share."""
        out: dict[str, float] = {"cycles": float(len(self.t)), "fallback_share": float(np.mean(self.fallback))}
        e = self.errors(after_s)
        if e is not None:
            e = e[np.all(np.isfinite(e[:, :2]), axis=1)]  # a recording's reference may have gaps (empty cells)
            out["compared"] = float(len(e))
        if e is not None and len(e):
            for i, name in ((0, "roll"), (1, "pitch"), (2, "yaw")):
                a = np.abs(e[:, i])
                a = a[np.isfinite(a)]
                if not len(a):
                    continue
                out[f"{name}_rms"] = float(math.sqrt(float(np.mean(a * a))))
                out[f"{name}_max"] = float(a.max())
                out[f"{name}_p99"] = float(np.percentile(a, 99))
        return out


def make_node(scenario: Scenario, filter_name: str, seed: int = 0, noise: Bmi160Noise | None = None,
              config: Config | None = None, board: SensorBoard | None = None,
              mag_field: tuple[float, float, float] | None = None, transmit: bool = False,
              gps_sigma: float = 0.1, mag_sigma: float = 0.3, gps_lean_degraded: bool = False,
              precision: str = "float64") -> Node:
    """A node in virtual time running ``filter_name`` on ``scenario``, offline; the board options go to
    :meth:`SensorBoard.default` when no ``board`` is given."""
    rng = np.random.default_rng(seed)
    if board is None:
        board = SensorBoard.default(rng, noise, gps_sigma=gps_sigma, mag_sigma=mag_sigma,
                                    field_ned=None if mag_field is None else np.array(mag_field),
                                    gps_lean_degraded=gps_lean_degraded)
    node = Node(VirtualClock(), scenario=scenario, seed=seed, board=board, transmit=transmit, precision=precision)
    if config is not None:
        node.config = config.copy()
    node.config.raw["FilterType"] = filters.CODES[filter_name]
    if mag_field is not None:
        for axis, value in zip("ned", mag_field):
            node.config.set(f"mag-field-{axis}", value)
    node.apply_config()
    return node


def run(node: Node, duration_s: float, progress: Callable[[int], None] | None = None) -> SimResult:
    """Run ``node`` for ``duration_s`` of virtual time and record every cycle."""
    import time

    period = node.scheduler.period_ns * 1e-9
    n = int(round(duration_s / period))
    t = np.empty(n)
    est = np.empty((n, 3))
    true = np.full((n, 3), np.nan)
    fb = np.zeros(n, dtype=bool)
    state = {"k": 0}

    def record(_: Scheduler) -> None:
        k = state["k"]
        if k >= n:
            return
        s, a = node.sample, node.attitude
        assert s is not None
        t[k] = s.t
        est[k] = (a.roll, a.pitch, a.yaw)
        fb[k] = a.fallback
        tr = node.truth
        if tr is not None:
            true[k] = (wrap_deg(tr.euler[0] * RAD), tr.euler[1] * RAD, wrap_deg(tr.euler[2] * RAD))
        elif node.scenario.recorded:
            e = node.scenario.sample(s.t).euler
            true[k] = (e[0] * RAD, e[1] * RAD, wrap_deg(e[2] * RAD))
        state["k"] = k + 1
        if progress is not None and k % 1000 == 999:
            progress(1000)

    node.scheduler.on_cycle = record
    t0 = time.perf_counter()
    node.scheduler.run(cycles=n)
    elapsed = time.perf_counter() - t0
    node.scheduler.on_cycle = None
    has_truth = bool(np.isfinite(true[:, 0]).any())
    name = node.filter.name if node.filter is not None else "?"
    return SimResult(t, est, true if has_truth else None, fb, name, n / elapsed if elapsed > 0 else 0.0)


def simulate(scenario: Scenario, filter_name: str, duration_s: float | None = None, seed: int = 0,
             noise: Bmi160Noise | None = None, config: Config | None = None,
             mag_field: tuple[float, float, float] | None = None,
             progress: Callable[[int], None] | None = None, gps_sigma: float = 0.1, mag_sigma: float = 0.3,
             gps_lean_degraded: bool = False, precision: str = "float64") -> SimResult:
    duration = duration_s if duration_s is not None else (scenario.duration or 60.0)
    node = make_node(scenario, filter_name, seed, noise, config, mag_field=mag_field, gps_sigma=gps_sigma,
                     mag_sigma=mag_sigma, gps_lean_degraded=gps_lean_degraded, precision=precision)
    return run(node, duration, progress)
