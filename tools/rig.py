"""``vimu rig``: the HIL stepper rig as a bus node (thesis 4.2.4): the motor, the 3D-printed support with the IMU on
its shaft, and the Arduino that counts the steps and reports the shaft angle (``RIG_State``, 100 Hz). It obeys
``RIG_Command`` (``vimu send RIG_Command RigCommand=start``; ``vimu hil`` sends them): stop, start, rewind, select.

    vimu rig [--profile FILE ...] [--seed N] [--amplitude DEG] [--sweeps N] [--rate DPS] [--dwell S] [--ripple R]
             [--autostart] [--loop] [--duration S] [-i IF -c CH -b BR]

Without ``--profile`` it runs the stepper scenario's seeded sweeps (0 -> +A -> -A -> 0, 3 times; the same motion as
``vimu simulate --scenario stepper --seed N``); ``--profile`` gives step lists (rows of ``angle_deg rate_dps
dwell_s``), profile 0, 1, ... in the order given. It waits for a start command unless ``--autostart``; a profile
runs once and ends (``--loop``: again and again). Exit codes: 0 stopped (Ctrl-C, --duration); 2 bad input or no bus.
"""
from __future__ import annotations

import argparse
import logging
import sys

from vimu.tools import argtypes
from vimu.tools.busargs import add_bus_arguments
from vimu.firmware_sim.clock import RealClock, freeze_heap
from vimu.firmware_sim.scenarios.stepper import StepListError
from vimu.hil.rigs import StepperRig, stepper_profiles
from vimu.tools.canutils import BadInput
from vimu.tools.common import open_bus_of, until_signal

PROG = "rig"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("rig", help="the HIL stepper rig on the bus (RIG_State at 100 Hz, RIG_Command)",
                       description=__doc__, formatter_class=argtypes.RawDescriptionHelpFormatter)
    add_bus_arguments(p)
    add_profile_arguments(p)
    p.add_argument("--autostart", action="store_true", help="run the profile at once (default: wait for start)")
    p.add_argument("--loop", action="store_true", help="repeat the profile (default: run it once, then hold)")
    p.add_argument("--duration", type=argtypes.positive_seconds, metavar="S", help="stop after S seconds")
    p.set_defaults(func=main)


def add_profile_arguments(p: argparse.ArgumentParser) -> None:
    """The rig's motion: step lists or the seeded sweeps (shared with ``vimu hil``)."""
    p.add_argument("--profile", action="append", default=[], metavar="FILE",
                   help="a step list: rows of angle_deg rate_dps dwell_s (repeatable: profiles 0, 1, ...)")
    p.add_argument("--seed", type=argtypes.seed, default=0, help="seed of the sweeps' rates, >= 0")
    p.add_argument("--amplitude", type=float, default=45.0, metavar="DEG",
                   help="the sweeps' amplitude (default 45 deg)")
    p.add_argument("--sweeps", type=argtypes.count(1), default=3, metavar="N", help="how many sweeps (default 3)")
    p.add_argument("--rate", type=float, default=None, metavar="DPS",
                   help="the sweeps' rate (default: 20-30 deg/s drawn from the seed)")
    p.add_argument("--dwell", type=float, default=4.0, metavar="S", help="the dwell at each end point (default 4 s)")
    p.add_argument("--ripple", type=float, default=0.3, metavar="R",
                   help="the microstep ripple of the rotor's rate, 0..1 (default 0.3)")


def profiles_from_args(args: argparse.Namespace) -> list:  # type: ignore[type-arg]
    opts = {"ripple": args.ripple}
    if not args.profile:
        opts.update(amplitude_deg=args.amplitude, sweeps=args.sweeps, dwell_s=args.dwell)
        if args.rate is not None:
            opts["rate_dps"] = args.rate
    return stepper_profiles(args.seed, args.profile, **opts)


def main(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="vimu: %(message)s", stream=sys.stderr)
    try:
        profiles = profiles_from_args(args)
    except (StepListError, ValueError) as exc:
        raise BadInput(str(exc)) from None
    bus, _ = open_bus_of(args, PROG)
    with until_signal() as stopped:
        try:
            rig = StepperRig(bus, RealClock(), profiles, autostart=args.autostart, loop=args.loop)
            for i, p in enumerate(profiles):
                what = f"step list {args.profile[i]}" if args.profile else \
                    f"sweeps +-{p.amplitude_deg:g} deg at {', '.join(f'{r:.1f}' for r in p.rates_dps)} deg/s"
                print(f"vimu {PROG}: profile {i}: {what}, {p.duration:.1f} s", file=sys.stderr, flush=True)
            print(f"vimu {PROG}: " + ("running" if args.autostart else "waiting for RIG_Command start"),
                  file=sys.stderr, flush=True)
            until = None if args.duration is None else rig.clock.now_ns() + int(args.duration * 1e9)
            freeze_heap()
            rig.scheduler.run(until_ns=until, should_stop=stopped)
            print(f"vimu {PROG}: stopped: {rig.sent} frames sent, {rig.commands} commands, profile {rig.index} at "
                  f"{rig.t:.2f} s" + (" (done)" if rig.done else ""), file=sys.stderr, flush=True)
        finally:
            bus.shutdown()
    return 0
