"""``vimu config``: configure the node over 0x0E5, as the vendor tool does.

Exit codes: 0 done; 1 the node answered NACK or did not answer; 2 bad input (nothing sent) or no bus.
"""
from __future__ import annotations

import argparse
import json
import sys

from firmware_sim import params
from firmware_sim.bus import add_bus_arguments, open_from_args
from firmware_sim.errors import ConfigError, NackError, ProtocolError, VimuError
from hil.client import DEFAULT_TIMEOUT_S, ConfigClient

ACTIONS = ("unlock", "lock", "save", "defaults", "reset", "zero", "identify")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("config", help="read and write the node's configuration on 0x0E5", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter,
                       epilog="parameters: " + ", ".join(f"{q.name} ({q.describe_range()})" for q in params.PARAMS))
    add_bus_arguments(p)
    p.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S, help="seconds to wait for each response")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    ops = p.add_subparsers(dest="op", required=True, metavar="OP")
    for name in ACTIONS:
        ops.add_parser(name, help=f"{name} (the node's {name.capitalize()} command)")
    pin = ops.add_parser("zero-pin", help="ground the emulated zero-offset input pin for a moment (no unlock: "
                                           "it is a wire, not a command; sends SIM_Pins)")
    pin.add_argument("--hold", type=float, default=0.1, metavar="S", help="seconds to hold it grounded")
    g = ops.add_parser("get", help="read a parameter")
    g.add_argument("name", choices=list(params.BY_NAME))
    s = ops.add_parser("set", help="write a parameter (unlocks first)")
    s.add_argument("name", choices=list(params.BY_NAME))
    s.add_argument("value", help="value in human units: 8g, 250, 500k, 0x200, 20.25, cf")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    raw_value = None
    if args.op == "set":
        try:
            raw_value = params.get(args.name).parse(args.value)
        except ConfigError as exc:
            print(f"vimu config: error: {exc}", file=sys.stderr)
            return 2
    try:
        bus, choice = open_from_args(args)
    except VimuError as exc:
        print(f"vimu config: error: {exc}", file=sys.stderr)
        return 2
    print(f"vimu config: bus {choice.describe()}", file=sys.stderr, flush=True)
    try:
        client = ConfigClient(bus, timeout=args.timeout)
        result: dict[str, object] = {"op": args.op}
        if args.op in ("get", "set"):
            p = params.get(args.name)
            raw = client.get_raw(p.name) if args.op == "get" else client.set_raw(p.name, int(raw_value or 0))
            result.update(name=p.name, raw=raw, value=p.from_raw(raw), text=p.format_raw(raw))
            line = f"{p.name} = {p.format_raw(raw)}"
            if args.op == "set" and p.effect == "reset":
                line += " (takes effect after reset)"
        elif args.op == "zero-pin":
            client.press_zero_input(args.hold)
            line = f"zero input grounded for {args.hold:g} s"
        elif args.op == "identify":
            ident = client.identify()
            result.update(ident)
            line = (f"vimu firmware {ident['FwMajor']}.{ident['FwMinor']}.{ident['FwPatch']}, "
                    f"hardware rev {ident['HwRevision']}, protocol {ident['ProtocolVersion']}")
        else:
            if args.op in ("save", "defaults", "zero"):
                client.unlock()
            getattr(client, args.op)()
            line = f"{args.op}: ACK"
        print(json.dumps(result) if args.json else line)
        return 0
    except NackError as exc:
        print(f"vimu config: {exc}", file=sys.stderr)
        return 1
    except ProtocolError as exc:
        print(f"vimu config: error: {exc}", file=sys.stderr)
        return 1
    finally:
        bus.shutdown()
