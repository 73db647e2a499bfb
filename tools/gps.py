"""``vimu gps``: the HIL GPS node (thesis 4.2.4: a lab has no sky, so the velocities come from the motion plus
noise): a ``GPS_Velocity`` fix every 100 ms, from the rig's motion as its ``RIG_State`` frames tell it (default) or
from a scenario run on the node's own clock.

    vimu gps [--scenario NAME] [--seed N] [--sigma M/S] [--dropout P] [--outage T0:DUR ...]
             [--degraded T0:DUR:FACTOR ...] [--lever-arm X,Y,Z] [--duration S] [-i IF -c CH -b BR]

The noise is the board's GPS model's with the same ``--seed`` (its own stream): a HIL run draws the very fixes a
SIL run of the same seed does. ``--outage`` gives windows without a fix (GpsFix 0: the frame still comes),
``--degraded`` windows with the noise times FACTOR (GpsFix 2), ``--dropout`` the probability a fix is lost. Times in
seconds of the node's clock (from its start). Exit codes: 0 stopped; 2 bad input or no bus.
"""
from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable

from vimu.firmware_sim import scenarios
from vimu.tools import argtypes
from vimu.tools.busargs import add_bus_arguments
from vimu.firmware_sim.clock import RealClock, freeze_heap
from vimu.hil.rigs import GpsNode, GpsWindows
from vimu.tools.canutils import BadInput
from vimu.tools.common import open_bus_of, until_signal

PROG = "gps"


def _window(parts: int) -> Callable[[str], tuple[float, ...]]:
    def parse(text: str) -> tuple[float, ...]:
        try:
            values = tuple(float(v) for v in text.split(":"))
        except ValueError:
            values = ()
        if len(values) != parts or values[0] < 0 or values[1] <= 0 or (parts == 3 and values[2] < 1):
            raise argparse.ArgumentTypeError(f"{text!r}: " + ("T0:DUR (s, DUR > 0)" if parts == 2
                                                              else "T0:DUR:FACTOR (s, DUR > 0, FACTOR >= 1)"))
        return values
    return parse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("gps", help="the HIL GPS node on the bus (GPS_Velocity at 10 Hz from the rig's motion)",
                       description=__doc__, formatter_class=argtypes.RawDescriptionHelpFormatter)
    add_bus_arguments(p)
    add_gps_arguments(p)
    p.add_argument("--scenario", choices=scenarios.NAMES, help="a scenario's motion instead of the rig's frames")
    p.add_argument("--seed", type=argtypes.seed, default=0, help="seed of the noise (and of --scenario), >= 0")
    p.add_argument("--duration", type=argtypes.positive_seconds, metavar="S", help="stop after S seconds")
    p.set_defaults(func=main)


def add_gps_arguments(p: argparse.ArgumentParser) -> None:
    """The GPS node's noise and faults (shared with ``vimu hil``, which prefixes nothing: --seed is the run's)."""
    p.add_argument("--sigma", type=float, default=0.1, metavar="M/S", help="velocity noise per axis (default 0.1 m/s)")
    p.add_argument("--dropout", type=float, default=0.0, metavar="P", help="probability a fix is lost (default 0)")
    p.add_argument("--outage", action="append", default=[], type=_window(2), metavar="T0:DUR",
                   help="no fix from T0 for DUR seconds (repeatable)")
    p.add_argument("--degraded", action="append", default=[], type=_window(3), metavar="T0:DUR:FACTOR",
                   help="the noise times FACTOR from T0 for DUR seconds (repeatable)")
    p.add_argument("--lever-arm", type=argtypes.vector(3, "numbers X,Y,Z"), default=(0.0, 0.0, 0.0),
                   metavar="X,Y,Z", help="the antenna's offset from the rotation axis, body axes, m (default 0)")


def windows(args: argparse.Namespace) -> GpsWindows:
    return GpsWindows([(a, a + d) for a, d in args.outage], [(a, a + d, k) for a, d, k in args.degraded])


def main(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="vimu: %(message)s", stream=sys.stderr)
    if not args.sigma >= 0.0 or not 0.0 <= args.dropout <= 1.0:
        raise BadInput("--sigma must be >= 0 and --dropout within 0..1")
    bus, _ = open_bus_of(args, PROG)
    with until_signal() as stopped:
        try:
            source = scenarios.make(args.scenario, seed=args.seed) if args.scenario else None
            node = GpsNode(bus, RealClock(), source, seed=args.seed, sigma=args.sigma, dropout=args.dropout,
                           windows=windows(args), lever_arm=tuple(args.lever_arm))
            print(f"vimu {PROG}: fixes at 10 Hz from " + (f"scenario {args.scenario}" if source is not None else
                                                          "the rig's RIG_State frames") +
                  f", noise {args.sigma:g} m/s, seed {args.seed}", file=sys.stderr, flush=True)
            until = None if args.duration is None else node.clock.now_ns() + int(args.duration * 1e9)
            freeze_heap()
            node.scheduler.run(until_ns=until, should_stop=stopped)
            print(f"vimu {PROG}: stopped: {node.sent} frames sent ({node.gps.fixes} fixes, {node.gps.lost} without)",
                  file=sys.stderr, flush=True)
        finally:
            bus.shutdown()
    return 0
