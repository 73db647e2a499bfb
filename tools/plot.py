"""``vimu plot``: plot signals of a log file over time (matplotlib) to an image file.

``--signals Roll,Pitch`` names signals plainly (searched in every message of dbc/vimu.dbc; a name in several
messages must be qualified) or as ``Message.Signal`` (``IMU_Angles.Roll``). The x axis is seconds since the first
frame of the file. ``-o`` picks the image format by its extension (png, svg, pdf). ``--base-id`` as in
``vimu decode``. matplotlib is imported only here; without it the command says so and exits 2.
An incomplete log file (truncated or not finalised, as ``vimu decode`` reports it) is plotted as far as it goes,
with a one-line warning on stderr naming the file and the number of frames read, and exit 1.
Exit codes: 0 written; 1 written from an incomplete file; 2 bad input (unknown signal, missing/corrupt file, no
samples, no matplotlib).
"""
from __future__ import annotations

import argparse
import difflib
import sys
from pathlib import Path

from vimu.tools import argtypes
from vimu.firmware_sim.frames import DBC_BASE_ID, Frames
from vimu.tools.canutils import BadInput, load_log
from vimu.tools.common import add_out_argument
from vimu.tools.decode import decoded_frames


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plot", help="plot signals of a log file over time (matplotlib)",
                       description=__doc__, formatter_class=argtypes.RawDescriptionHelpFormatter)
    p.add_argument("file", metavar="FILE", help="a log file python-can reads: .trc .asc .blf .log .csv ...")
    p.add_argument("--signals", required=True, metavar="LIST", help="comma-separated: Roll,Pitch or IMU_Angles.Roll")
    add_out_argument(p, "IMAGE", "the image to write, e.g. fig.png", required=True, aliases=["--output"])
    p.add_argument("--base-id", type=argtypes.base_id, default=DBC_BASE_ID, metavar="ID",
                   help="base ID of the output messages in the file (default 0x100)")
    p.add_argument("--title", help="figure title (default: the file name)")
    p.set_defaults(func=main)


def resolve_signals(spec: str, frames: Frames) -> list[tuple[str, str]]:
    """``Roll,IMU_Gyro.GyroX`` -> [(message, signal), ...]; BadInput for unknown or ambiguous names."""
    qualified = [(m.name, s.name) for m in frames.db.messages for s in m.signals]
    every = [f"{m}.{s}" for m, s in qualified]
    plain = sorted({s for _, s in qualified})
    out: list[tuple[str, str]] = []
    for item in (x.strip() for x in spec.split(",")):
        if not item:
            raise BadInput(f"--signals {spec!r}: empty signal name")
        if "." in item:
            mname, sname = item.split(".", 1)
            if (mname, sname) not in qualified:
                close = difflib.get_close_matches(item, every, n=4, cutoff=0.6)
                raise BadInput(f"unknown signal {item!r}" + (f" (close: {', '.join(close)})" if close else ""))
            out.append((mname, sname))
            continue
        owners = [m for m, s in qualified if s == item]
        if not owners:
            close = difflib.get_close_matches(item, plain + every, n=4, cutoff=0.6)
            raise BadInput(f"unknown signal {item!r}" + (f" (close: {', '.join(close)})" if close else ""))
        if len(owners) > 1:
            raise BadInput(f"signal {item!r} is in several messages: {', '.join(f'{m}.{item}' for m in owners)}")
        out.append((owners[0], item))
    return out


def main(args: argparse.Namespace) -> int:
    # bad input raises BadInput: vimu.tools.cli prints it in one line and exits 2 (--debug: the traceback)
    frames = Frames(args.base_id)
    wanted = resolve_signals(args.signals, frames)
    out = Path(args.out)
    if not out.resolve().parent.is_dir():
        raise BadInput(f"cannot write {args.out!r}: no such directory")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:
        raise BadInput(f"vimu plot needs matplotlib ({exc}): pip install matplotlib") from exc
    log = load_log(args.file)
    messages = log.messages
    series: dict[tuple[str, str], tuple[list[float], list[float]]] = {w: ([], []) for w in wanted}
    for t, _m, name, signals, _err in decoded_frames(messages, frames, decode_choices=False):
        if signals is None:
            continue
        for (mname, sname), (ts, vs) in series.items():
            if mname == name and sname in signals:
                ts.append(t)
                vs.append(float(signals[sname]))
    empty = [f"{m}.{s}" for (m, s), (ts, _) in series.items() if not ts]
    if len(empty) == len(series):
        raise BadInput(f"no samples of {', '.join(empty)} in {args.file!r}"
                       + (f" ({log.problem}; {len(messages)} frames read)" if log.problem else ""))
    if log.problem is not None:
        print(f"vimu plot: warning: {log.warning()}", file=sys.stderr, flush=True)
    for name in empty:
        print(f"vimu plot: warning: no samples of {name} in {args.file}", file=sys.stderr)
    fig, ax = plt.subplots(figsize=(10, 5))
    try:
        for (mname, sname), (ts, vs) in series.items():
            if ts:
                unit = frames.message(mname).get_signal_by_name(sname).unit
                ax.plot(ts, vs, label=f"{mname}.{sname}" + (f" [{unit}]" if unit else ""))
        ax.set_xlabel("t [s]")
        ax.grid(True)
        ax.legend()
        ax.set_title(args.title or Path(args.file).name)
        fig.tight_layout()
        fig.savefig(out)
    finally:
        plt.close(fig)
    print(f"vimu plot: {', '.join(f'{m}.{s}' for m, s in wanted)} -> {out}", file=sys.stderr)
    return 0 if log.problem is None else 1
