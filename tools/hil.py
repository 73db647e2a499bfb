"""``vimu hil``: hardware in the loop as in the thesis' lab (4.2.4, 4.3.4): the stepper rig, the GPS node and the IMU
node on the bus as three processes coupled only through CAN (``vimu rig``, ``vimu gps``, ``vimu run --hil``), the
bus recorded, and the IMU's angle frames reported against the rig's from the recording alone.

    vimu hil [--rig stepper] [--profile FILE ...] [--seed N] --filter NAME[,NAME...] [--mcu M] [--duration S]
             [--settle S] [--set NAME=VALUE ...] [--out DIR] [--json] [--join] [-i IF -c CH -b BR]
    vimu hil --analyze REC [REC ...] [--base-id ID] [--settle S] [-o DIR] [--json]

For each filter: the three processes start (the IMU node on a configuration store of its own in DIR), the bus is
recorded to ``DIR/hil-NAME.trc`` (python-can's TRC writer), the IMU converges at rest for ``--settle`` seconds, then
``RIG_Command start`` runs the rig's profile; the run ends when the rig reports it done (or after ``--duration``
seconds of motion) and the processes stop. ``--join`` starts nothing: the rig, GPS and IMU (real or emulated) are
on the bus already; it records, starts the rig and reports. Several filters are run one after the other and
layered in one plot, ``DIR/hil.png`` (thesis Figures 4.9, 4.13, 4.16).

The report (``vimu.analysis.hil_report``): roll error RMS / max / p99 after convergence, the IMU's latency
against the rig, frames lost (rig, IMU angles, GPS), the share of the run on the EKF's backup. ``--analyze`` gives
it from any recording python-can reads (a real rig's too), written beside the (first) recording and named after it
(``DIR/hil-NAME.png``, ``DIR/hil-NAME-report.json``) so that a run's own ``hil.png`` stays, or into ``--out DIR``
as a run writes them. ``--json`` prints the reports as JSON on stdout.
Exit codes: 0 reported; 1 a run failed (a process ended early, no frames) or a recording is incomplete (reported
as far as it goes); 2 bad input or no bus.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any
from collections.abc import Callable

import can

from vimu.firmware_sim import filters, mcu
from vimu.tools import argtypes
from vimu.tools.busargs import add_bus_arguments
from vimu.firmware_sim.errors import ConfigError, VimuError
from vimu.firmware_sim.frames import DBC_BASE_ID, Frames
from vimu.firmware_sim.scenarios.stepper import StepListError
from vimu.analysis import hil_report
from vimu.hil.rigs import GPS_VELOCITY_ID, RIG_STATE_ID, command
from vimu.tools.canutils import ID_FILTER_SYNTAX, BadInput, IdFilter, bus_filter, load_log, parse_id_filter
from vimu.tools.common import add_out_argument, open_bus_of
from vimu.tools.gps import add_gps_arguments
from vimu.tools.rig import add_profile_arguments, profiles_from_args

PROG = "hil"
#: where a run writes its recordings, logs, report and plot without --out
DEFAULT_OUT = "hil-out"
#: how long the IMU node may take to send its first angle frame (its start-up: imports, the kernels' cache)
START_TIMEOUT_S = 60.0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("hil", help="hardware in the loop: rig, GPS and IMU nodes on the bus, recorded and reported",
                       description=__doc__, formatter_class=argtypes.RawDescriptionHelpFormatter)
    add_bus_arguments(p)
    p.add_argument("--rig", choices=("stepper",), default="stepper", help="the rig (default stepper: the thesis')")
    add_profile_arguments(p)
    gps = p.add_argument_group("the GPS node")
    add_gps_arguments(gps)  # type: ignore[arg-type]
    p.add_argument("--filter", type=_filters, metavar="NAME[@MCU][,...]",
                   help="the IMU's filter(s), one run each, optionally on a processor of their own (default: the "
                        "firmware build's, or --set filter=NAME; the thesis' Figure 4.16: "
                        "ekf-gps@dspic33ep,ekf-mag@stm32g4)")
    p.add_argument("--mcu", choices=mcu.NAMES, default="host", help="the IMU node's processor (default host)")
    p.add_argument("--duration", type=argtypes.positive_seconds, metavar="S",
                   help="seconds of motion per run (default: until the rig's profile is done)")
    p.add_argument("--settle", type=argtypes.positive_seconds, default=hil_report.SETTLE_S, metavar="S",
                   help=f"seconds at rest before the rig starts, and skipped in the report (default "
                        f"{hil_report.SETTLE_S:g} s)")
    add_out_argument(p, "DIR", f"recordings, logs, report and plot (default ./{DEFAULT_OUT}; with --analyze: beside "
                               f"the first recording, named after it)", type=Path)
    p.add_argument("--json", action="store_true", help="the reports as JSON on stdout")
    p.add_argument("--join", action="store_true", help="start nothing: record and report what is on the bus")
    p.add_argument("--analyze", nargs="+", metavar="REC", help="report from recordings instead of running")
    p.add_argument("--base-id", type=argtypes.base_id, default=DBC_BASE_ID, metavar="ID",
                   help="the IMU node's base ID (default 0x100)")
    p.add_argument("--id-filter", metavar="IDS",
                   help=f"record only these IDs and the ones the report reads (RIG_State, GPS_Velocity, IMU_Angles at "
                        f"--base-id), {ID_FILTER_SYNTAX}; on SocketCAN the kernel drops the rest before the "
                        f"recorder wakes (default: every frame on the bus)")
    p.add_argument("--no-plot", action="store_true", help="no PNG")
    p.add_argument("--set", dest="settings", action="append", default=[], metavar="NAME=VALUE",
                   help="a parameter of the IMU node in RAM, as `vimu run --set` (repeatable)")
    p.set_defaults(func=main)


def _filters(text: str) -> list[tuple[str, str | None]]:
    """``NAME[@MCU],...``: the filters, each on the given processor (default --mcu)."""
    out: list[tuple[str, str | None]] = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        name, _, proc = part.partition("@")
        if name not in filters.CODES or (proc and proc not in mcu.NAMES):
            raise argparse.ArgumentTypeError(f"{part!r}: NAME[@MCU] with NAME from {', '.join(filters.CODES)} and MCU "
                                             f"from {', '.join(mcu.NAMES)}")
        out.append((name, proc or None))
    if not out:
        raise argparse.ArgumentTypeError(f"{text!r}: no filter")
    return out


def resolve_filters(args: argparse.Namespace) -> list[tuple[str, str]]:
    """The runs, (filter, processor) each: ``--filter``'s, else the one filter the IMU node's firmware build runs
    (``--mcu``'s defaults, then ``--set filter=NAME``), as ``vimu run --mcu M`` would."""
    if args.filter is not None:
        return [(name, proc or args.mcu) for name, proc in args.filter]
    config = mcu.get(args.mcu).config()
    config.update_raw(dict(argtypes.setting(kv) for kv in args.settings))
    return [(filters.NAMES[int(config.raw["FilterType"])], args.mcu)]


def _bus_argv(args: argparse.Namespace) -> list[str]:
    out: list[str] = []
    for flag, value in (("-i", args.interface), ("-c", args.channel), ("-b", args.bitrate)):
        if value is not None:
            out += [flag, str(value)]
    return out


def _profile_argv(args: argparse.Namespace) -> list[str]:
    out = ["--seed", str(args.seed), "--ripple", str(args.ripple)]
    for f in args.profile:
        out += ["--profile", str(f)]
    if not args.profile:
        out += ["--amplitude", str(args.amplitude), "--sweeps", str(args.sweeps), "--dwell", str(args.dwell)]
        if args.rate is not None:
            out += ["--rate", str(args.rate)]
    return out


def _gps_argv(args: argparse.Namespace) -> list[str]:
    out = ["--seed", str(args.seed), "--sigma", str(args.sigma), "--dropout", str(args.dropout),
           "--lever-arm", ",".join(str(v) for v in args.lever_arm)]
    for a, d in args.outage:
        out += ["--outage", f"{a}:{d}"]
    for a, d, k in args.degraded:
        out += ["--degraded", f"{a}:{d}:{k}"]
    return out


def _vimu(*argv: str) -> list[str]:
    return [sys.executable, "-m", "vimu", *argv]


def _say(text: str) -> None:
    print(f"vimu {PROG}: {text}", file=sys.stderr, flush=True)


def _checked(args: argparse.Namespace) -> tuple[list, list[tuple[str, str]], IdFilter | None]:  # type: ignore[type-arg]
    """The run's profiles, its (filter, processor) runs and its ID filter, its output folder made; BadInput (one
    line, exit 2) for what is wrong."""
    try:
        profiles = profiles_from_args(args)
    except (StepListError, ValueError) as exc:
        raise BadInput(str(exc)) from None
    try:
        runs = resolve_filters(args)
    except (argparse.ArgumentTypeError, ConfigError) as exc:
        raise BadInput(f"--set: {exc}") from None
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise BadInput(f"--out {args.out}: {exc}") from None
    try:
        id_filter = parse_id_filter(args.id_filter) if args.id_filter else None
    except BadInput as exc:
        raise BadInput(f"--id-filter: {exc}") from None
    return profiles, runs, id_filter


def main(args: argparse.Namespace) -> int:
    if args.analyze:
        return _analyze_only(args)
    args.out = args.out if args.out is not None else Path(DEFAULT_OUT)
    profiles, runs, id_filter = _checked(args)
    report_ids = (RIG_STATE_ID, GPS_VELOCITY_ID, Frames(args.base_id).frame_id("IMU_Angles"))
    bus_kwargs, left = bus_filter(id_filter, also=report_ids)
    keep = None if left is None else (lambda fid: fid in report_ids or left(fid))
    bus, _ = open_bus_of(args, PROG, **bus_kwargs)
    motion_s = args.duration if args.duration is not None else profiles[0].duration + 1.0
    reports: list[hil_report.HilReport] = []
    failed = False
    try:
        for name, proc in runs:
            label = name if proc == "host" else f"{name}@{proc}"
            rec = args.out / f"hil-{label}.trc"
            ok = _one_run(args, bus, name, proc, label, rec, motion_s, keep)
            failed |= not ok
            try:
                report = hil_report.analyze(load_log(rec).messages, base_id=args.base_id, settle_s=args.settle,
                                          source=str(rec))
                report.filter = label
                reports.append(report)
            except VimuError as exc:
                _say(f"error: {label}: {exc}")
                failed = True
    finally:
        bus.shutdown()
    return _report(args, reports, failed, args.out / "hil.png", args.out / "hil-report.json")


def _one_run(args: argparse.Namespace, bus: can.BusABC, name: str, proc: str, label: str, rec: Path,
             motion_s: float, keep: Callable[[int], bool] | None = None) -> bool:
    """One filter's run: the processes started (unless --join), the bus recorded to ``rec`` (only the IDs ``keep``
    accepts, when given), the rig started after the settle time, stopped when done. False when something failed
    (reported on stderr)."""
    procs: dict[str, subprocess.Popen[bytes]] = {}
    logs = []
    frames = Frames(args.base_id)
    angle_id = frames.frame_id("IMU_Angles")
    seen: dict[str, Any] = {"imu": 0, "rig_done": False, "rig": 0}

    class Watch(can.Listener):
        """Counts the node's angle frames and the rig's state frames; notes the rig's RigDone."""

        def on_message_received(self, msg: can.Message) -> None:
            if msg.arbitration_id == angle_id:
                seen["imu"] += 1
            elif msg.arbitration_id == RIG_STATE_ID:
                seen["rig"] += 1
                started = seen.get("started")
                # RigDone (bit 57), once the start is 0.5 s old (a frame sent before the rig took the command)
                if len(msg.data) >= 8 and msg.data[7] & 0x02 and started and time.monotonic() - started > 0.5:
                    seen["rig_done"] = True

    writer = can.Logger(str(rec))
    notifier = can.Notifier(bus, [writer if keep is None else _Only(writer, keep), Watch()])
    try:
        if not args.join:
            env = dict(os.environ)
            env.setdefault("PYTHONUNBUFFERED", "1")
            cmds = {
                "rig": _vimu("rig", *_profile_argv(args), *_bus_argv(args)),
                "gps": _vimu("gps", *_gps_argv(args), *_bus_argv(args)),
                "imu": _vimu("run", "--hil", "--quiet", "--filter", name, "--seed", str(args.seed), "--mcu", proc,
                             "--config-store", str(args.out / f"store-{label}.json"),
                             *(a for kv in args.settings for a in ("--set", kv)), *_bus_argv(args)),
            }
            for role, cmd in cmds.items():
                log = open(args.out / f"{role}-{label}.log", "wb")
                logs.append(log)
                procs[role] = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
            _say(f"{label}: started the rig, the GPS node and the IMU node (logs in {args.out})")
        t0 = time.monotonic()
        while seen["imu"] == 0:
            if time.monotonic() - t0 > START_TIMEOUT_S or any(p.poll() is not None for p in procs.values()):
                _say(f"error: {label}: no angle frames from the IMU (0x{angle_id:03X}) after "
                     f"{time.monotonic() - t0:.0f} s" + _exited(procs))
                return False
            time.sleep(0.05)
        _say(f"{label}: the IMU sends; {args.settle:g} s at rest, then the rig's profile ({motion_s:.0f} s)")
        _wait(args.settle, procs, "settling")
        bus.send(command("rewind"))
        bus.send(command("start"))
        t_start = seen["started"] = time.monotonic()
        _wait(motion_s, procs, name, done=lambda: bool(seen["rig_done"]))
        if seen["rig"] == 0:
            _say(f"error: {label}: no RIG_State frames on the bus" + _exited(procs))
            return False
        dead = [r for r, p in procs.items() if p.poll() is not None]
        if dead:
            _say(f"error: {label}: ended early: {', '.join(dead)}" + _exited(procs))
            return False
        _say(f"{label}: {time.monotonic() - t_start:.1f} s of motion recorded to {rec}")
        return True
    finally:
        if args.join:
            bus.send(command("stop"))
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(2)
        for p in procs.values():
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        notifier.stop()
        writer.stop()
        for log in logs:
            log.close()


class _Only(can.Listener):
    """``listener`` given only the frames whose ID ``keep`` accepts (an --id-filter the bus cannot apply)."""

    def __init__(self, listener: can.Listener, keep: Callable[[int], bool]) -> None:
        self.listener, self.keep = listener, keep

    def on_message_received(self, msg: can.Message) -> None:
        if self.keep(msg.arbitration_id):
            self.listener.on_message_received(msg)


def _exited(procs: dict[str, subprocess.Popen[bytes]]) -> str:
    ended = [f"{r} exit {p.returncode}" for r, p in procs.items() if p.poll() is not None]
    return f" ({', '.join(ended)}; see the logs)" if ended else ""


def _wait(seconds: float, procs: dict[str, subprocess.Popen[bytes]], label: str, done: Any = None) -> None:
    """Wait ``seconds`` (a progress bar on a terminal), less when ``done()`` or a process ends."""
    from tqdm import tqdm

    end = time.monotonic() + seconds
    with tqdm(total=round(seconds), unit="s", desc=f"vimu hil: {label}", leave=False, file=sys.stderr,
              disable=None) as bar:
        shown = 0
        while (now := time.monotonic()) < end:
            if done is not None and done():
                break
            if any(p.poll() is not None for p in procs.values()):
                break
            k = min(round(seconds), int(seconds - (end - now)))
            if k > shown:
                bar.update(k - shown)
                shown = k
            time.sleep(0.1)


def analysis_paths(recordings: list[str], out: Path | None) -> tuple[Path, Path]:
    """Where ``--analyze`` writes its plot and report: into ``out`` as a run does (hil.png, hil-report.json), else
    beside the first recording, named after the recordings (hil-ekf-mag.png, hil-ekf-mag-report.json), so that
    the analysis of a run's recording never overwrites the run's own plot and report."""
    if out is not None:
        return out / "hil.png", out / "hil-report.json"
    first = Path(recordings[0])
    stems = [Path(r).name.split(".")[0] for r in recordings]
    name = "+".join(stems) if len(stems) <= 3 else f"{stems[0]}+{len(stems) - 1}-more"
    return first.parent / f"{name}.png", first.parent / f"{name}-report.json"


def _analyze_only(args: argparse.Namespace) -> int:
    reports = []
    incomplete = False
    for rec in args.analyze:
        log = load_log(rec)  # a missing, empty or corrupt file: one line (BadInput), exit 2
        reports.append(hil_report.analyze(log.messages, base_id=args.base_id, settle_s=args.settle, source=rec))
        if log.problem is not None:
            _say(f"warning: {log.warning()}")
            incomplete = True
    return _report(args, reports, incomplete, *analysis_paths(args.analyze, args.out))


def _fmt(v: float, spec: str = ".2f") -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def _report(args: argparse.Namespace, reports: list[hil_report.HilReport], failed: bool, png_path: Path,
            report_path: Path) -> int:
    if not reports:
        return 1
    out: dict[str, Any] = {"reports": [r.as_dict() for r in reports]}
    if not args.no_plot:
        try:
            png_path.parent.mkdir(parents=True, exist_ok=True)
            png = hil_report.plot(reports, png_path)
            out["plot"] = str(png)
        except ImportError:
            _say("no plot: matplotlib is not installed (pip install -e '.[plot]')")
        except OSError as exc:
            _say(f"no plot: {exc}")
    try:
        report_path.parent.mkdir(parents=True, exist_ok=True)
        report_path.write_text(json.dumps(out, indent=1))
        out["report"] = str(report_path)
    except OSError as exc:
        _say(f"no report file: {exc}")
    if args.json:
        print(json.dumps(out, indent=1))
    else:
        w = max(12, *(len(r.filter) for r in reports))
        print(f"{'filter':<{w}} {'RMS':>6} {'max':>6} {'p99':>6} (deg)  {'latency':>8}  {'backup':>6}  frames "
              f"rig/imu/gps  lost rig/imu/gps  recording")
        for r in reports:
            print(f"{r.filter:<{w}} {_fmt(r.rms_deg):>6} {_fmt(r.max_deg):>6} {_fmt(r.p99_deg):>6}        "
                  f"{_fmt(r.latency_ms, '.0f'):>5} ms  {_fmt(100 * r.fallback_share, '.0f'):>5}%  "
                  f"{r.rig_frames}/{r.imu_frames}/{r.gps_frames}  {r.lost['rig']}/{r.lost['imu']}/{r.lost['gps']}"
                  f"  {r.source}")
        if "plot" in out:
            print(f"plot: {out['plot']}")
        if "report" in out:
            print(f"report: {out['report']}")
    return 1 if failed else 0
