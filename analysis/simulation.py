"""Software in the loop (thesis 4.2.2): the node's own read-sensors and filter tasks on the virtual clock, no bus.

``simulate`` builds the same :class:`~vimu.firmware_sim.node.Node` that ``vimu run`` runs, with a virtual clock and no
port, leaves out the CAN task (it does not touch the angles) and records the angles each cycle, beside the truth
when the scenario knows it. The node in virtual time with its CAN task gives bit-identical angles (a test).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from collections.abc import Callable

import numpy as np

from vimu.firmware_sim import filters
from vimu.firmware_sim.clock import VirtualClock
from vimu.firmware_sim.faults import FaultPlan
from vimu.firmware_sim.config import Config
from vimu.firmware_sim.mcu import Mcu
from vimu.firmware_sim.node import Node
from vimu.firmware_sim.scenarios import Scenario
from vimu.firmware_sim.scheduler import Scheduler
from vimu.firmware_sim.sensors.bmi160 import Bmi160Noise
from vimu.firmware_sim.sensors.board import SensorBoard
from vimu.firmware_sim.units import RAD, wrap_deg

CONVERGENCE_S = 5.0


@dataclass
class SimResult:
    """One offline run: the estimated (and, from a scenario, the true) roll, pitch, yaw per cycle in deg, and
    the cycles the node spent on its fallback."""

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
              mcu: Mcu | str = "host", precision: str | None = None, faults: FaultPlan | None = None) -> Node:
    """A node in virtual time running ``filter_name`` on ``scenario``, offline; the board options go to
    :meth:`SensorBoard.default` when no ``board`` is given. ``mcu``: the processor whose execution time the tasks
    take (its firmware build's defaults under ``config``'s values when ``config`` is None)."""
    rng = np.random.default_rng(seed)
    if board is None:
        board = SensorBoard.default(rng, noise, gps_sigma=gps_sigma, mag_sigma=mag_sigma,
                                    field_ned=None if mag_field is None else np.array(mag_field),
                                    gps_lean_degraded=gps_lean_degraded)
    node = Node(VirtualClock(), scenario=scenario, seed=seed, board=board, transmit=transmit, mcu=mcu,
                precision=precision, faults=faults)
    if config is not None:
        node.config = config.copy()
    node.config.raw["FilterType"] = filters.CODES[filter_name]
    if mag_field is not None:
        for axis, value in zip("ned", mag_field):
            node.config.set(f"mag-field-{axis}", value)
    node.apply_config()
    return node


def run(node: Node, duration_s: float, progress: Callable[[int], None] | None = None) -> SimResult:
    """Run ``node`` for ``duration_s`` of virtual time and record every cycle (fewer than ``duration_s`` over the
    period when the MCU's execution time stretches the cycles). ``extra`` has the cycle timing: the mean and
    median start-to-start period, the overruns, the tasks' mean time (ms)."""
    import time

    period = node.scheduler.period_ns * 1e-9
    n = int(round(duration_s / period))
    # recorded into lists (a numpy row assignment per cycle costs more than the cycle's appends), arrays at the end
    ts: list[float] = []
    ests: list[tuple[float, float, float]] = []
    trues: list[tuple[float, float, float]] = []
    fbs: list[bool] = []
    periods: list[int] = []
    task_sums = {name: 0 for name, _ in node.scheduler.tasks}
    nan3 = (math.nan, math.nan, math.nan)
    recorded = node.scenario.recorded
    stats = node.scheduler.stats

    def record(_: Scheduler) -> None:
        k = len(ts)
        if k >= n:
            return
        s, a = node.sample, node.attitude
        assert s is not None
        ts.append(s.t)
        ests.append((a.roll, a.pitch, a.yaw))
        fbs.append(a.fallback)
        periods.append(stats.last_period_ns)
        for name, ns in stats.last_task_ns.items():
            task_sums[name] += ns
        tr = node.truth
        if tr is not None:
            e0, e1, e2 = tr.euler.tolist()
            trues.append((wrap_deg(e0 * RAD), e1 * RAD, wrap_deg(e2 * RAD)))
        elif recorded:
            e = node.scenario.sample(s.t).euler
            trues.append((e[0] * RAD, e[1] * RAD, wrap_deg(e[2] * RAD)))
        else:
            trues.append(nan3)
        if progress is not None and k % 1000 == 999:
            progress(1000)

    node.scheduler.on_cycle = record
    t0 = time.perf_counter()
    start_ns = node.clock.now_ns() if node.scheduler.next_tick_ns is None else node.scheduler.next_tick_ns
    node.scheduler.run(cycles=n, until_ns=start_ns + int(round(duration_s * 1e9)))
    elapsed = time.perf_counter() - t0
    node.scheduler.on_cycle = None
    k = len(ts)
    t = np.array(ts, dtype=float)
    est = np.array(ests, dtype=float).reshape(k, 3)
    true = np.array(trues, dtype=float).reshape(k, 3)
    fb = np.array(fbs, dtype=bool)
    per = np.array(periods[1:], dtype=float) * 1e-6
    has_truth = bool(np.isfinite(true[:, 0]).any())
    name = node.filter.name if node.filter is not None else "?"
    extra: dict[str, float] = {"overruns": float(stats.overruns)}
    if len(per):
        extra.update(period_mean_ms=float(np.mean(per)), period_median_ms=float(np.median(per)),
                     period_max_ms=float(np.max(per)))
    for task, total in task_sums.items():
        if k:
            extra[f"task_{task}_ms"] = total * 1e-6 / k
    return SimResult(t, est, true if has_truth else None, fb, name, k / elapsed if elapsed > 0 else 0.0, extra)


def simulate(scenario: Scenario, filter_name: str, duration_s: float | None = None, seed: int = 0,
             noise: Bmi160Noise | None = None, config: Config | None = None,
             mag_field: tuple[float, float, float] | None = None,
             progress: Callable[[int], None] | None = None, gps_sigma: float = 0.1, mag_sigma: float = 0.3,
             gps_lean_degraded: bool = False, mcu: Mcu | str = "host", precision: str | None = None) -> SimResult:
    duration = duration_s if duration_s is not None else (scenario.duration or 60.0)
    node = make_node(scenario, filter_name, seed, noise, config, mag_field=mag_field, gps_sigma=gps_sigma,
                     mag_sigma=mag_sigma, gps_lean_degraded=gps_lean_degraded, mcu=mcu, precision=precision)
    return run(node, duration, progress)
