"""``vimu telemetry import`` (alias ``convert``): turn any IMU log in CSV into vimu telemetry.

    vimu telemetry import log.csv -o ride.csv.gz --columns t=time,ax=acc_x,ay=acc_y,az=acc_z,gx=gyr_x,gy=gyr_y,gz=gyr_z
                          --units t=ms,accel=m/s2,gyro=rad/s --axes FLU
    vimu telemetry import log.csv              only the report: rates, gaps, ranges (nothing written)

The input: a CSV file (plain or .csv.gz), delimiter ',' ';' or tab (found from the header line, or --delimiter),
lines starting with '#' skipped. ``--columns KEY=NAME,...`` names the input column of each vimu key (header names
matched without case and blanks; a number is a column counted from 1, also for a file without header:
--no-header); a key not mapped is looked up under its own name. Keys: t; ax ay az and gx gy gz (required); mx my
mz; temp; speed; vn ve vd (GPS velocity in the world frame, filled on fix rows only); roll_true pitch_true
yaw_true (reference ZYX Euler angles, already against NED from FRD: copied); qw qx qy qz (a reference quaternion
rotating the input's body axes into its world axes, v_world = q v_body q*: turned into roll_true, pitch_true,
yaw_true; mapped explicitly it is used in place of Euler columns). The sensor keys name the INPUT's axes (ax: the
input's x accelerometer); --axes turns them into FRD.

Units (--units KEY=UNIT,...; defaults first): t s|ms|us|ns; accel g|mg|m/s2; gyro deg/s|rad/s|mdps; mag
uT|nT|mT|G|mG; speed and gps m/s|km/h|mph|kn; angles (the Euler columns) deg|rad. ``--accel-sign gravity``: the
logger reports gravity (+1 g down at rest), the negative of the specific force vimu takes.

Axes (--axes): each FRD axis as a signed input axis, ``x=-y,y=x,z=z``, or a name of three letters giving the
direction of the input's x, y and z axes, from F/B (forward/back), R/L (right/left), D/U (down/up), or
N/E/S/W/U/D read as a body frame (north = forward, east = right): FRD = NED (identity), FLU = NWU (x, -y, -z),
ENU = RFU (x = y_in, y = x_in, z = -z_in), RDF (a camera: x = z_in, y = x_in, z = y_in). Applied to accel, gyro
and mag (--mag-axes when the magnetometer's axes differ). A mapping must be a rotation (determinant +1): a
left-handed one is refused unless --left-handed says the sensor's axes really are. --world (NED, ENU, NWU or any
three of N/E/S/W/U/D) is the world frame of the quaternion and GPS columns: R_ned_frd = T R_world_in A^T.

Resampling (--rate, default 100 Hz, the node's cycle): onto t = 0, 1/rate, ... from the first row. Sensors (accel,
gyro, mag, temp, speed) linearly interpolated (no low-pass when downsampling); the reference angles and
quaternion at the nearest sample, never interpolated (no blend across +-180 deg), and left empty on rows farther
than --max-gap/2 from any sample; a GPS fix on the row nearest its time (two on one row: the later kept). A gap
(an interval longer than --max-gap, default 0.1 s) stops the import with the report and an error, nothing written,
unless --fill-gaps: then the sensors are interpolated across it, the reference left empty there.

The report (stdout; --json for scripts): rows, duration, input rate (median interval) and jitter (99th
percentile), the gaps (count, longest, where: t and line), every channel's min and max in vimu units, the tilt the
accelerometer reads at the start (check the axes against how the logger lay), and warnings: readings beyond the
BMI160's default ranges with the setting to replay them (``--set gyro-range=2000``), an accelerometer norm that
suggests a wrong unit, +1 g on the down axis at the start.
Exit codes: 0 done; 2 bad input (a one-line error naming the problem and the line) or gaps without --fill-gaps.
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any
from collections.abc import Callable

import numpy as np

from vimu.analysis import telemetry_import as ti
from vimu.analysis.telemetry_import import ImportOptions, convert, format_report, read_log, report, resample, write
from vimu.tools import argtypes
from vimu.tools.canutils import BadInput
from vimu.tools.common import add_out_argument

PROG = "vimu telemetry"


def _arg(parse: Callable[[str], Any]) -> Callable[[str], Any]:
    """``parse`` as an argparse type: its SpecError shown after the option's name."""
    def typed(text: str) -> Any:
        try:
            return parse(text)
        except ti.SpecError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
    typed.__name__ = parse.__name__
    return typed


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("telemetry", help="telemetry files: import any IMU log as vimu telemetry",
                       description=__doc__, formatter_class=argtypes.RawDescriptionHelpFormatter)
    ops = p.add_subparsers(dest="op", required=True, metavar="OP")
    imp = ops.add_parser("import", aliases=["convert"], help="convert a CSV log: columns, units, axes, rate",
                         description=__doc__, formatter_class=argtypes.RawDescriptionHelpFormatter)
    imp.add_argument("file", type=Path, metavar="IN", help="the log: .csv or .csv.gz")
    add_out_argument(imp, "OUT", "the vimu telemetry to write (.csv, or .csv.gz compressed); without it only the "
                                 "report", type=Path)
    imp.add_argument("--columns", type=_arg(ti.columns), default={}, metavar="KEY=COL,...",
                     help="input column of each vimu key (default: the key's own name)")
    imp.add_argument("--units", type=_arg(ti.units), default={}, metavar="Q=UNIT,...",
                     help="t=s|ms|us|ns, accel=g|mg|m/s2, gyro=deg/s|rad/s|mdps, mag=uT|nT|mT|G|mG, "
                          "speed=m/s|km/h, gps=m/s|km/h, angles=deg|rad")
    imp.add_argument("--axes", type=_arg(ti.axes), default=ti.axes("FRD"), metavar="SPEC",
                     help="the input's body axes: x=-y,y=x,z=z or FRD|FLU|ENU|RFU|NWU|RDF... (default FRD)")
    imp.add_argument("--mag-axes", type=_arg(ti.axes), metavar="SPEC", help="the magnetometer's axes (default: --axes)")
    imp.add_argument("--left-handed", action="store_true",
                     help="accept an axis mapping with determinant -1 (the sensor's axes are left-handed)")
    imp.add_argument("--world", type=_arg(ti.world), default=ti.world("NED"), metavar="FRAME",
                     help="world frame of the quaternion and GPS columns: NED (default), ENU, NWU")
    imp.add_argument("--accel-sign", choices=("specific-force", "gravity"), default="specific-force",
                     help="what the accelerometer columns report (gravity: +1 g down at rest, negated)")
    imp.add_argument("--rate", type=argtypes.positive_number, default=ti.DEFAULT_RATE_HZ, metavar="HZ",
                     help="output rate (default 100 Hz, the node's)")
    imp.add_argument("--max-gap", type=argtypes.positive_seconds, default=ti.DEFAULT_MAX_GAP_S, metavar="S",
                     help="an interval longer than this is a gap (default 0.1 s)")
    imp.add_argument("--fill-gaps", action="store_true",
                     help="interpolate the sensors across gaps (default: refuse a file with gaps)")
    imp.add_argument("--delimiter", type=_arg(ti.delimiter), metavar="C",
                     help="cell delimiter (default: from the header)")
    imp.add_argument("--no-header", action="store_true", help="the first line is data: --columns by number")
    imp.add_argument("--json", action="store_true", help="print the report as JSON")
    imp.set_defaults(func=main)


# --- the command ---------------------------------------------------------------------------------------------
def main(args: argparse.Namespace) -> int:
    # bad input raises BadInput: vimu.tools.cli prints it in one line and exits 2 (--debug: the traceback)
    path: Path = args.file
    out: Path | None = args.out
    if out is not None:
        if not out.resolve().parent.is_dir():
            raise BadInput(f"--out {out}: no directory {out.parent}")
        if path.exists() and out.exists() and os.path.samefile(path, out):
            raise BadInput(f"--out {out} is the input file")
    mag_axes = args.mag_axes or args.axes
    for opt, a in (("--axes", args.axes), ("--mag-axes", mag_axes)):
        if a.det != 1 and not args.left_handed:
            raise BadInput(f"{opt} {a.text}: a left-handed mapping ({a.describe()}, determinant -1): a sign or axis "
                           f"is wrong, or pass --left-handed if the sensor's axes are")
    raw = read_log(path, args.columns, args.delimiter, args.no_header)
    if "qw" in raw.values and args.axes.det != 1:
        raise BadInput("a quaternion reference needs a right-handed --axes mapping")
    c = convert(raw, args.units, args.axes, mag_axes, args.world, args.accel_sign == "gravity")
    gaps = int(np.sum(np.diff(c.t) > args.max_gap))
    refuse = gaps > 0 and not args.fill_gaps
    r = None if refuse else resample(c, args.rate, args.max_gap)
    opts = ImportOptions(args.axes, args.units, args.mag_axes, args.rate, args.max_gap, args.out)
    rep = report(path, raw, c, opts, r)
    if refuse:
        rep["output"] = None
    print(json.dumps(rep) if args.json else format_report(rep), flush=True)
    if refuse:
        g = rep["gaps"]
        first = max(g["list"], key=lambda x: x["length_s"])
        raise BadInput(f"{gaps} gap{'s' if gaps > 1 else ''} longer than {args.max_gap:g} s in {path} (longest "
                       f"{first['length_s']:.3g} s at t={first['t_s']:.3f} s, line {first['line']}), nothing written: "
                       f"--fill-gaps interpolates across them, --max-gap S raises the threshold")
    if out is not None and r is not None:
        write(out, r)
    return 0
