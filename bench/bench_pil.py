"""Processor-in-the-loop benchmark: lockstep steps/s per transport, real-time late inputs, deviation node vs model.

    python bench/bench_pil.py [--steps 30000] [--realtime-s 60] [--transports virtual,udp,vcan] [--json]
    python bench/bench_pil.py -i udp_multicast -c 239.74.207.50       # one bus of your choice (-i/-c/-b)
    bash bench/in-vm.sh bench/bench_pil.py --transports vcan          # SocketCAN vcan0 in ../shared/vcan-vm

Every leg is one ``vimu.hil.pil.PilSession`` (what ``vimu pil`` runs) against one node, the node started as the pytest
plugin starts it (``vimu.tools.pytest_plugin.NodeHandle``: in this process for ``virtual``, ``python -m vimu run``
in another process otherwise, each with its own temporary configuration store):

1. Reference, same process: the cost of one lockstep step offline (host sensor models + encode, the node's cycle
   with its 9 frames encoded, the in-process model's cycle, the host's decode; no bus), us/step, and the steps/s
   that would give; every bus figure is printed with its ratio to it.
2. Lockstep, ``--steps`` of the ride scenario with ``ekf-gps`` (30,000 steps = 300 s, about 2.5 laps): steps/s
   (ratio to real time, to the issue's target, to the offline reference), steps answered and lost, and the
   deviation node vs model per angle (max, RMS, deg).
   - ``virtual``: python-can's in-process virtual bus, the node in a thread (target 5,000 steps/s).
   - ``udp``: udp_multicast between two processes on a group of this run's own, ``hop_limit=0`` (host-local:
     nothing leaves the machine; target 2,000 steps/s, 0 lost). Lockstep traffic is flow-controlled (at most
     ``vimu.hil.pil.WINDOW`` steps in flight, bounded in steps and in time), not a flood.
   - ``vcan``: SocketCAN vcan0 between two processes, where it exists (in the VM).
3. Real time, ``--realtime-s`` of the sine scenario at 100 Hz on the first of udp / vcan there is: inputs late (%
   of the node's cycles that found no new step), answered, deviation (target <= 0.1 % late on an idle host).
4. The node's states of the lockstep legs compared with each other: the deviation must be the same on every
   transport, because the node runs deterministically on the frames' integers (max |difference|, deg).

``-i/-c/-b`` (as every program takes them, python-can's configuration below them): the legs run on that one bus
instead of ``--transports`` (transport ``bus``; udp_multicast gets ``hop_limit=0`` and its group's port). Figures
only, nothing asserted; ``--json`` prints JSON only; exit 0 (2 for a bad bus option).
"""
from __future__ import annotations

import argparse
import json
import os
import random
import sys
import tempfile
import time
from pathlib import Path
from typing import Any


import numpy as np

from vimu.firmware_sim import filters, scenarios
from vimu.tools import argtypes
from vimu.firmware_sim.bus import BusChoice, choose, open_bus, vcan0_exists
from vimu.tools.busargs import add_bus_arguments
from vimu.firmware_sim.errors import BusSelectionError
from vimu.firmware_sim.clock import VirtualClock
from vimu.firmware_sim.config import Config
from vimu.firmware_sim.frames import Frames
from vimu.firmware_sim.node import Node
from vimu.firmware_sim.sensors.bmi160 import Bmi160Noise
from vimu.firmware_sim.sensors.pil import MODES
from vimu.hil.pil import WINDOW, HostSensors, PilResult, PilSession
from vimu.tools.pytest_plugin import NodeHandle

TARGET = {"virtual": 5000.0, "udp": 2000.0, "vcan": None}
REAL_TIME_STEPS_S = 100.0
#: no leg runs longer than this, whatever --steps says (bounded in count and in time)
LEG_TIMEOUT_S = 300.0


class _Sink:
    def __init__(self) -> None:
        self.out: list[Any] = []

    def send(self, msg: Any, timeout: float | None = None) -> None:
        self.out.append(msg)

    def recv(self, timeout: float | None = None) -> None:
        return None

    def set_filters(self, filters: Any) -> None:
        pass


def offline_reference(filter_name: str, steps: int = 2000, repeats: int = 3) -> float:
    """us per lockstep step without a bus (best of ``repeats``): host, node with transmit, model, host decode."""
    cfg = Config()
    cfg.set("filter", filters.CODES[filter_name])
    best = []
    for _ in range(repeats):
        host = HostSensors(scenarios.make("ride"), cfg)
        nodes = []
        for transmit in (True, False):
            port: Any = _Sink() if transmit else None  # a bus that keeps what is sent
            n = Node(VirtualClock(), transmit=transmit, noise=Bmi160Noise.none(), port=port)
            n.config = cfg.copy()
            n.config.raw["Mode"] = MODES["pil-lockstep"]
            n.apply_config()
            nodes.append(n)
        node, ref = nodes
        f = Frames()
        ids = {f.frame_id(name) for name in ("PIL_Attitude", "PIL_State", "PIL_Filter", "PIL_Status")}
        t0 = time.perf_counter()
        for k in range(steps):
            frames, _ = host.step(k)
            for m in frames:
                node.receive(m, 0)
            for m in frames:
                ref.receive(m, 0)
            sink = node.port
            assert isinstance(sink, _Sink)
            for m in sink.out:
                if m.arbitration_id in ids:
                    f.decode(m, decode_choices=False)
            sink.out.clear()
        best.append((time.perf_counter() - t0) / steps * 1e6)
    return min(best)


def _choice(transport: str, chosen: BusChoice | None = None) -> BusChoice:
    if transport == "bus" and chosen is not None:
        return chosen
    if transport == "virtual":
        return BusChoice("virtual", f"bench-pil-{os.getpid()}", {}, "bench")
    if transport == "udp":
        group = f"239.74.{random.randint(164, 243)}.{random.randint(1, 250)}"
        # as the node chooses it from ``-i udp_multicast -c GROUP``: hop_limit=0 (host-local), the group's own port
        return choose("udp_multicast", group, given_by="bench: a group of its own")
    return BusChoice("socketcan", "vcan0", {}, "bench")


def run_leg(transport: str, source: str, filter_name: str, pacing: str, steps: int,
            chosen: BusChoice | None = None) -> PilResult:
    with tempfile.TemporaryDirectory(prefix="vimu-bench-pil-") as tmp:
        choice = _choice(transport, chosen)
        node = NodeHandle(choice, Path(tmp), None, None, [])
        bus = open_bus(choice)
        try:
            session = PilSession(bus, scenarios.make(source), filter_name, pacing)
            start = time.monotonic()
            done = [0]

            def progress(k: int) -> None:
                done[0] += k
                if time.monotonic() - start > LEG_TIMEOUT_S:
                    raise TimeoutError(f"{transport} {pacing}: over {LEG_TIMEOUT_S:g} s, stopped at step {done[0]}")
                if sys.stderr.isatty() and done[0] % 1000 == 0:
                    print(f"\r  {transport} {pacing}: {done[0]:,}/{steps:,} steps", end="", file=sys.stderr)

            result = session.run(steps=steps, progress=progress)
            if sys.stderr.isatty():
                print("\r" + " " * 60 + "\r", end="", file=sys.stderr)
            return result
        finally:
            bus.shutdown()
            node.stop()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=30_000, help="lockstep steps per transport (default 30,000)")
    p.add_argument("--realtime-s", type=float, default=60.0, help="seconds of the real-time leg (0: skip)")
    p.add_argument("--transports", default="virtual,udp,vcan",
                   help="comma-separated: virtual, udp, vcan (vcan only where vcan0 exists)")
    p.add_argument("--filter", default="ekf-gps", choices=list(filters.CODES))
    p.add_argument("--json", action="store_true", help="print JSON only")
    add_bus_arguments(p)
    args = p.parse_args(argv)
    say = (lambda *a, **k: None) if args.json else print  # --json: the JSON, nothing else
    chosen = None
    if args.interface is not None or args.channel is not None or args.bitrate is not None:
        try:
            chosen = choose(args.interface, args.channel, args.bitrate)
        except BusSelectionError as exc:
            argtypes.print_error("bench_pil", str(exc))
            return 2
        wanted = ["bus"]
    else:
        wanted = [t.strip() for t in args.transports.split(",") if t.strip()]
    if "vcan" in wanted and not vcan0_exists():
        print("bench_pil: no vcan0 here: the vcan leg is skipped (bash bench/in-vm.sh bench/bench_pil.py)",
              file=sys.stderr)
        wanted.remove("vcan")
    out: dict[str, Any] = {"steps": args.steps, "filter": args.filter, "window": WINDOW, "lockstep": {}}
    if chosen is not None:
        out["bus"] = chosen.describe()

    ref_us = offline_reference(args.filter, steps=min(2000, max(200, args.steps)),
                               repeats=3 if args.steps >= 2000 else 1)
    out["offline_us_per_step"] = round(ref_us, 1)
    say(f"PIL benchmark: ride, {args.filter}, {args.steps:,} lockstep steps per transport, window {WINDOW}"
        + (f", bus {chosen.describe()}" if chosen is not None else ""))
    say(f"  reference (offline, no bus, this process): {ref_us:7.1f} us/step = {1e6 / ref_us:7,.0f} steps/s")

    nodes: dict[str, np.ndarray] = {}
    for transport in wanted:
        r = run_leg(transport, "ride", args.filter, "lockstep", args.steps, chosen)
        d = r.deviation()
        nodes[transport] = r.node
        target = TARGET.get(transport)
        out["lockstep"][transport] = {"steps_per_s": round(r.steps_per_s, 1), "sent": r.sent, "answered": r.answered,
                                      "lost": r.lost, "target": target, "deviation_deg": d,
                                      "ratio_to_offline": round(r.steps_per_s * ref_us / 1e6, 3)}
        tgt = f"x{r.steps_per_s / target:5.2f} of {target:,.0f}" if target else "(no target: report)"
        say(f"  lockstep {transport:<8} {r.steps_per_s:7,.0f} steps/s  x{r.steps_per_s / REAL_TIME_STEPS_S:5.1f} "
              f"real time  {tgt}  x{r.steps_per_s * ref_us / 1e6:4.2f} of offline   "
              f"answered {r.answered:,}/{r.sent:,} lost {r.lost}")
        say("           deviation node - model, deg: " + "  ".join(
            f"{k} max {v['max']:.2e} rms {v['rms']:.2e}" for k, v in d.items()))

    if len(nodes) > 1:
        names = list(nodes)
        base = nodes[names[0]]
        diffs = {}
        for name in names[1:]:
            both = np.isfinite(base[:, 0]) & np.isfinite(nodes[name][:, 0])
            diffs[f"{names[0]}-{name}"] = float(np.max(np.abs(base[both] - nodes[name][both]))) if both.any() else None
        out["transport_difference_deg"] = diffs
        say("  the node's states, transport against transport, max |difference| deg: "
              + ", ".join(f"{k} {v:.1e}" if v is not None else f"{k} n/a" for k, v in diffs.items()))

    real_time_bus = chosen is not None and chosen.interface != "virtual"
    rt_transport = "bus" if real_time_bus else next((t for t in ("udp", "vcan") if t in wanted), None)
    if args.realtime_s > 0 and rt_transport is not None:
        n = int(round(args.realtime_s * REAL_TIME_STEPS_S))
        r = run_leg(rt_transport, "sine", args.filter, "realtime", n, chosen)
        late_pct = 100.0 * r.late / max(1, r.sent)
        d = r.deviation()
        out["realtime"] = {"transport": rt_transport, "seconds": args.realtime_s, "sent": r.sent,
                           "answered": r.answered, "late": r.late, "late_pct": round(late_pct, 3),
                           "node_status": r.node_status, "deviation_deg": d}
        say(f"  real time {rt_transport} 100 Hz {args.realtime_s:g} s: late inputs {r.late} of {r.sent:,} "
              f"= {late_pct:.2f} % (target <= 0.1 % on an idle host)  answered {r.answered:,}")
        say("           deviation node - model, deg: " + "  ".join(
            f"{k} max {v['max']:.2e} rms {v['rms']:.2e}" for k, v in d.items()))
    try:
        load = os.getloadavg()
        out["loadavg"] = [round(x, 2) for x in load]
        say(f"  host load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} (2 cores, shared)")
    except OSError:
        pass
    if args.json:
        print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
