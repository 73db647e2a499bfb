"""``vimu config``: configure the node over 0x0E5, as the vendor tool does.

    vimu config list                         every parameter: value read from the node, unit, range, the default
                                             of the node's build (Identify's HwRevision)
    vimu config get accel-range              vimu config set accel-range 8g   (writes unlock first by themselves)
    vimu config zero | save | defaults | reset | identify | unlock | lock
    vimu config set-key NEW [--key OLD]      a new unlock key (unlocks with the old one, then Save)
    vimu config zero-pin                     ground the emulated zero-offset input for a moment
    vimu config mag-offset -60 -40 -60       the hard-iron offsets, uT
    vimu config tempcomp load FILE           coefficients from `vimu calibrate temp --json` or a CSV
                                             (quantity,range,axis,coef,value)
    vimu config tempcomp list [--all]        the coefficients of the active ranges (--all: every range)
    vimu config tempcomp get accel 8 x A     one coefficient
    vimu config export FILE.toml             the saved parameters (not mode), zero offsets and coefficients in
                                             one TOML file
    vimu config import FILE.toml [--save]    the vendor tool's configuration-file workflow

Exit codes: 0 done; 1 the node answered NACK (printed in words); 2 bad input (checked before anything is sent) or
no bus; 3 no node answered (within --timeout).
"""
from __future__ import annotations

import argparse
import csv
import difflib
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

from vimu.firmware_sim import params
from vimu.tools import argtypes
from vimu.firmware_sim.config import Config, valid_key
from vimu.firmware_sim.protocol import UNLOCK_KEY
from vimu.tools.busargs import add_bus_arguments
from vimu.firmware_sim.configfile import EXPORT_FORMAT, TcRow, read_export, tc_row as _tc_row
from vimu.firmware_sim.errors import ConfigError, NackError, ProtocolError, ResponseTimeoutError
from vimu.firmware_sim.store import write_atomically
from vimu.firmware_sim.params import TC_AXES, TC_COEFS, TC_QUANTITIES, TC_RANGES
from vimu.hil.client import DEFAULT_TIMEOUT_S, ConfigClient
from vimu.tools.common import NO_NODE, open_bus_of

ACTIONS = ("unlock", "lock", "save", "defaults", "reset", "zero", "identify")
WRITES = ("save", "defaults", "zero")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("config", help="read and write the node's configuration on 0x0E5", description=__doc__,
                       formatter_class=argtypes.RawDescriptionHelpFormatter,
                       epilog="parameters: " + ", ".join(f"{q.name} ({q.describe_range()})" for q in params.PARAMS))
    add_bus_arguments(p)
    p.add_argument("--timeout", type=argtypes.positive_seconds, default=DEFAULT_TIMEOUT_S,
                   help="seconds to wait for each response")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--key", type=_key, default=UNLOCK_KEY, metavar="KEY",
                   help="the node's unlock key for the writes (default the factory key 0x554D4956)")
    ops = p.add_subparsers(dest="op", required=True, metavar="OP")
    for name in ACTIONS:
        ops.add_parser(name, help=f"the node's {name.capitalize()} command")
    ops.add_parser("list", help="every parameter with its value on the node, unit, range and default")
    pin = ops.add_parser("zero-pin", help="ground the emulated zero-offset input pin for a moment (no unlock: "
                                           "it is a wire, not a command; sends SIM_Pins)")
    pin.add_argument("--hold", type=argtypes.positive_seconds, default=0.1, metavar="S",
                     help="seconds to hold it grounded")
    g = ops.add_parser("get", help="read a parameter")
    g.add_argument("name", metavar="NAME", help="a parameter (vimu config list shows them)")
    s = ops.add_parser("set", help="write a parameter (unlocks first)")
    s.add_argument("name", metavar="NAME", help="a parameter (vimu config list shows them)")
    s.add_argument("value", help="value in human units: 8g, 250, 500k, 0x200, 20.25, cf")
    m = ops.add_parser("mag-offset", help="write the magnetometer hard-iron offsets (uT)")
    for axis in "xyz":
        m.add_argument(axis, metavar=axis.upper(), help=f"mag-offset-{axis}, uT (e.g. -60.5)")
    tc = ops.add_parser("tempcomp", help="temperature compensation coefficients (eq. 3.15): load, list, get")
    tc_ops = tc.add_subparsers(dest="tc_op", required=True, metavar="ACTION")
    tc_load = tc_ops.add_parser("load", help="write coefficients from a file (vimu calibrate temp --json, or CSV)")
    tc_load.add_argument("file", type=Path, metavar="FILE",
                         help="the JSON of vimu calibrate temp --json, or a CSV quantity,range,axis,coef,value")
    tc_list = tc_ops.add_parser("list", help="read the coefficients of the active ranges")
    tc_list.add_argument("--all", action="store_true", help="every range, not only the active ones")
    tc_get = tc_ops.add_parser("get", help="read one coefficient")
    tc_get.add_argument("quantity", choices=TC_QUANTITIES, help="accel or gyro")
    tc_get.add_argument("range", help="the range: 2, 4, 8, 16 (g) or 125 ... 2000 (deg/s)")
    tc_get.add_argument("axis", choices=TC_AXES, help="x, y or z")
    tc_get.add_argument("coef", choices=TC_COEFS, help="the coefficient of eq. 3.15: A, B, C or D")
    e = ops.add_parser("export", help="read every parameter and coefficient into a TOML file")
    e.add_argument("file", type=Path, metavar="FILE.toml", help="the TOML file to write (replaced atomically)")
    k = ops.add_parser("set-key", help="a new unlock key: unlock with --key, SetKey, Save (written only unlocked)")
    k.add_argument("new_key", type=_key, metavar="NEW", help="the new key, 32 bits (0x12345678), not 0 or 0xFFFFFFFF")
    i = ops.add_parser("import", help="write every parameter and coefficient of a TOML file")
    i.add_argument("file", type=Path, metavar="FILE.toml", help="a file vimu config export wrote")
    i.add_argument("--save", action="store_true", help="save to non-volatile memory afterwards")
    # the options may come after the operation too, as people type them: vimu config get rate -c vcan1 --json
    leaves = [sp for name, sp in ops.choices.items() if name != "tempcomp"] + list(tc_ops.choices.values())
    for leaf in leaves:
        add_bus_arguments(leaf, again=True)
        leaf.add_argument("--timeout", type=argtypes.positive_seconds, default=argparse.SUPPRESS,
                          help="seconds to wait for each response")
        leaf.add_argument("--json", action="store_true", default=argparse.SUPPRESS, help="print the result as JSON")
        leaf.add_argument("--key", type=_key, default=argparse.SUPPRESS, metavar="KEY", help="the node's unlock key")
    p.set_defaults(func=main)


def _key(text: str) -> int:
    try:
        value = int(text, 0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a 32-bit key (e.g. 0x12345678)") from None
    if not valid_key(value):
        raise argparse.ArgumentTypeError(f"{text}: a key is 1..0xFFFFFFFE")
    return value


# --- files (checked completely before anything is sent) ------------------------------------------------------------
def read_tempcomp(path: Path) -> list[TcRow]:
    """Rows from `vimu calibrate temp --json` output (its "uploads") or a CSV quantity,range,axis,coef,value."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"cannot read {path}: {exc.strerror or exc}") from None
    if text.lstrip().startswith("{"):
        try:
            uploads = json.loads(text)["uploads"]
            return [_tc_row(u["quantity"], u["range"], u["axis"], u["coef"], u["value"], f"{path} entry {k + 1}")
                    for k, u in enumerate(uploads)]
        except (json.JSONDecodeError, KeyError, TypeError) as exc:
            raise ConfigError(f"{path}: not the JSON of `vimu calibrate temp --json` ({exc})") from None
    rows = list(csv.DictReader(text.splitlines()))
    need = {"quantity", "range", "axis", "coef", "value"}
    if not rows or not need <= set(rows[0]):
        raise ConfigError(f"{path}: expected a CSV header with {', '.join(sorted(need))}")
    return [_tc_row(r["quantity"], r["range"], r["axis"], r["coef"], r["value"], f"{path} line {k + 2}")
            for k, r in enumerate(rows)]


def f32(value: float) -> float:
    """A float32 from the bus in its shortest form (0.1, not 0.10000000149011612): the same float32 when written
    back, and what a person reads."""
    import numpy as np  # only the export needs it: `vimu config get/set` start without numpy

    return float(str(np.float32(value)))


def write_export(path: Path, values: dict[str, int], tc: dict[tuple[str, int, str, str], float],
                 ident: dict[str, int], zero: dict[tuple[str, str], float] | None = None) -> None:
    """Write the export file atomically: a temporary file beside it, renamed over it when complete, so that a
    failure never leaves a partial or empty file (nor touches an existing one)."""
    import tomli_w

    doc: dict[str, Any] = {
        "format": EXPORT_FORMAT,
        "node": {"firmware": f"{ident['FwMajor']}.{ident['FwMinor']}.{ident['FwPatch']}",
                 "hardware": ident["HwRevision"], **_build_name(ident["HwRevision"]),
                 "exported": time.strftime("%Y-%m-%dT%H:%M:%S")},
        "params": {name: params.get(name).format_raw(raw).replace(" ", "") for name, raw in values.items()},
    }
    if zero is not None:
        doc["zero"] = {q: [f32(zero[(q, a)]) for a in TC_AXES] for q in TC_QUANTITIES}
    doc["tempcomp"] = {q: {str(r): {a: [f32(tc[(q, r, a, c)]) for c in TC_COEFS] for a in TC_AXES}
                           for r in TC_RANGES[q]} for q in TC_QUANTITIES}
    text = "# vimu node configuration (vimu config export); vimu config import restores it\n" + tomli_w.dumps(doc)
    write_atomically(path, text.encode("utf-8"))


def _build_name(revision: int) -> dict[str, str]:
    """``{"build": name}`` of the firmware build answering ``revision`` (nothing for an unknown one)."""
    from vimu.firmware_sim import mcu

    build = mcu.by_hw_revision(revision)
    return {} if build is None else {"build": build.name}


# --- the command ---------------------------------------------------------------------------------------------------
def counted(n: int, noun: str) -> str:
    """``1 parameter``, ``2 parameters``."""
    return f"{n} {noun}{'' if n == 1 else 's'}"


def parameter(name: str) -> params.Param:
    """The parameter called ``name``; an unknown name is a ConfigError with the closest names."""
    p = params.BY_NAME.get(name)
    if p is not None:
        return p
    close = difflib.get_close_matches(name, list(params.BY_NAME), n=3, cutoff=0.5)
    hint = f"; did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
    raise ConfigError(f"no parameter {name!r}{hint} (vimu config list shows them all)")


def _prepare(args: argparse.Namespace) -> Any:
    """Everything that can be checked without the node; raises ConfigError."""
    if args.op == "get":
        return parameter(args.name)
    if args.op == "set":
        return parameter(args.name).parse(args.value)
    if args.op == "mag-offset":
        return [params.get(f"mag-offset-{a}").parse(v) for a, v in zip("xyz", (args.x, args.y, args.z))]
    if args.op == "tempcomp" and args.tc_op == "load":
        return read_tempcomp(args.file)
    if args.op == "tempcomp" and args.tc_op == "get":
        row = _tc_row(args.quantity, args.range, args.axis, args.coef, 0.0, "tempcomp get")
        return row[:4]
    if args.op == "import":
        return read_export(args.file)
    if args.op == "export":
        directory = args.file.resolve().parent
        if args.file.is_dir():
            raise ConfigError(f"cannot write {args.file}: it is a directory")
        if args.file.suffix.lower() != ".toml":
            raise ConfigError(f"cannot write {args.file}: an export is a TOML file (what vimu config import and "
                              f"vimu run --config read); name it {args.file.with_suffix('.toml').name}")
        if not directory.is_dir():
            raise ConfigError(f"cannot write {args.file}: no directory {args.file.parent}")
        if not os.access(directory, os.W_OK):
            raise ConfigError(f"cannot write {args.file}: {args.file.parent} is not writable")
    return None


def main(args: argparse.Namespace) -> int:
    prepared = _prepare(args)  # a ConfigError: one line, exit 2 (vimu.tools.cli)
    bus, choice = open_bus_of(args, "config")
    try:
        client = ConfigClient(bus, timeout=args.timeout, key=args.key)
        result, line = _run(client, args, prepared)
        print(json.dumps(result) if args.json else line)
        return 0
    except NackError as exc:
        print(f"vimu config: {exc}", file=sys.stderr)
        return 1
    except ProtocolError as exc:
        print(f"vimu config: error: {exc}", file=sys.stderr)
        return NO_NODE if isinstance(exc, ResponseTimeoutError) else 1
    finally:
        bus.shutdown()


def _run(client: ConfigClient, args: argparse.Namespace, prepared: Any) -> tuple[Any, str]:
    op = args.op
    if op == "set-key":
        client.set_key(args.new_key)
        client.save()
        return {"op": op, "saved": True}, "unlock key changed and saved (the old one no longer unlocks)"
    if op in ("get", "set"):
        p = parameter(args.name)
        raw = client.get_raw(p.name) if op == "get" else client.set_raw(p.name, int(prepared))
        line = f"{p.name} = {p.format_raw(raw)}"
        if op == "set" and p.effect == "reset":
            line += " (takes effect after reset)"
        return {"op": op, "name": p.name, "raw": raw, "value": p.from_raw(raw), "text": p.format_raw(raw)}, line
    if op == "list":
        build, defaults = build_defaults(client)
        param_rows: list[dict[str, Any]] = []
        for p in params.PARAMS:
            raw = client.get_raw(p.name)
            param_rows.append({"name": p.name, "value": p.from_raw(raw), "text": p.format_raw(raw), "unit": p.unit,
                               "range": p.describe_range(), "default": p.format_raw(defaults.raw[p.signal]),
                               "effect": p.effect, "saved": p.persist})
        width = max(len(r["name"]) for r in param_rows)
        head = "default" if build is None else f"default ({build})"
        lines = [f"{'parameter':<{width}}  {'value':<12} {head:<12} range"]
        lines += [f"{r['name']:<{width}}  {r['text']:<12} {r['default']:<12} {r['range']}"
                  + (" (after reset)" if r["effect"] == "reset" else "") + ("" if r["saved"] else " (RAM only)")
                  for r in param_rows]
        zero = _read_zero(client)
        lines.append("zero offsets (Zero command; subtracted from the readings):")
        for q, unit in (("accel", "g"), ("gyro", "deg/s")):
            lines.append(f"  {q:<5} " + ", ".join(f"{a} {zero[(q, a)]:+.6g}" for a in TC_AXES) + f" {unit}")
        ranges: dict[str, Any] = {"accel": int(params.get("accel-range").from_raw(client.get_raw("accel-range"))),
                                  "gyro": int(params.get("gyro-range").from_raw(client.get_raw("gyro-range")))}
        tc = _read_tc(client, ranges)
        lines.append("temperature compensation, active ranges (Comp(T) = A T^3 + B T^2 + C T + D, T in degC):")
        lines += _tc_lines(tc)
        doc = {"build": build, "params": param_rows,
               "zero": {q: [f32(zero[(q, a)]) for a in TC_AXES] for q in TC_QUANTITIES},
               "tempcomp": _tc_json(tc)}
        return doc, "\n".join(lines)
    if op == "mag-offset":
        client.unlock()
        got = [client.set_raw(f"mag-offset-{a}", raw, unlock=False) for a, raw in zip("xyz", prepared)]
        vals = [params.get(f"mag-offset-{a}").from_raw(r) for a, r in zip("xyz", got)]
        return {"op": op, "uT": vals}, "mag-offset = " + ", ".join(f"{v:g}" for v in vals) + " uT"
    if op == "tempcomp" and args.tc_op == "load":
        n = _write_tempcomp(client, prepared)
        return ({"op": "tempcomp load", "coefficients": n},
                f"tempcomp: {counted(n, 'coefficient')} written (save to keep them)")
    if op == "tempcomp" and args.tc_op == "get":
        q, r, a, c = prepared
        value = f32(client.tc_get(q, r, a, c))
        return ({"op": "tempcomp get", "quantity": q, "range": r, "axis": a, "coef": c, "value": value},
                f"tempcomp {q} {r} {a} {c} = {value!r}")
    if op == "tempcomp" and args.tc_op == "list":
        if args.all:
            ranges = dict(TC_RANGES)
        else:
            ranges = {"accel": int(params.get("accel-range").from_raw(client.get_raw("accel-range"))),
                      "gyro": int(params.get("gyro-range").from_raw(client.get_raw("gyro-range")))}
        tc = _read_tc(client, ranges)
        head = "Comp(T) = A T^3 + B T^2 + C T + D, T in degC; g/degC^n (accel), deg/s/degC^n (gyro)"
        return {"op": "tempcomp list", "tempcomp": _tc_json(tc)}, "\n".join([head] + _tc_lines(tc))
    if op == "export":
        # the saved state only: a RAM-only parameter (mode) imported later would switch the node's input away
        values = {p.name: client.get_raw(p.name) for p in params.PARAMS if p.persist}
        zero = _read_zero(client)
        tc = _read_tc(client, dict(TC_RANGES))
        write_export(args.file, values, tc, client.identify(), zero)
        return ({"op": "export", "file": str(args.file), "params": len(values), "zero_offsets": len(zero),
                 "coefficients": len(tc)},
                f"exported {counted(len(values), 'parameter')}, {counted(len(zero), 'zero offset')} and "
                f"{counted(len(tc), 'coefficient')} to "
                f"{args.file}")
    if op == "import":
        raw, rows, zero = prepared
        client.unlock()
        for name, value in raw.items():
            client.set_raw(name, value, unlock=False)
        for (q, a), v in zero.items():
            client.zero_set(q, a, v, unlock=False)
        n = _write_tempcomp(client, rows)
        if args.save:
            client.unlock()
            client.save()
        return ({"op": "import", "params": len(raw), "zero_offsets": len(zero), "coefficients": n,
                 "saved": bool(args.save)},
                f"imported {counted(len(raw), 'parameter')}, {counted(len(zero), 'zero offset')} and "
                f"{counted(n, 'coefficient')}"
                + (", saved" if args.save else " (not saved: add --save)"))
    if op == "zero-pin":
        client.press_zero_input(args.hold)
        return {"op": op, "hold_s": args.hold}, f"zero input grounded for {args.hold:g} s"
    if op == "identify":
        ident = client.identify()
        choices = client.frames.message("IMU_Config").get_signal_by_name("HwRevision").choices
        mcu = str(choices.get(ident["HwRevision"], "unknown")) if choices else "unknown"
        return ({"op": op, **ident, "mcu": mcu},
                f"vimu firmware {ident['FwMajor']}.{ident['FwMinor']}.{ident['FwPatch']}, hardware rev "
                f"{ident['HwRevision']} ({mcu}), protocol {ident['ProtocolVersion']}")
    if op in WRITES:
        client.unlock()
    getattr(client, op)()
    return {"op": op}, f"{op}: ACK"


def build_defaults(client: ConfigClient) -> tuple[str | None, Config]:
    """The node's firmware build (from Identify's HwRevision) and that build's defaults (a dsPIC build's differ
    from the parameter table's); a build this emulator does not know: None and the table's."""
    from vimu.firmware_sim import mcu

    build = mcu.by_hw_revision(client.identify()["HwRevision"])
    return (None, Config()) if build is None else (build.name, build.config())


def _read_zero(client: ConfigClient) -> dict[tuple[str, str], float]:
    return {(q, a): client.zero_get(q, a) for q in TC_QUANTITIES for a in TC_AXES}


def _read_tc(client: ConfigClient, ranges: dict[str, Any]) -> dict[tuple[str, int, str, str], float]:
    """The coefficients of ``ranges`` (quantity -> one range value or a sequence of them)."""
    out = {}
    for q in TC_QUANTITIES:
        rs = ranges[q] if isinstance(ranges[q], (list, tuple)) else (ranges[q],)
        for r in rs:
            for a in TC_AXES:
                for c in TC_COEFS:
                    out[(q, int(r), a, c)] = client.tc_get(q, int(r), a, c)
    return out


def _tc_lines(tc: dict[tuple[str, int, str, str], float]) -> list[str]:
    keys = sorted({(q, r, a) for q, r, a, _ in tc}, key=lambda k: (TC_QUANTITIES.index(k[0]), k[1], k[2]))
    unit = {"accel": "g", "gyro": "dps"}
    return [f"  {q:<5} {str(r) + unit[q]:<7} {a}  " + "  ".join(f"{c} {f32(tc[(q, r, a, c)]):+.7g}" for c in TC_COEFS)
            for q, r, a in keys]


def _tc_json(tc: dict[tuple[str, int, str, str], float]) -> dict[str, dict[str, dict[str, list[float]]]]:
    out: dict[str, dict[str, dict[str, list[float]]]] = {}
    for (q, r, a, c), v in tc.items():
        out.setdefault(q, {}).setdefault(str(r), {}).setdefault(a, [0.0] * len(TC_COEFS))[TC_COEFS.index(c)] = f32(v)
    return out


def _write_tempcomp(client: ConfigClient, rows: list[TcRow]) -> int:
    client.unlock()
    for k, (q, r, a, c, v) in enumerate(rows):
        if k and k % 40 == 0:
            client.unlock()  # keep the lock timer fresh on long uploads
        client.tc_set(q, r, a, c, v, unlock=False)
    return len(rows)
