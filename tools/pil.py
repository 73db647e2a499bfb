"""``vimu pil``: processor in the loop over CAN (thesis 4.2.3, 4.3.3) against a running node.

    vimu run &                                              # the node (any bus)
    vimu pil --scenario sine --filter ekf-gps               # lockstep: one cycle per step, as fast as it goes
    vimu pil --scenario ride --filter ekf-gps-mag --realtime --duration 60 --out pil_ride

Sets the node's filter (``--filter``; without it the node keeps its own) and its PIL mode over 0x0E5, streams the
source's sensor readings as PIL frames (the registers the board's drivers read), collects the node's float32 states,
and runs the reference beside it (the same firmware code offline, float64, on exactly those frames). Reports per
angle the max and RMS deviation node vs reference, the steps sent / answered / lost / late, the node's filter-task
time per step, and the accuracy against the truth where the source has it; ``--out DIR`` writes pil.csv (per step),
pil.png (node and reference overlaid, and their difference) and pil.json. The node is left in normal mode.

Exit codes: 0 within ``--tolerance``; 1 the deviation exceeds it; 2 bad input or no bus; 3 no node answering
(within ``--timeout``); 130 Ctrl-C, 143 SIGTERM (stopped with one line and no verdict, the node back in normal mode).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from vimu.firmware_sim import filters, mcu
from vimu.tools import argtypes
from vimu.firmware_sim.assembly import WorldOptions, make_board, make_source
from vimu.tools.busargs import add_bus_arguments
from vimu.hil.pil import ANSWER_TIMEOUT_S, TOLERANCE, WINDOW, NoNodeError, PilSession
from vimu.hil.pilresult import plot, write_csv
from vimu.tools.canutils import BadInput
from vimu.tools.common import NO_NODE, add_out_argument, interruption, open_bus_of, sigterm_interrupts
from vimu.tools.nodeargs import add_source_arguments


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("pil", help="processor in the loop: stream a source to the node, compare with the model",
                       description=__doc__, formatter_class=argtypes.RawDescriptionHelpFormatter)
    add_bus_arguments(p)
    add_source_arguments(p, required=True)
    p.add_argument("--filter", choices=list(filters.CODES),
                   help="the filter the node runs (default: the one it runs now, as vimu config get filter says)")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument("--lockstep", dest="pacing", action="store_const", const="lockstep",
                      help="one node cycle per step frame, as fast as the host and the bus allow (default)")
    pace.add_argument("--realtime", dest="pacing", action="store_const", const="realtime",
                      help="the node on its own 10 ms tick, the host sending on a 10 ms grid")
    p.set_defaults(pacing="lockstep")
    p.add_argument("--duration", type=argtypes.positive_seconds, metavar="S",
                   help="seconds of the source (default: its nominal length)")
    p.add_argument("--tolerance", type=argtypes.positive_number, metavar="DEG",
                   help=f"largest node-vs-reference deviation accepted (default {TOLERANCE['lockstep']:g} deg "
                        f"lockstep, {TOLERANCE['realtime']:g} deg real time)")
    p.add_argument("--timeout", type=argtypes.positive_seconds, default=ANSWER_TIMEOUT_S, metavar="S",
                   help=f"no answer for this long: no node (default {ANSWER_TIMEOUT_S:g} s)")
    p.add_argument("--window", type=argtypes.count(1), default=WINDOW, metavar="N",
                   help=f"lockstep: steps in flight ahead of the node's answers (default {WINDOW})")
    p.add_argument("--max-rate", type=argtypes.positive_number, metavar="STEPS_PER_S",
                   help="lockstep: at most this many steps per second (default: as fast as it goes; 100 = real time)")
    p.add_argument("--mcu", choices=mcu.NAMES, default=None,
                   help="the processor the reference model emulates (its arithmetic; default: the node's, from its "
                        "Identify answer); a node on another one is reported")
    add_out_argument(p, "DIR", "write pil.csv, pil.png and pil.json there", type=Path)
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=main)


def _fig(value: float) -> float:
    """A figure for the report: 3 significant digits (deviations span 1e-7 .. 1e1 deg)."""
    return float(f"{value:.3g}") if math.isfinite(value) else value


def _rounded(doc: Any) -> Any:
    if isinstance(doc, float):
        return _fig(doc)
    if isinstance(doc, dict):
        return {k: _rounded(v) for k, v in doc.items()}
    return doc


def main(args: argparse.Namespace) -> int:
    # bad input raises BadInput: vimu.tools.cli prints it in one line and exits 2
    if args.out is not None and args.out.exists() and not args.out.is_dir():
        raise BadInput(f"--out {args.out}: not a directory")
    if args.out is not None and not args.out.resolve().parent.is_dir():
        raise BadInput(f"--out {args.out}: no directory {args.out.parent}")
    if args.out is not None:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            raise BadInput("--out writes a plot: it needs matplotlib (pip install 'vimu[plot]')") from None
    world = WorldOptions.of(args)
    source = make_source(world)
    from vimu.firmware_sim import kernels

    # the reference model starts on its numpy code when the kernels' cache is empty (compiled meanwhile)
    compiling = kernels.background()
    if compiling is not None:
        print(f"vimu pil: {compiling}", file=sys.stderr, flush=True)
    board = make_board(world)
    bus, choice = open_bus_of(args, "pil")
    bar = None
    answered = [0]
    duration = args.duration if args.duration is not None else (source.duration or 60.0)
    steps = int(round(duration * 100.0))

    def progress(n: int) -> None:
        answered[0] += n
        if bar is not None:
            bar.update(n)

    session = PilSession(bus, source, args.filter, args.pacing, seed=args.seed, board=board,
                         timeout=args.timeout, window=args.window,
                         max_rate=args.max_rate, mcu=args.mcu, tolerance=args.tolerance,
                         faults=[f for group in args.faults for f in group])
    tolerance = session.tolerance
    try:
        with sigterm_interrupts():
            if sys.stderr.isatty():
                from tqdm import tqdm

                bar = tqdm(total=steps, unit="step", desc=f"pil {args.pacing}", file=sys.stderr)
            result = session.run(duration, progress=progress)
    except NoNodeError as exc:
        print(f"vimu pil: error: {exc}", file=sys.stderr)
        return NO_NODE
    except KeyboardInterrupt as exc:  # Ctrl-C or SIGTERM: no verdict (1 would say "deviation too large")
        if bar is not None:
            bar.close()
            bar = None
        how, code = interruption(exc)
        node = {True: "the node is back in normal mode", False: "the node did not confirm its return to normal "
                "mode (vimu config set mode normal)", None: "no node had answered"}[session.restored]
        print(f"vimu pil: interrupted ({how}) after {answered[0]} of {session.planned or steps} steps answered: no "
              f"verdict; {node}", file=sys.stderr, flush=True)
        return code
    finally:
        if bar is not None:
            bar.close()
        bus.shutdown()
    name = f"telemetry {args.telemetry}" if args.telemetry is not None else f"scenario {args.scenario}"
    summary = _rounded(result.summary())
    dev = result.deviation()
    ok = session.verdict(result) is None
    summary.update({"source": name, "tolerance_deg": tolerance, "within_tolerance": ok, "mcu": session.mcu,
                    "node_mcu": session.node_mcu})
    rate = float(session.config.value("rate")) if session.config is not None else 100.0
    behind = args.pacing == "realtime" and result.steps_per_s < 0.98 * rate
    if args.pacing == "realtime":
        summary["host_kept_real_time"] = not behind
    if args.out is not None:
        args.out.mkdir(exist_ok=True)
        write_csv(args.out / "pil.csv", result)
        plot(args.out / "pil.png", result, f"PIL {args.pacing}: {session.filter_name} on {name}")
        (args.out / "pil.json").write_text(json.dumps(summary, indent=1) + "\n")
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"PIL {args.pacing}, {session.filter_name} on {name}: {result.sent} steps sent, {result.answered} "
              f"answered, {result.lost} lost, {result.late} inputs late; {result.steps_per_s:,.0f} steps/s")
        print("node vs model (deg): " + "; ".join(f"{k} max {_fig(v['max']):g} RMS {_fig(v['rms']):g}"
                                                  for k, v in dev.items()))
        acc = result.accuracy()
        if acc is not None:
            print("node vs truth after 5 s (deg): " + "; ".join(f"{k} RMS {v['rms']:.3f} max {v['max']:.3f}"
                                                               for k, v in acc.items()))
        fm = summary["filter_task_ms"]
        print(f"node filter task per step: median {fm['median']:g} ms, max {fm['max']:g} ms (node on "
              f"{session.node_mcu}; the model as {session.mcu})")
        if session.node_mcu is not None and session.mcu != session.node_mcu:
            print(f"warning: the node runs as {session.node_mcu}, the model as {session.mcu} (--mcu)")
        if behind:
            print(f"warning: the host sent {result.steps_per_s:.0f} steps/s, not {rate:.0f}: it fell behind real time, "
                  "while the node integrates its own clock; this comparison says more about the host than the node")
        print(f"{'within' if ok else 'OUTSIDE'} the tolerance of {tolerance:g} deg"
              + (f"; {args.out}/pil.csv, pil.png, pil.json" if args.out is not None else ""))
    return 0 if ok else 1
