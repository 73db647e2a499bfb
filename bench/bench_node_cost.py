"""A node's cost on the host (issue 20, section 7): CPU of one ``vimu run`` alone, and a fleet on one core.

    python bench/bench_node_cost.py [--alone-s 30] [--nodes 20] [--fleet-s 60] [--cpu 1] [--json]
    python bench/bench_node_cost.py --fleet-bus udp [--nodes 20]    # the fleet as vimu run processes on udp
    python bench/bench_node_cost.py --quick --json       # a few seconds of each, for scripts and the tests

CPU time is always the OS's (``/proc/PID/stat``: utime + stime) over a window that starts once every node runs.

1. Alone: one ``vimu run`` as a user starts it (``python -m vimu run -i udp_multicast -c GROUP --quiet``, a
   configuration store of its own) on a bus of its own (a udp_multicast group of its own, ``hop_limit=0``: host-
   local, opened through ``vimu.firmware_sim.bus``, so it gets that module's port rule too), pinned to ``--cpu``, for
   ``--alone-s`` s: CPU in % of one core, the start-to-start period of its IMU_Angles frames as this process
   receives them (p50/p99), the node's own SIM_HostStatus. Once with the default ``--spin-us auto`` and once with
   each of ``--spin-variants`` (e.g. ``0``). Then the same node with no transport (python-can's virtual bus in a
   process of its own, as in 2.): the firmware's cost on the host without udp_multicast's, which hands a sender
   each of its frames back to unpack (SocketCAN does not, and filters foreign IDs in the kernel). The reference,
   in the same run: the firmware's three tasks alone in a loop (virtual clock and bus, no waiting), their CPU per
   10 ms cycle as % of a core: the floor, with the caches warm.
2. Fleet: ``--nodes`` nodes, all pinned to the one core ``--cpu``, for ``--fleet-s`` s, each on a bus of its own.
   ``--fleet-bus virtual`` (default): each node (``Node`` on the real clock, as ``vimu run`` builds it) in a process
   of its own on a python-can virtual bus of its own (no load traffic on the host's network stack), started
   together once all are built; from each node's own counters: cycles, the ticks dropped (window / 10 ms -
   cycles), the mean start-to-start period and its p99, host stalls, overruns, and no frame lost (every cycle's
   IMU_Accel, IMU_Gyro, IMU_Angles, IMU_Mag and IMU_MagRaw handed to the bus, no send error). ``--fleet-bus udp``:
   ``vimu run`` processes on udp_multicast groups of their own, a listener in this process (on another core) checks
   per node that no frame was lost (the IMU_Angles rolling counter with no gap, as many of each data frame), the
   period, and from the node's status frames its host stalls and overruns in the window.

Targets: a node alone <= 3 % of a core; the fleet in real time (mean period 10 ms, no tick dropped, no host stall)
with no frame lost. Figures only, nothing asserted; ``--json`` prints JSON only. Exit 2 when a node never started.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import select
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


import can
import numpy as np

from vimu.firmware_sim.bus import choose, open_bus
from vimu.firmware_sim.clock import VirtualClock
from vimu.firmware_sim.errors import BusSelectionError
from vimu.firmware_sim.frames import Frames, decode_raw
from vimu.firmware_sim.node import Node

REPO = Path(__file__).resolve().parents[1]
#: this bench's udp_multicast groups: the k-th node's is the first one's last byte + k
FIRST_GROUP = "239.74.207.100"
PERIOD_S = 0.010
START_TIMEOUT_S = 120.0
SETTLE_S = 2.0
FRAMES = Frames()
DATA_IDS = {FRAMES.frame_id(n): n for n in ("IMU_Accel", "IMU_Gyro", "IMU_Angles", "IMU_Mag", "IMU_MagRaw")}
ANGLES_ID = FRAMES.frame_id("IMU_Angles")
STATUS_ID = FRAMES.frame_id("IMU_Status")
HOST_ID = FRAMES.frame_id("SIM_HostStatus")
CLK_TCK = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    """The process's CPU time so far (user + system), from the OS."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def pin(cpu: int | None) -> None:
    if cpu is not None and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {cpu})


@dataclass
class Watch:
    """What the listener saw of one node's bus."""

    group: str
    bus: can.BusABC
    counts: dict[int, int] = field(default_factory=dict)
    stamps: list[float] = field(default_factory=list)
    counter_gaps: int = 0
    last_counter: int | None = None
    status: dict[str, Any] = field(default_factory=dict)
    host: dict[str, Any] = field(default_factory=dict)
    counting: bool = False

    def take(self, msg: can.Message) -> None:
        fid = msg.arbitration_id
        if fid == STATUS_ID:
            self.status = decode_raw(FRAMES.message("IMU_Status"), bytes(msg.data))
        elif fid == HOST_ID:
            self.host = decode_raw(FRAMES.message("SIM_HostStatus"), bytes(msg.data))
        if not self.counting or fid not in DATA_IDS:
            return
        self.counts[fid] = self.counts.get(fid, 0) + 1
        if fid == ANGLES_ID:
            counter = int(decode_raw(FRAMES.message("IMU_Angles"), bytes(msg.data))["AngleCounter"])
            if self.last_counter is not None:
                self.counter_gaps += (counter - self.last_counter - 1) % 256
            self.last_counter = counter
            self.stamps.append(float(msg.timestamp))


class Listener:
    """Every node's bus, read in this process: select over the buses' sockets, each drained when ready."""

    def __init__(self, groups: list[str]) -> None:
        self.watches = [Watch(g, open_bus(choose("udp_multicast", g))) for g in groups]
        self._by_fd = {w.bus.fileno(): w for w in self.watches}

    def pump(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            ready, _, _ = select.select(list(self._by_fd), [], [], min(left, 0.05))
            for fd in ready:
                w = self._by_fd[fd]
                while (msg := w.bus.recv(0)) is not None:
                    w.take(msg)

    def started(self) -> bool:
        return all(w.status for w in self.watches)

    def count(self, on: bool) -> None:
        for w in self.watches:
            w.counting = on

    def close(self) -> None:
        for w in self.watches:
            w.bus.shutdown()


def start_node(group: str, store: Path, cpu: int | None, extra: list[str]) -> subprocess.Popen[str]:
    argv = [sys.executable, "-m", "vimu", "run", "-i", "udp_multicast", "-c", group, "--config-store", str(store),
            "--quiet", *extra]
    env = {k: v for k, v in os.environ.items() if k not in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE")}
    return subprocess.Popen(argv, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: pin(cpu))


def stop_nodes(procs: list[subprocess.Popen[str]]) -> list[str]:
    """SIGTERM each node; its last stderr line (``stopped after N cycles ...``)."""
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    lines = []
    for p in procs:
        try:
            _, err = p.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            p.kill()
            _, err = p.communicate()
        lines.append((err or "").strip().splitlines()[-1] if (err or "").strip() else "")
    return lines


def wait_started(listener: Listener, procs: list[subprocess.Popen[str]]) -> bool:
    end = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < end and not listener.started():
        if any(p.poll() is not None for p in procs):
            return False
        listener.pump(0.2)
    return listener.started()


def node_figures(w: Watch, status0: dict[str, Any], host0: dict[str, Any], window_s: float) -> dict[str, Any]:
    """One node's window: frames, loss, periods, counters."""
    stamps = np.array(w.stamps)
    periods_ms = np.diff(stamps) * 1e3 if len(stamps) > 1 else np.array([float("nan")])
    angles = w.counts.get(ANGLES_ID, 0)
    cycles = angles + w.counter_gaps  # the counter counts the node's cycles, frames lost or not
    lost = w.counter_gaps + sum(max(0, angles - w.counts.get(fid, 0)) for fid in DATA_IDS if fid != ANGLES_ID)
    span = float(stamps[-1] - stamps[0]) if len(stamps) > 1 else 0.0
    return {
        "group": w.group, "frames": sum(w.counts.values()), "cycles": cycles, "frames_lost": lost,
        "ticks_dropped": max(0, round(span / PERIOD_S) - (cycles - 1)) if cycles else 0,
        "mean_period_ms": span / (len(stamps) - 1) * 1e3 if len(stamps) > 1 else float("nan"),
        "period_p50_ms": float(np.median(periods_ms)), "period_p99_ms": float(np.percentile(periods_ms, 99)),
        "period_max_ms": float(np.max(periods_ms)),
        "host_stalls": int(w.host.get("HostStallCount", 0)) - int(host0.get("HostStallCount", 0)),
        "overruns": int(w.status.get("OverrunCount", 0)) - int(status0.get("OverrunCount", 0)),
        "lateness_max_ms": float(w.host.get("HostLatenessMax", 0)) * 0.01,
        "window_s": window_s,
    }


def groups_from(first: str, offset: int, n: int) -> list[str]:
    head, last = first.rsplit(".", 1)
    if int(last) + offset + n > 255:
        raise SystemExit(f"bench_node_cost: --group {first}: no room for {offset + n} groups after it")
    return [f"{head}.{int(last) + offset + k}" for k in range(n)]


def run_nodes(n: int, window_s: float, cpu: int | None, extra: list[str], first_group: str,
              offset: int = 0) -> dict[str, Any]:
    """``n`` nodes on buses of their own, pinned to ``cpu``: their CPU and what the listener saw in the window."""
    groups = groups_from(first_group, offset, n)
    tmp = Path(tempfile.mkdtemp(prefix="bench-node-cost-"))
    listener = Listener(groups)
    procs = [start_node(g, tmp / f"store-{k}.json", cpu, extra) for k, g in enumerate(groups)]
    try:
        if not wait_started(listener, procs):
            return {"error": "a node did not start", "stderr": stop_nodes(procs)}
        listener.pump(SETTLE_S)
        status0 = [dict(w.status) for w in listener.watches]
        host0 = [dict(w.host) for w in listener.watches]
        c0, t0 = [cpu_s(p.pid) for p in procs], time.monotonic()
        listener.count(True)
        listener.pump(window_s)
        listener.count(False)
        c1, t1 = [cpu_s(p.pid) for p in procs], time.monotonic()
        listener.pump(0.3)  # the status frames of the window's end
        nodes = [node_figures(w, s, h, t1 - t0) for w, s, h in zip(listener.watches, status0, host0)]
        cpu_pct = [100.0 * (b - a) / (t1 - t0) for a, b in zip(c0, c1)]
    finally:
        last = stop_nodes(procs)
        listener.close()
    for fig, pct, line in zip(nodes, cpu_pct, last):
        fig["cpu_pct"] = pct
        fig["final"] = line
    return {"nodes": nodes, "cpu_pct_total": sum(cpu_pct), "window_s": t1 - t0}


def _fleet_node(k: int, cpu: int | None, window_s: float, start: Any, done: Any, conn: Any) -> None:
    """One node of the virtual fleet, in a process of its own (pinned to ``cpu``): built, warmed up, started with the
    others (``start``), run for ``window_s``; its figures to ``conn``, then it waits for ``done``."""
    pin(cpu)
    from vimu.firmware_sim.clock import RealClock

    counts: dict[int, int] = {}

    def count(msg: can.Message) -> None:
        counts[msg.arbitration_id] = counts.get(msg.arbitration_id, 0) + 1

    with can.Bus(interface="virtual", channel=f"bench-node-cost-{os.getpid()}", receive_own_messages=False) as bus:
        node = Node(RealClock(), port=bus, sink=count)
        node.run(cycles=50)
        start.wait()
        node.scheduler.restart()  # the timer grid from now: the wait at the start line is no late cycle
        st = node.scheduler.stats
        cycles0, stalls0, overruns0, errors0 = st.cycles, st.host_stalls, st.overruns, node.send_errors
        counts.clear()
        stamps: list[int] = []
        node.scheduler.on_cycle = lambda s: stamps.append(s.cycle_start_ns)
        t0 = time.monotonic()
        node.run(duration_s=window_s)
        span = time.monotonic() - t0
    starts = np.array(stamps, dtype=np.int64)
    periods_ms = np.diff(starts) / 1e6 if len(starts) > 1 else np.array([float("nan")])
    cycles = st.cycles - cycles0
    lost = sum(max(0, cycles - counts.get(fid, 0)) for fid in DATA_IDS) + node.send_errors - errors0
    conn.send({"node": k, "cycles": cycles, "frames": sum(counts.values()), "frames_lost": lost,
               "ticks_dropped": max(0, round((starts[-1] - starts[0]) / 1e9 / PERIOD_S) - (cycles - 1)),
               "mean_period_ms": float((starts[-1] - starts[0]) / 1e6 / (len(starts) - 1)),
               "period_p50_ms": float(np.median(periods_ms)), "period_p99_ms": float(np.percentile(periods_ms, 99)),
               "period_max_ms": float(np.max(periods_ms)), "host_stalls": st.host_stalls - stalls0,
               "overruns": st.overruns - overruns0, "lateness_max_ms": st.max_lateness_ns / 1e6, "window_s": span})
    conn.close()
    done.wait()


def run_virtual_fleet(n: int, window_s: float, cpu: int | None) -> dict[str, Any]:
    """``n`` nodes on virtual buses of their own, in processes of their own pinned to ``cpu``, started together."""
    ctx = mp.get_context("spawn")
    start, done = ctx.Barrier(n + 1), ctx.Event()
    pipes = [ctx.Pipe(duplex=False) for _ in range(n)]
    procs = [ctx.Process(target=_fleet_node, args=(k, cpu, window_s, start, done, w), daemon=True)
             for k, (_, w) in enumerate(pipes)]
    for p in procs:
        p.start()
    try:
        start.wait(timeout=START_TIMEOUT_S)
    except threading.BrokenBarrierError:  # a node did not come up
        done.set()
        return {"error": "a node did not start", "stderr": [f"exit {p.exitcode}" for p in procs]}
    c0, t0 = [cpu_s(p.pid) for p in procs], time.monotonic()
    nodes = [r.recv() for r, _ in pipes]
    c1, t1 = [cpu_s(p.pid) for p in procs], time.monotonic()
    done.set()
    for p in procs:
        p.join(30)
    for fig, a, b in zip(nodes, c0, c1):
        fig["cpu_pct"] = 100.0 * (b - a) / (t1 - t0)
        fig["group"] = f"virtual {fig['node']}"
    return {"nodes": nodes, "cpu_pct_total": sum(x["cpu_pct"] for x in nodes), "window_s": t1 - t0}


def reference_tasks_pct(cycles: int) -> float:
    """The firmware's three tasks alone: the node on the virtual clock and a virtual bus (no sleeping, no receive
    path), its CPU per 10 ms cycle in % of a core, measured here and now."""
    with can.Bus(interface="virtual", channel="bench-node-cost", receive_own_messages=False) as port:
        node = Node(VirtualClock(), port=port)
        node.run(cycles=200)  # warm-up
        c0 = time.thread_time()
        node.run(cycles=cycles)
        return 100.0 * (time.thread_time() - c0) / cycles / PERIOD_S


def paced_pct(work: Any, cycles: int) -> float:
    """CPU of ``work()`` run once every 10 ms (a sleep to each tick of a grid in between), as % of a core: what the
    same work costs at the node's rate on this host, where the caches are cold again after 10 ms of other
    programs. The sleep's own cost is in it (``work`` doing nothing measures that)."""
    c0, t0 = time.thread_time(), time.perf_counter()
    tick = t0
    for _ in range(cycles):
        tick += PERIOD_S
        left = tick - time.perf_counter()
        if left > 0:
            time.sleep(left)
        work()
    return 100.0 * (time.thread_time() - c0) / (time.perf_counter() - t0)


def floors_pct(cycles: int) -> dict[str, float]:
    """What the parts the node cannot do without cost at 100 Hz on this host, measured here and now: waking every
    10 ms; encoding one cycle's data frames through cantools (``Frames.encode``, the node's own values) and handing
    them to a python-can bus (virtual: no transport); the firmware's three tasks (the node on the virtual clock, one
    cycle per tick) on that bus."""
    with can.Bus(interface="virtual", channel="bench-node-cost-floor", receive_own_messages=False) as port:
        node = Node(VirtualClock(), port=port)
        node.run(cycles=200)
        decoded = [node.frames.decode(m, decode_choices=False) for m in _one_cycles_frames(node)]
        names = [d.name for d in decoded if d is not None]
        signals = [d.signals for d in decoded if d is not None]

        def transmit() -> None:
            for name, values in zip(names, signals):
                port.send(node.frames.encode(name, values))

        return {"wake": round(paced_pct(lambda: None, cycles), 2),
                "encode_and_send": round(paced_pct(transmit, cycles), 2),
                "tasks": round(paced_pct(lambda: node.run(cycles=1), cycles), 2)}


def _one_cycles_frames(node: Node) -> list[can.Message]:
    """The data frames of one of ``node``'s cycles (IMU_Accel ... IMU_MagRaw), as it sent them."""
    sent: list[can.Message] = []
    node.sink = sent.append
    node.run(cycles=1)
    node.sink = None
    return [m for m in sent if m.arbitration_id in DATA_IDS]


def summary(run: dict[str, Any]) -> dict[str, Any]:
    nodes = run["nodes"]
    return {
        "nodes": len(nodes), "window_s": round(run["window_s"], 2), "cpu_pct_total": round(run["cpu_pct_total"], 2),
        "cpu_pct_per_node": round(run["cpu_pct_total"] / len(nodes), 2),
        "mean_period_ms": round(float(np.mean([x["mean_period_ms"] for x in nodes])), 4),
        "mean_period_max_ms": round(float(np.max([x["mean_period_ms"] for x in nodes])), 4),
        "period_p99_ms_max": round(float(np.max([x["period_p99_ms"] for x in nodes])), 3),
        "frames": sum(x["frames"] for x in nodes), "frames_lost": sum(x["frames_lost"] for x in nodes),
        "ticks_dropped": sum(x["ticks_dropped"] for x in nodes), "host_stalls": sum(x["host_stalls"] for x in nodes),
        "overruns": sum(x["overruns"] for x in nodes),
    }


def main(argv: list[str] | None = None) -> int:
    try:
        return _main(argv)
    except BusSelectionError as exc:  # a --group that is no multicast group
        print(f"bench_node_cost: error: {exc}", file=sys.stderr)
        return 2


def _main(argv: list[str] | None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--alone-s", type=float, default=30.0, help="the single node's window, s (default 30)")
    ap.add_argument("--nodes", type=int, default=20, help="nodes in the fleet (default 20; 0: no fleet)")
    ap.add_argument("--fleet-s", type=float, default=60.0, help="the fleet's window, s (default 60)")
    ap.add_argument("--cpu", type=int, default=1, help="the core the nodes are pinned to (default 1; -1: none)")
    ap.add_argument("--spin-variants", default="0",
                    help="the single node again with these --spin-us values, comma-separated (default 0; '': none)")
    ap.add_argument("--group", default=FIRST_GROUP,
                    help=f"the first node's udp_multicast group; the next ones count up its last byte (default "
                         f"{FIRST_GROUP})")
    ap.add_argument("--fleet-bus", choices=("virtual", "udp"), default="virtual",
                    help="the fleet's buses: python-can virtual buses, a process each (default), or vimu run on "
                         "udp_multicast groups of their own, checked by a listener")
    ap.add_argument("--quick", action="store_true", help="3 s windows, 3 nodes (for scripts and the tests)")
    ap.add_argument("--json", action="store_true", help="print JSON only")
    args = ap.parse_args(argv)
    if args.quick:
        args.alone_s, args.fleet_s, args.nodes, args.spin_variants = 3.0, 3.0, min(args.nodes, 3), ""
    cpu = None if args.cpu < 0 else args.cpu
    others = sorted(set(os.sched_getaffinity(0)) - {cpu}) if cpu is not None else []
    if others:
        os.sched_setaffinity(0, set(others))  # the listener off the nodes' core
    reference = reference_tasks_pct(300 if args.quick else 3000)
    out: dict[str, Any] = {"cpu": cpu, "reference_tasks_pct": round(reference, 2)}
    if cpu is not None:  # the floors on the nodes' core, as they run there
        os.sched_setaffinity(0, {cpu})
    out["floors_at_100hz_pct"] = floors_pct(100 if args.quick else 1500)
    if others:
        os.sched_setaffinity(0, set(others))
    variants = [("auto", [])] + [(v, ["--spin-us", v]) for v in args.spin_variants.split(",") if v.strip()]
    alone = {}
    for k, (name, extra) in enumerate(variants):
        run = run_nodes(1, args.alone_s, cpu, extra, args.group, offset=k)
        if "error" in run:
            print(json.dumps(run) if args.json else f"the node did not start: {run['stderr']}")
            return 2
        alone[name] = {**summary(run), "lateness_max_ms": run["nodes"][0]["lateness_max_ms"],
                       "period_p50_ms": round(run["nodes"][0]["period_p50_ms"], 4)}
        alone[name]["cpu_over_reference"] = round(alone[name]["cpu_pct_total"] / out["reference_tasks_pct"], 2)
    run = run_virtual_fleet(1, args.alone_s, cpu)
    if "error" in run:
        print(json.dumps(run) if args.json else "the node on a virtual bus did not start")
        return 2
    alone["virtual bus"] = {**summary(run), "lateness_max_ms": round(run["nodes"][0]["lateness_max_ms"], 3),
                            "period_p50_ms": round(run["nodes"][0]["period_p50_ms"], 4)}
    alone["virtual bus"]["cpu_over_reference"] = round(alone["virtual bus"]["cpu_pct_total"]
                                                       / out["reference_tasks_pct"], 2)
    out["alone"] = alone
    if args.nodes > 0:
        run = (run_virtual_fleet(args.nodes, args.fleet_s, cpu) if args.fleet_bus == "virtual"
               else run_nodes(args.nodes, args.fleet_s, cpu, [], args.group, offset=len(variants)))
        if "error" in run:
            print(json.dumps(run) if args.json else f"a node of the fleet did not start: {run['stderr']}")
            return 2
        out["fleet"] = {**summary(run), "bus": args.fleet_bus}
        out["fleet_nodes"] = run["nodes"]
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    print(f"reference: the firmware's three tasks alone (virtual clock, virtual bus): {out['reference_tasks_pct']:.2f} "
          f"% of a core")
    fl = out["floors_at_100hz_pct"]
    print(f"the same at 100 Hz on this host (a sleep to each 10 ms tick between cycles: cold caches), core {cpu}: "
          f"the tasks {fl['tasks']:.2f} %; of which encoding a cycle's data frames through cantools and handing them "
          f"to python-can {fl['encode_and_send']:.2f} %; waking every 10 ms {fl['wake']:.2f} %")
    for name, a in alone.items():
        how = ("on a virtual bus, no transport" if name == "virtual bus"
               else f"vimu run on udp_multicast, --spin-us {name}")
        print(f"one node alone ({how}, {a['window_s']:.0f} s, core {cpu}): {a['cpu_pct_total']:.2f} % of a "
              f"core = {a['cpu_over_reference']:.2f} x the reference   [target <= 3 %: "
              f"{'ok' if a['cpu_pct_total'] <= 3 else 'MISSED'}]; period p50 {a['period_p50_ms']:.3f} ms, p99 "
              f"{a['period_p99_ms_max']:.3f} ms, lateness max {a['lateness_max_ms']:.2f} ms, host stalls "
              f"{a['host_stalls']}, frames lost {a['frames_lost']}")
    if "fleet" in out:
        f = out["fleet"]
        ok = f["frames_lost"] == 0 and f["ticks_dropped"] == 0 and abs(f["mean_period_max_ms"] - 10.0) < 0.01
        print(f"{f['nodes']} nodes on core {cpu} ({f['bus']} buses), {f['window_s']:.0f} s: "
              f"{f['cpu_pct_total']:.1f} % of the core "
              f"({f['cpu_pct_per_node']:.2f} % each); mean period {f['mean_period_ms']:.4f} ms (worst node "
              f"{f['mean_period_max_ms']:.4f}), period p99 up to {f['period_p99_ms_max']:.2f} ms; frames "
              f"{f['frames']}, lost {f['frames_lost']}; ticks dropped {f['ticks_dropped']}; host stalls "
              f"{f['host_stalls']}; overruns {f['overruns']}   [target: real time, no frame lost: "
              f"{'ok' if ok else 'MISSED'}]")
        print(f"  {'group':<16}{'cpu %':>7}{'mean ms':>10}{'p99 ms':>8}{'max ms':>8}{'lost':>6}{'dropped':>8}"
              f"{'stalls':>7}{'overruns':>9}")
        for x in out["fleet_nodes"]:
            print(f"  {x['group']:<16}{x['cpu_pct']:>7.2f}{x['mean_period_ms']:>10.4f}{x['period_p99_ms']:>8.2f}"
                  f"{x['period_max_ms']:>8.2f}{x['frames_lost']:>6d}{x['ticks_dropped']:>8d}{x['host_stalls']:>7d}"
                  f"{x['overruns']:>9d}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
