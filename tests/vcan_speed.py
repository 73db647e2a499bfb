"""How fast the node's own code runs here: the VM suite's calibration (``tests/test_vcan.py``), and its reference
on the host (``.ci/vcan-tests`` runs ``python tests/vcan_speed.py`` with the VM image's packages before it boots the
VM and hands the figures in as ``VIMU_VCAN_HOST_SPEED``).

The workload is the node itself: its three tasks (read the sensors, the filter, the transmit with the DBC encode and
a send on python-can's virtual bus) on the virtual clock, for the configurations the VM suite runs, timed with the
wall clock two ways: cycles back to back (the CPU's speed) and cycles 10 ms apart as the node runs them (what a cycle
costs at the node's rate, caches and TLBs cold after the sleep: on this host about 3x the back-to-back figure).
"""
from __future__ import annotations

import json
import statistics
import time
from collections.abc import Callable


#: the configurations measured: the one the bus tests run (the complementary filter), the HIL bench's (ekf-mag)
#: and the node's default (the EKF with GPS and magnetometer)
FILTERS = ("cf", "ekf-mag", "ekf-gps-mag")
WARM_CYCLES = 20
CYCLES = 100
PERIOD_S = 0.010


def cycle_ms(filter_name: str, paced: bool, cycles: int = CYCLES) -> dict[str, float]:
    """The median wall time of each task and of the whole cycle, ms, for the node with ``filter_name``; ``paced``:
    the cycles 10 ms apart."""
    import can

    from vimu.firmware_sim import filters
    from vimu.firmware_sim.clock import VirtualClock
    from vimu.firmware_sim.node import Node

    with can.Bus(interface="virtual", channel="vimu-speed") as port:
        node = Node(VirtualClock(), port=port)
        node.config.set_raw("filter", filters.CODES[filter_name])
        node.apply_config()
        spent: dict[str, list[int]] = {name: [] for name, _ in node.scheduler.tasks}
        totals: list[int] = []

        def timed(name: str, task: Callable[[], None]) -> Callable[[], None]:
            def run() -> None:
                t0 = time.perf_counter_ns()
                task()
                spent[name].append(time.perf_counter_ns() - t0)
            return run

        node.scheduler.tasks = [(name, timed(name, task)) for name, task in node.scheduler.tasks]
        for _ in range(WARM_CYCLES + cycles):
            t0 = time.perf_counter_ns()
            node.scheduler.run_cycle()
            totals.append(time.perf_counter_ns() - t0)
            if paced:
                time.sleep(max(0.0, PERIOD_S - (time.perf_counter_ns() - t0) * 1e-9))
        out = {name: statistics.median(v[WARM_CYCLES:]) * 1e-6 for name, v in spent.items()}
        out["cycle"] = statistics.median(totals[WARM_CYCLES:]) * 1e-6
    return out


def measure() -> dict[str, dict[str, dict[str, float]]]:
    """Every configuration's cycle, ``{"back-to-back" | "paced": {filter: {task: ms}}}``."""
    return {kind: {name: cycle_ms(name, kind == "paced") for name in FILTERS} for kind in ("back-to-back", "paced")}


def describe(speed: dict[str, dict[str, dict[str, float]]],
             host: dict[str, dict[str, dict[str, float]]] | None = None) -> str:
    parts = []
    for kind, by_filter in speed.items():
        for name, t in by_filter.items():
            part = (f"{name} {kind} {t['cycle']:.2f} ms (read {t['read']:.2f}, filter {t['filter']:.2f}, transmit "
                    f"{t['transmit']:.2f})")
            ref = (host or {}).get(kind, {}).get(name)
            if ref is not None:
                part += f", {t['cycle'] / ref['cycle']:.0f}x the host's {ref['cycle']:.3f} ms"
            parts.append(part)
    return "; ".join(parts)


if __name__ == "__main__":  # the host's reference, as JSON
    print(json.dumps(measure()))
