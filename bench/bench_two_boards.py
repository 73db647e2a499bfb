"""The two-board setup of thesis 3.6 against the single board, in virtual time: what the CAN quantisation of the
sensor board's frames (0.001 g, 0.1 deg/s, 0.01 uT) and their cycle of latency cost the estimator.

    python bench/bench_two_boards.py [--scenario ride] [--duration 120] [--filters ahrs,ekf-mag,cf] [--speed]
                                     [--mcu stm32g4] [--json]

The sensor board (``--role sensor``) and the estimator (``--role estimator``) run on python-can's virtual bus, the
single board (``--role board``, base ID 0x300) beside them on the same bus, scenario and seed. None of them has a
GPS. Without ``--speed`` none has a wheel speed either, so that the difference between the two is the link alone;
with ``--speed`` an ECU on the bus sends ``ECU_WheelSpeed`` every 10 ms from the scenario's wheel model (as the
thesis' bike ECU would), and both take their speed from it (``wheel-source rear``). ``--mcu`` is the estimator's
processor (the sensor board and the single board run on the host's time). Printed: roll error RMS / max of each
against the truth after the 5 s convergence window, the RMS of estimator minus single board, the estimator's
missing input cycles and its overruns.
"""
from __future__ import annotations

import argparse
import json
import uuid
from typing import Any

import numpy as np


import can

from vimu.firmware_sim import filters, scenarios
from vimu.firmware_sim.clock import VirtualClock
from vimu.firmware_sim.frames import Frames
from vimu.firmware_sim.sensors.wheel import WheelSpeed
from vimu.firmware_sim.node import Node
from vimu.firmware_sim.units import RAD


def _node(role: str, scenario: str, seed: int, code: int, bus: can.BusABC | None = None, speed: bool = False,
          mcu: str = "host") -> Node:
    node = Node(VirtualClock(), port=bus, scenario=scenarios.make(scenario, seed=seed), seed=seed, role=role, mcu=mcu)
    node.board.gps = None
    node.board.wheels = None  # a wheel speed comes only from the ECU's frame
    node.config.set("filter", code)
    node.config.set_raw("wheel-source", 2 if speed else 0)
    if role != "sensor":
        node.config.set_raw("can-id", 0x200 if role == "estimator" else 0x300)
    node.apply_config()
    return node


def one(scenario: str, name: str, duration: float, seed: int = 0, speed: bool = False,
        mcu: str = "host") -> dict[str, Any]:
    channel = f"bench-two-boards-{uuid.uuid4().hex}"
    code = filters.CODES[name]
    frames = Frames()
    with can.Bus(interface="virtual", channel=channel) as b1, can.Bus(interface="virtual", channel=channel) as b2, \
            can.Bus(interface="virtual", channel=channel) as b3, can.Bus(interface="virtual", channel=channel) as ecu:
        sensor = _node("sensor", scenario, seed, code, b1, speed)
        estimator = _node("estimator", scenario, seed, code, b2, speed, mcu)
        board = _node("board", scenario, seed, code, b3, speed)
        wheels = WheelSpeed(np.random.default_rng(seed + 1000), scale_sigma=0.005, noise_ms=0.02)
        n = int(round(duration / 0.01))
        truth, est, ref = np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)
        for k in range(n):
            sensor.run(cycles=1)
            reading = wheels.read(sensor.truth) if speed and sensor.truth is not None else None
            if reading is not None:  # the ECU's wheel-speed frame (50 Hz)
                ecu.send(frames.encode("ECU_WheelSpeed", {"WheelSpeedFront": reading[0] * 3.6,
                                                          "WheelSpeedRear": reading[1] * 3.6}))
            estimator.run(cycles=1)
            board.run(cycles=1)
            assert sensor.sample is not None
            truth[k] = sensor.scenario.sample(sensor.sample.t).euler[0] * RAD
            est[k], ref[k] = estimator.attitude.roll, board.attitude.roll
    keep = slice(500, None)

    def err(a: np.ndarray) -> np.ndarray:
        return (a[keep] - truth[keep] + 180.0) % 360.0 - 180.0

    e_est, e_ref = err(est), err(ref)
    diff = (est[keep] - ref[keep] + 180.0) % 360.0 - 180.0
    assert estimator.remote is not None
    return {"scenario": scenario, "filter": name, "estimator_rms": float(np.sqrt(np.mean(e_est ** 2))),
            "estimator_max": float(np.max(np.abs(e_est))), "board_rms": float(np.sqrt(np.mean(e_ref ** 2))),
            "board_max": float(np.max(np.abs(e_ref))), "difference_rms": float(np.sqrt(np.mean(diff ** 2))),
            "difference_max": float(np.max(np.abs(diff))), "missing_cycles": estimator.remote.counters.missing,
            "estimator_overruns": estimator.scheduler.stats.overruns, "speed": speed, "mcu": mcu}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="ride", choices=scenarios.NAMES)
    p.add_argument("--duration", type=float, default=120.0)
    p.add_argument("--filters", default="ahrs,ekf-mag,cf")
    p.add_argument("--speed", action="store_true", help="an ECU sends the wheel speed; both boards use it")
    p.add_argument("--mcu", default="host", help="the estimator's processor (default host)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    rows = [one(args.scenario, name, args.duration, speed=args.speed, mcu=args.mcu)
            for name in args.filters.split(",") if name]
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    print(f"Two boards vs one on the {args.scenario}, {args.duration:g} s, no GPS, "
          + ("the ECU's wheel speed" if args.speed else "no wheel speed")
          + f", the estimator on {args.mcu}: roll error, deg")
    print(f"  {'filter':<12}{'estimator RMS / max':>22}{'single board RMS / max':>26}{'difference RMS / max':>24}"
          f"{'missing':>9}{'overruns':>9}")
    for r in rows:
        print(f"  {r['filter']:<12}{r['estimator_rms']:>12.3f} / {r['estimator_max']:<7.2f}"
              f"{r['board_rms']:>16.3f} / {r['board_max']:<7.2f}{r['difference_rms']:>14.4f} / "
              f"{r['difference_max']:<7.3f}{r['missing_cycles']:>7d}{r['estimator_overruns']:>9d}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
