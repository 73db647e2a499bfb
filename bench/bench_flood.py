"""A flooded bus (issue 12, section 2): does the node keep its 10 ms cycle and answer a config request within 50 ms?

    python bench/bench_flood.py [--seconds 60] [--json]          # python-can's in-process virtual bus
    bash bench/in-vm.sh bench/bench_flood.py --vcan [--seconds 60] [--json]   # SocketCAN vcan0 in the VM

The flood (vimu.hil.flood): 8,000 frames/s of foreign IDs (random standard IDs the node neither hears nor sends) and
1,000 frames/s on 0x0E5, a mix of parameter Gets, unknown commands, wrong DLCs, BadRequests and other nodes' answers --
requests that need no unlock. Never a wrong Unlock key: three in a row trip the brute-force lockout (Busy for 10 s and
more), which would measure the lockout, not the flood. Every ``--burst-every`` s a burst of ``--burst`` wheel-speed
frames (an ID the node accepts) overflows the RX FIFO (64 frames between two services): RxOverflowCount in IMU_Health.
Paced on a 1 ms grid, bounded in time (``--seconds``) and in count (1.5 x the nominal frames).

A legitimate client sends a Get (``rate``) every ``--client-every`` s and times it from its send to the answer's
arrival: p50/p99/max latency against the 50 ms goal. The node's cycle: the median and p99 of its periods (the
virtual bus: the scheduler's own start-to-start periods; vcan0: the kernel timestamps of its IMU_Accel frames, and
the node's own final status line). RSS at the flood's start and end (memory flat: the growth).

1. virtual (default): the node (``Node`` on ``RealClock``) in a thread, the flooder in another thread, the client
   in the main thread, all on one python-can virtual channel. They share the interpreter's GIL: a flooder in another
   process cannot reach an in-process virtual bus, so this is the faithful arrangement, and the harder one for the
   node (the flooder's Python competes with it for the one interpreter lock). RSS is the whole process's.
2. ``--vcan`` (in the VM of ../shared/vcan-vm, whose CPU is emulated, about 14x slower than the host): the node as
   ``vimu run`` runs it (``python -m vimu run``, on vcan0 by itself, through the reopening Link), the flooder a
   process of its own (python-can socketcan, pre-built frames written to its socket), the client this process
   (python-can socketcan, kernel filters 0x0E5, 0x100, IMU_Health). RSS is the node process's. The kernel's receive
   filter drops the foreign IDs before the node sees them (as the board's CAN controller does).
   ``--cangen``: the flood from can-utils' ``cangen`` instead (C; the emulated CPU cannot run a Python flooder at
   9,000 frames/s beside the node): four generators of 2,000 frames/s on fixed foreign IDs, and on 0x0E5 a Get and an
   unknown command at 500 frames/s each; bounded by ``-n``. The answers are counted by this process.

Figures only, nothing asserted; exit 0 (2 when the node never started). Never on udp_multicast.
"""
from __future__ import annotations

import argparse
import array
import builtins
import json
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any


import can

from vimu.firmware_sim.clock import RealClock
from vimu.firmware_sim.frames import CONFIG_ID, Frames
from vimu.firmware_sim.node import RX_FIFO_DEPTH, Node
from vimu.firmware_sim.protocol import COMMANDS, filler_values
from vimu.hil.flood import FloodCounts, collect_answers, percentile, run_flood, timed_request

REPO = Path(__file__).resolve().parents[1]
FOREIGN_RATE = 8000.0
CONFIG_RATE = 1000.0
GOAL_LATENCY_S = 0.050
PERIOD_S = 0.010
VCAN = "vcan0"
FRAMES = Frames()
HEALTH_ID = FRAMES.frame_id("IMU_Health")
ACCEL_ID = FRAMES.frame_id("IMU_Accel")


def rss_kb(pid: int | str = "self") -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return -1


def _health(data: bytes | None) -> dict[str, Any]:
    if data is None:
        return {}
    d = FRAMES.decode(can.Message(arbitration_id=HEALTH_ID, data=data, is_extended_id=False))
    return dict(d.signals) if d is not None else {}


def _stats_ms(values_s: list[float]) -> dict[str, float]:
    return {"p50": percentile(values_s, 0.5) * 1e3, "p99": percentile(values_s, 0.99) * 1e3,
            "max": (max(values_s) if values_s else float("nan")) * 1e3, "n": len(values_s)}


class Client:
    """The legitimate client: a timed Get every ``every`` s until ``until`` (monotonic), bounded in count."""

    def __init__(self, bus: can.BusABC, every: float, timeout: float = 1.0) -> None:
        self.bus, self.every, self.timeout = bus, every, timeout
        self.latencies: list[float] = []
        self.timeouts = 0
        self.accel_ts: list[float] = []
        self.last_health: bytes | None = None
        #: the node's answers to other requests than this client's (the flood's, with --cangen)
        self.flood_answers = 0

    def other(self, m: can.Message) -> None:
        if m.arbitration_id == CONFIG_ID and len(m.data) > 1 and m.data[1] & 1:
            self.flood_answers += 1
        elif m.arbitration_id == ACCEL_ID:
            self.accel_ts.append(m.timestamp)
        elif m.arbitration_id == HEALTH_ID:
            self.last_health = bytes(m.data)

    def run(self, until: float, guard: threading.Lock | None = None) -> None:
        nxt = time.monotonic()
        for _ in range(int((until - nxt) / self.every) + 2):
            nxt += self.every
            while time.monotonic() < nxt:  # the frames meanwhile (timestamps, health), without busy-waiting
                m = self.bus.recv(max(0.0, min(0.02, nxt - time.monotonic())))
                if m is not None:
                    self.other(m)
            if time.monotonic() >= until:
                return
            if guard is not None:
                with guard:
                    dt, _ = timed_request(self.bus, self.timeout, self.other)
            else:
                dt, _ = timed_request(self.bus, self.timeout, self.other)
            if dt is None:
                self.timeouts += 1
            else:
                self.latencies.append(dt)


# --- 1. the virtual bus --------------------------------------------------------------------------------------------
def bench_virtual(args: argparse.Namespace) -> dict[str, Any]:
    channel = f"bench-flood-{uuid.uuid4().hex}"
    node_bus = can.Bus(interface="virtual", channel=channel)
    flood_bus = can.Bus(interface="virtual", channel=channel)
    client_bus = can.Bus(interface="virtual", channel=channel)
    node = Node(RealClock(), port=node_bus)
    periods = array.array("q")  # 8 bytes a cycle: 48 kB in 60 s, inside the RSS figure
    measuring = {"on": False}

    def on_cycle(s: Any) -> None:
        if measuring["on"]:
            periods.append(s.stats.last_period_ns)

    node.scheduler.on_cycle = on_cycle
    stop = threading.Event()
    runner = threading.Thread(target=node.run, kwargs={"duration_s": args.seconds + 120.0,
                                                       "should_stop": stop.is_set}, daemon=True)
    runner.start()
    time.sleep(args.warmup)
    guard = threading.Lock() if args.guard else None
    counts: list[FloodCounts] = []
    rss: list[tuple[float, int]] = [(0.0, rss_kb())]
    t0 = time.monotonic()
    measuring["on"] = True
    flooder = threading.Thread(target=lambda: counts.append(run_flood(
        flood_bus.send, lambda: flood_bus.recv(0.0), args.seconds, args.foreign_rate, args.config_rate, args.burst,
        args.burst_every, seed=args.seed, health_id=HEALTH_ID, guard=guard)), daemon=True)
    flooder.start()
    client = Client(client_bus, args.client_every)
    sampler_stop = threading.Event()

    def sample_rss() -> None:
        while not sampler_stop.wait(10.0):
            rss.append((time.monotonic() - t0, rss_kb()))

    sampler = threading.Thread(target=sample_rss, daemon=True)
    sampler.start()
    client.run(t0 + args.seconds, guard)
    flooder.join(args.seconds + 30.0)
    measuring["on"] = False
    c = counts[0] if counts else FloodCounts()
    collect_answers(lambda: flood_bus.recv(0.0), c, 0.3)
    rss.append((time.monotonic() - t0, rss_kb()))
    sampler_stop.set()
    stop.set()
    runner.join(10.0)
    for b in (client_bus, flood_bus, node_bus):
        b.shutdown()
    per = [p * 1e-9 for p in periods]
    return {"bus": "virtual (in-process, flooder thread)", "flood": vars(c) | {"last_health": None},
            "cycle_ms": _stats_ms(per), "cycle_source": "the node's scheduler periods",
            "overruns": node.scheduler.stats.overruns, "host_stalls": node.scheduler.stats.host_stalls,
            "latency_ms": _stats_ms(client.latencies), "timeouts": client.timeouts,
            "rx_overflow_health": _health(c.last_health).get("RxOverflowCount"), "rx_overflow_node": node.rx_overflows,
            "requests_handled": node.server.requests, "rss_kb": rss, "rss_of": "the bench process"}


# --- 2. SocketCAN vcan0 ---------------------------------------------------------------------------------------------
def _vcan_flooder(seconds: float, rates: tuple[float, float], burst: int, burst_every: float, seed: int, ready: Any,
                  out: Any) -> None:
    from can.interfaces.socketcan.socketcan import build_can_frame

    bus = can.Bus(interface="socketcan", channel=VCAN,
                  can_filters=[{"can_id": CONFIG_ID, "can_mask": 0x7FF, "extended": False}])
    sock = bus.socket  # type: ignore[attr-defined]
    cache: dict[int, bytes] = {}

    def send(m: can.Message) -> None:
        b = cache.get(id(m))
        if b is None:
            b = cache[id(m)] = build_can_frame(m)
        try:
            sock.send(b)
        except OSError as exc:
            raise can.CanOperationError(str(exc)) from exc

    ready.wait(60)
    c = run_flood(send, lambda: bus.recv(0.0), seconds, rates[0], rates[1], burst, burst_every, seed=seed)
    collect_answers(lambda: bus.recv(0.0), c, 1.0)
    out.put(vars(c) | {"last_health": None})
    bus.shutdown()


def _cangen(seconds: float, foreign_rate: float, config_rate: float) -> tuple[list[subprocess.Popen], FloodCounts]:
    """The flood from can-utils' cangen processes, each bounded in count (-n) to ``seconds`` at its rate."""
    procs: list[subprocess.Popen] = []
    ids = [i for i in (0x321, 0x456, 0x5A5, 0x6E1) if i not in FRAMES.output_ids()]
    code = COMMANDS["AccelRange"]
    get = FRAMES.encode("IMU_Config", {"Command": code, "Response": 0, "Write": 0, "ErrorCode": 0,
                                       **filler_values(code)}, scaling=False).data.hex()
    unknown = "c8" + "00" * 7  # command 200: no such command (NACK UnknownCommand)
    jobs: list[tuple[str, str | None, float]] = [(f"{i:03X}", None, foreign_rate / len(ids)) for i in ids]
    jobs += [("0E5", get, config_rate / 2), ("0E5", unknown, config_rate / 2)]
    for can_id, data, rate in jobs:
        if rate <= 0:
            continue
        argv = ["cangen", VCAN, "-I", can_id, "-L", "8", "-D", data or "r", "-g", f"{1000.0 / rate:.3f}",
                "-n", str(int(rate * seconds))]
        procs.append(subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
    c = FloodCounts()
    c.config = int(config_rate * seconds)
    c.foreign = int(foreign_rate * seconds)
    return procs, c


def _tx_packets() -> int:
    return int(Path(f"/sys/class/net/{VCAN}/statistics/tx_packets").read_text())


def bench_vcan(args: argparse.Namespace) -> dict[str, Any] | None:
    if not Path("/sys/class/net", VCAN).exists():
        print(f"no {VCAN} here: run it in the vcan VM (bash bench/in-vm.sh bench/bench_flood.py --vcan)")
        return None
    tmp = Path(tempfile.mkdtemp(prefix="bench-flood-"))
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    env["PYTHONPATH"] = str(REPO)
    # as the VM suite runs it (.ci/vcan-tests): numba's first compile on the emulated CPU, with a fresh cache at
    # every boot, would stall the node for minutes; the bus behaviour is the same
    env.setdefault("VIMU_JIT", "0")
    err = (tmp / "node.stderr").open("wb")
    node = subprocess.Popen([sys.executable, "-m", "vimu", "run", "--quiet", "--config-store", str(tmp / "ee.json")],
                            cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=err)
    filters = [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in (CONFIG_ID, ACCEL_ID, HEALTH_ID)]
    bus = can.Bus(interface="socketcan", channel=VCAN, can_filters=filters)
    try:
        deadline = time.monotonic() + 180.0
        while time.monotonic() < deadline:
            m = bus.recv(0.5)
            if m is not None and m.arbitration_id == ACCEL_ID:
                break
            if node.poll() is not None:
                break
        else:
            m = None
        if m is None or node.poll() is not None:
            print("the node did not start:\n" + (tmp / "node.stderr").read_text(errors="replace"))
            return None
        time.sleep(args.warmup)
        ctx = mp.get_context("spawn")
        ready, out = ctx.Event(), ctx.Queue()
        proc = None
        if not args.cangen:
            proc = ctx.Process(target=_vcan_flooder, args=(args.seconds, (args.foreign_rate, args.config_rate),
                                                           args.burst, args.burst_every, args.seed, ready, out))
            proc.start()
            time.sleep(5.0)  # the flooder's interpreter starts (slowly, in the VM)
        client = Client(bus, args.client_every)
        for _ in range(100_000):  # what queued up meanwhile
            if bus.recv(0.0) is None:
                break
        tx0 = _tx_packets()
        rss = [(0.0, rss_kb(node.pid))]
        t0 = time.monotonic()
        ready.set()
        gens, gen_counts = _cangen(args.seconds, args.foreign_rate, args.config_rate) if args.cangen else ([], None)
        # the client, with an RSS sample of the node every 10 s
        end = t0 + args.seconds
        while time.monotonic() < end:
            client.run(min(end, time.monotonic() + 10.0))
            rss.append((time.monotonic() - t0, rss_kb(node.pid)))
        if proc is not None:
            flood = out.get(timeout=60.0)
            proc.join(30.0)
        else:
            for g in gens:
                try:
                    g.wait(30.0)
                except subprocess.TimeoutExpired:
                    g.kill()
            assert gen_counts is not None
            gen_counts.expected, gen_counts.answers = gen_counts.config, client.flood_answers
            gen_counts.seconds = time.monotonic() - t0
            gen_counts.kinds = {"get": gen_counts.config // 2, "unknown command": gen_counts.config // 2}
            flood = vars(gen_counts) | {"from": "cangen (nominal counts: -n of each generator)"}
        tx = _tx_packets() - tx0
        elapsed = time.monotonic() - t0
        for _ in range(50):  # the IMU_Health frames after the flood
            m = bus.recv(0.05)
            if m is not None:
                client.other(m)
        rss.append((time.monotonic() - t0, rss_kb(node.pid)))
    finally:
        if node.poll() is None:
            node.send_signal(signal.SIGTERM)
        try:
            node.wait(30.0)
        except subprocess.TimeoutExpired:
            node.kill()
            node.wait()
        bus.shutdown()
        err.close()
    text = (tmp / "node.stderr").read_text(errors="replace")
    final = [ln for ln in text.splitlines() if "stopped after" in ln]
    ts = client.accel_ts
    per = [b - a for a, b in zip(ts, ts[1:])]
    return {"bus": f"SocketCAN {VCAN} (flooder process)", "flood": flood, "vcan_tx_packets_per_s": tx / elapsed,
            "cycle_ms": _stats_ms(per), "cycle_source": "kernel timestamps of IMU_Accel (0x100)",
            "node_final_status": final[-1] if final else None,
            "latency_ms": _stats_ms(client.latencies), "timeouts": client.timeouts,
            "rx_overflow_health": _health(client.last_health).get("RxOverflowCount"),
            "tx_fail_health": _health(client.last_health).get("TxFailCount"),
            "rss_kb": rss, "rss_of": "the node process"}


def report(r: dict[str, Any], seconds: float, stream: Any = None) -> None:
    nominal_f, nominal_c = r["rates"]["foreign"] or 1.0, r["rates"]["config"] or 1.0
    def print(*a: Any) -> None:  # noqa: A001 - the report's lines, to ``stream``
        builtins.print(*a, file=stream if stream is not None else sys.stdout)

    f = r["flood"]
    secs = f["seconds"] or seconds
    print(f"{r['bus']}, {secs:.1f} s:")
    print(f"  flood: foreign {f['foreign'] / secs:,.0f} frames/s (x{f['foreign'] / secs / nominal_f:.2f} of "
          f"{nominal_f:,.0f}), 0x0E5 {f['config'] / secs:,.0f} frames/s (x{f['config'] / secs / nominal_c:.2f} of "
          f"{nominal_c:,.0f}; "
          f"{f['kinds']}), {f['bursts']} bursts ({f['burst_frames']} frames), send errors {f['send_errors']}")
    if "vcan_tx_packets_per_s" in r:
        print(f"  vcan0 tx_packets: {r['vcan_tx_packets_per_s']:,.0f} frames/s on the bus (everyone's)")
    print(f"  the flood's requests: {f['expected']} to be answered, {f['answers']} answers "
          f"({f['answers'] / max(f['expected'], 1):.1%})")
    cyc = r["cycle_ms"]
    print(f"  node cycle ({r['cycle_source']}, {cyc['n']} periods): p50 {cyc['p50']:.3f} ms "
          f"(x{cyc['p50'] / (PERIOD_S * 1e3):.3f} of 10 ms), p99 {cyc['p99']:.3f} ms, max {cyc['max']:.1f} ms")
    if r.get("node_final_status"):
        print(f"  node's own: {r['node_final_status']}")
    if "overruns" in r:
        print(f"  overruns {r['overruns']}, host stalls {r['host_stalls']}")
    lat = r["latency_ms"]
    print(f"  config Get latency ({lat['n']} answered, {r['timeouts']} timeouts of 1 s): p50 {lat['p50']:.2f} ms "
          f"(x{lat['p50'] / (GOAL_LATENCY_S * 1e3):.2f} of 50 ms), p99 {lat['p99']:.2f} ms "
          f"(x{lat['p99'] / (GOAL_LATENCY_S * 1e3):.2f}), max {lat['max']:.2f} ms (x{lat['max'] / 50:.2f})")
    extra = f", the node's own count {r['rx_overflow_node']}" if "rx_overflow_node" in r else ""
    print(f"  RX FIFO overflows: IMU_Health.RxOverflowCount {r['rx_overflow_health']}{extra} "
          f"(FIFO {RX_FIFO_DEPTH} frames)")
    rss = r["rss_kb"]
    growth = rss[-1][1] - rss[0][1]
    print(f"  RSS ({r['rss_of']}): start {rss[0][1] / 1024:.1f} MB, end {rss[-1][1] / 1024:.1f} MB, growth "
          f"{growth / 1024:+.2f} MB ({growth / max(rss[0][1], 1):+.1%}); samples "
          + ", ".join(f"{t:.0f}s {kb / 1024:.1f}" for t, kb in rss))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60.0, help="the flood's length (default 60)")
    ap.add_argument("--vcan", action="store_true", help="on SocketCAN vcan0 (in the VM: bash bench/in-vm.sh ...)")
    ap.add_argument("--foreign-rate", type=float, default=FOREIGN_RATE, help="foreign frames/s (default 8000)")
    ap.add_argument("--config-rate", type=float, default=CONFIG_RATE, help="0x0E5 frames/s (default 1000)")
    ap.add_argument("--burst", type=int, default=3 * RX_FIFO_DEPTH, help="frames in each overflow burst")
    ap.add_argument("--burst-every", type=float, default=5.0, help="seconds between bursts (0: none)")
    ap.add_argument("--client-every", type=float, default=0.1, help="seconds between the client's Gets")
    ap.add_argument("--warmup", type=float, default=2.0, help="seconds the node runs before the flood")
    ap.add_argument("--guard", action="store_true",
                    help="virtual: the client's request never goes out into a burst (as tests/test_flood.py)")
    ap.add_argument("--cangen", action="store_true", help="--vcan: the flood from can-utils' cangen processes")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="the figures as JSON on stdout")
    args = ap.parse_args(argv)
    if not 0 < args.seconds <= 3600:
        ap.error("--seconds: 0 < S <= 3600")
    print(f"python-can {can.__version__}, Python {sys.version.split()[0]}, {os.cpu_count()} CPUs, load "
          f"{os.getloadavg()[0]:.1f}; flood {args.foreign_rate:,.0f} foreign + {args.config_rate:,.0f} 0x0E5 "
          f"frames/s for {args.seconds:g} s", file=sys.stderr)
    r = bench_vcan(args) if args.vcan else bench_virtual(args)
    if r is None:
        return 2
    r["rates"] = {"foreign": args.foreign_rate, "config": args.config_rate}
    report(r, args.seconds, sys.stderr if args.json else sys.stdout)
    if args.json:
        print(json.dumps(r, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
