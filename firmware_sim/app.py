"""Start the node: ``vimu run`` and ``python -m firmware_sim`` (same options)."""
from __future__ import annotations

import argparse
import logging
import signal
import sys
import time
from pathlib import Path
from typing import Sequence

import can
import numpy as np

from firmware_sim import scenarios
from firmware_sim.bus import add_bus_arguments, open_bus, open_from_args
from firmware_sim.clock import RealClock, VirtualClock
from firmware_sim.errors import VimuError
from firmware_sim.node import Node
from firmware_sim.scheduler import Scheduler
from firmware_sim.sensors.bmi160 import Bmi160Noise
from firmware_sim.sensors.board import SensorBoard
from firmware_sim.store import NvStore, default_path

STATUS_EVERY_S = 0.5
#: interfaces where python-can sets no bit rate (virtual buses; SocketCAN's is set with `ip link`)
NO_BITRATE_INTERFACES = ("virtual", "udp_multicast", "socketcan")


def parse_vector(text: str) -> tuple[float, float, float]:
    try:
        parts = [float(v) for v in text.split(",")]
    except ValueError:
        parts = []
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"expected three numbers N,E,D, got {text!r}")
    return parts[0], parts[1], parts[2]


def add_source_arguments(p: argparse.ArgumentParser, required: bool = False) -> None:
    """--scenario / --telemetry and the options of the modelled world (shared by ``run`` and ``simulate``)."""
    src = p.add_mutually_exclusive_group(required=required)
    src.add_argument("--scenario", choices=scenarios.NAMES, help="motion source" + ("" if required else
                                                                                     " (default static)"))
    src.add_argument("--telemetry", type=Path, metavar="FILE.csv", help="replay logged sensor readings")
    p.add_argument("--seed", type=int, default=0, help="seed of the scenario and the sensor noise")
    p.add_argument("--gps-degraded", action="store_true",
                   help="GPS noise x10 and dropouts above 40 deg of lean (the thesis' finding)")
    p.add_argument("--mag-field", type=parse_vector, metavar="N,E,D",
                   help="Earth field in uT, NED (the world's and the filter's; default Bologna 23.8,1.5,40.5)")


def make_source(args: argparse.Namespace) -> scenarios.Scenario:
    if args.telemetry is not None:
        from firmware_sim.scenarios.telemetry import Telemetry

        return Telemetry(args.telemetry)
    return scenarios.make(args.scenario or "static", seed=args.seed)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_bus_arguments(parser)
    add_source_arguments(parser)
    parser.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: until Ctrl-C)")
    parser.add_argument("--virtual-time", action="store_true",
                        help="run on the virtual clock: deterministic, as fast as the host allows")
    parser.add_argument("--config-store", metavar="PATH",
                        help=f"non-volatile memory file (default {default_path()})")
    parser.add_argument("--no-noise", action="store_true", help="ideal sensors: no noise, no offsets")
    parser.add_argument("--spin-us", type=_spin, default=None, metavar="auto|US",
                        help="real time: sleep until this many microseconds before each tick, then spin; 0: sleep "
                             "only; auto (default): a margin that follows the host's sleep overshoot")
    parser.add_argument("--quiet", action="store_true", help="no live status line")


def _spin(text: str) -> int | None:
    if text == "auto":
        return None
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError("the spin margin is a number of microseconds >= 0, or auto")
    return value


def _status_line(node: Node) -> str:
    st = node.scheduler.stats
    p50 = float(np.median(st.periods_ns)) * 1e-6 if st.periods_ns else 0.0
    return (f"cycle p50 {p50:6.3f} ms max {st.max_period_ns * 1e-6:7.3f} ms | overruns {st.overruns} | "
            f"frames {node.frames_sent} | send errors {node.send_errors} | base 0x{node.frames.base_id:03X}")


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="vimu: %(message)s", stream=sys.stderr)
    try:
        source = make_source(args)
    except (VimuError, OSError) as exc:
        print(f"vimu run: error: {exc}", file=sys.stderr)
        return 2
    try:
        bus, choice = open_from_args(args)
    except VimuError as exc:
        print(f"vimu run: error: {exc}", file=sys.stderr)
        return 2
    print(f"vimu run: bus {choice.describe()}", flush=True)
    stop = {"flag": False}

    def _on_signal(signum: int, frame: object) -> None:
        stop["flag"] = True

    old = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    port: dict[str, can.BusABC | None] = {"bus": bus}
    try:
        spin = None if args.spin_us is None else args.spin_us * 1000
        clock = VirtualClock() if args.virtual_time else RealClock(spin_ns=spin)
        noise = Bmi160Noise.none() if args.no_noise else None
        board = SensorBoard.default(np.random.default_rng(args.seed), noise,
                                    field_ned=None if args.mag_field is None else np.array(args.mag_field),
                                    gps_lean_degraded=args.gps_degraded, gps_sigma=0.0 if args.no_noise else 0.1,
                                    mag_sigma=0.0 if args.no_noise else 0.3)
        node = Node(clock, port=bus, store=NvStore(args.config_store), scenario=source, seed=args.seed,
                    board=board)
        tty = sys.stderr.isatty()
        last = {"t": time.monotonic()}

        def _on_cycle(_: Scheduler) -> None:
            now = time.monotonic()
            if not args.quiet and now - last["t"] >= STATUS_EVERY_S:
                last["t"] = now
                line = _status_line(node)
                sys.stderr.write(("\r" + line + "\x1b[K") if tty else line + "\n")
                sys.stderr.flush()

        node.scheduler.on_cycle = _on_cycle

        def _on_bitrate(bitrate: int) -> None:
            if choice.interface in NO_BITRATE_INTERFACES:
                logging.getLogger("vimu.node").info(
                    "the %s interface has no bit rate of its own: the bus stays as it is", choice.interface)
                return
            if port["bus"] is not None:
                port["bus"].shutdown()
            choice.options["bitrate"] = bitrate
            try:
                port["bus"] = open_bus(choice)
            except VimuError as exc:
                logging.getLogger("vimu.node").error("%s", exc)
                port["bus"] = None
            node.attach(port["bus"])

        node.on_bitrate_change = _on_bitrate
        node.run(duration_s=args.duration, should_stop=lambda: stop["flag"])
        if tty and not args.quiet:
            sys.stderr.write("\n")
        print(f"vimu run: stopped after {node.scheduler.stats.cycles} cycles; {_status_line(node)}",
              file=sys.stderr, flush=True)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        if port["bus"] is not None:
            port["bus"].shutdown()
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m firmware_sim", description="Run the virtual IMU node.")
    add_arguments(parser)
    return run(parser.parse_args(argv))
