"""``vimu monitor`` receive-loop benchmark: can it keep up with a saturated 1 Mbit/s bus (~8,000 frames/s)?

    python bench/bench_monitor.py [--seconds 3] [--frames 200000]

The consumer is the CLI's own code path: ``vimu.tools.monitor.receive_loop`` (``bus.recv`` + ``ReceiveList.add``), with
the live refresh (snapshot + decode + render, to a null stream) every 0.25 s as on a terminal.

1. ``ReceiveList.add`` alone on pre-built messages (the node's five IDs in turn): ns per frame and frames/s; and
   through the CLI's default receiver, which follows the node's base (each frame's ID compared with 0x0E5).
2. Backlog: ``--frames`` pre-generated frames sent through python-can's ``virtual`` bus (another Bus instance on
   the same channel) before the loop starts; the loop drains them: the processing rate of recv + add (timed to the
   last frame received; the bus seen through a thin wrapper noting that time, ~0.1 us per frame).
3. Live, virtual: a producer thread sends on the virtual bus at full speed for ``--seconds`` while the loop
   consumes (producer and consumer share the GIL: both rates are lower than alone).
4. Live, SocketCAN vcan0 (in the VM of ../shared/vcan-vm: ``bash bench/in-vm.sh bench/bench_monitor.py``): a
   producer process sends at full speed for ``--seconds`` (at most ``--frames`` frames); frames sent, received and
   processed. Skipped where there is no vcan0: a flood never runs on udp_multicast (IP traffic, even host-local).

Each rate is printed with its ratio to 8,000 frames/s. Figures only, nothing asserted; exit 0.
"""
from __future__ import annotations

import argparse
import io
import multiprocessing as mp
import random
import statistics
import sys
import threading
import time
from pathlib import Path
from typing import Any


import can

from vimu.firmware_sim.frames import Frames
from vimu.tools.monitor import REFRESH_S, BaseFollower, ReceiveList, receive_loop, receiver, render

SATURATED = 8000.0


def _messages(n: int) -> list[can.Message]:
    out = []
    t0 = time.time()
    for i in range(n):
        data = bytes(((i >> 0) & 0xFF, (i >> 8) & 0xFF, 0x19, 0xFC, i % 7, 0, 0, i & 0xFF))
        out.append(can.Message(arbitration_id=0x100 + i % 5, data=data, is_extended_id=False,
                               timestamp=t0 + i * 125e-6))
    return out


def _tick(rl: ReceiveList) -> None:
    sink = io.StringIO()
    sink.write("\n".join(render(rl.snapshot(decode_choices=True), "bench", True)))


def _line(label: str, rate: float, extra: str = "") -> None:
    print(f"  {label:<44} {rate:>12,.0f} frames/s  x{rate / SATURATED:6.2f} of 8,000{extra}")


def _add_time(msgs: list[can.Message], add: Any) -> float:
    t0 = time.perf_counter()
    for m in msgs:
        add(m)
    return time.perf_counter() - t0


def bench_add(n: int, repeats: int = 5) -> None:
    """``rl.add`` alone and through the CLI's default receiver (following the node's base: each frame's ID compared
    with 0x0E5, nothing sent here), alternating, ``repeats`` times each on ``n`` frames: the medians."""
    msgs = _messages(n)
    alone, follow = [], []
    for _ in range(repeats):
        alone.append(_add_time(msgs, ReceiveList(Frames()).add))
        rl = ReceiveList(Frames())
        follow.append(_add_time(msgs, receiver(rl, None, BaseFollower(rl, None), True)))
    dt, df = statistics.median(alone), statistics.median(follow)
    print(f"1. ReceiveList.add alone, {n} frames, median of {repeats}: {dt / n * 1e9:.0f} ns/frame")
    _line("add", n / dt)
    _line("add, following the node's base (default)", n / df, f"  ({df / dt:.2f}x the time of add alone)")


class _LastFrameTime:
    """The bus as the loop sees it, noting when the last frame came (to time a drain without the idle tail)."""

    def __init__(self, bus: can.BusABC) -> None:
        self._recv = bus.recv
        self.last = time.monotonic()

    def recv(self, timeout: float | None = None) -> can.Message | None:
        m = self._recv(timeout)
        if m is not None:
            self.last = time.monotonic()
        return m


def _consume(bus: can.BusABC, seconds: float | None, stop_when_idle: bool = False) -> tuple[ReceiveList, float]:
    rl = ReceiveList(Frames())
    t0 = time.monotonic()
    if stop_when_idle:
        # drain: the loop until a 0.5 s window brings nothing more; the time is up to the last frame received
        probe = _LastFrameTime(bus)
        last = -1
        while rl.frames_total != last:
            last = rl.frames_total
            receive_loop(probe, rl, time.monotonic() + 0.5, lambda: _tick(rl), REFRESH_S)  # type: ignore[arg-type]
        dt = probe.last - t0
    else:
        receive_loop(bus, rl, t0 + (seconds or 0), lambda: _tick(rl), REFRESH_S)
        dt = time.monotonic() - t0
    return rl, dt


def bench_backlog(n: int) -> None:
    channel = f"bench-monitor-{random.getrandbits(32):08x}"
    with can.Bus(interface="virtual", channel=channel) as rx, can.Bus(interface="virtual", channel=channel) as tx:
        t0 = time.perf_counter()
        for m in _messages(n):
            tx.send(m)
        tsend = time.perf_counter() - t0
        rl, dt = _consume(rx, None, stop_when_idle=True)
    print(f"2. backlog of {n} frames through the virtual bus (sent in {tsend:.2f} s), drained by the loop:")
    _line(f"processed ({rl.frames_total} frames in {dt:.2f} s)", rl.frames_total / dt)


def bench_live_virtual(seconds: float) -> None:
    channel = f"bench-monitor-{random.getrandbits(32):08x}"
    msgs = _messages(5000)
    sent = [0]
    stop = threading.Event()
    with can.Bus(interface="virtual", channel=channel) as rx, can.Bus(interface="virtual", channel=channel) as tx:
        def produce() -> None:
            i = 0
            while not stop.is_set():
                tx.send(msgs[i % len(msgs)])
                i += 1
            sent[0] = i

        th = threading.Thread(target=produce, daemon=True)
        th.start()
        rl, dt = _consume(rx, seconds)
        stop.set()
        th.join()
    print(f"3. live, virtual bus, producer thread at full speed for {seconds:g} s:")
    _line("sent", sent[0] / dt)
    _line(f"received and processed ({rl.frames_total})", rl.frames_total / dt,
          f"  ({rl.frames_total / max(sent[0], 1):.1%} of sent)")


VCAN = "vcan0"


def _vcan_producer(seconds: float, limit: int, ready: Any, count: Any) -> None:
    msgs = _messages(5000)
    with can.Bus(interface="socketcan", channel=VCAN) as tx:
        ready.wait(10)
        end = time.monotonic() + seconds
        i = 0
        while i < limit and time.monotonic() < end:  # bounded in count and in time
            try:
                tx.send(msgs[i % len(msgs)])
            except can.CanOperationError:  # the TX queue is full: give the consumer a moment
                time.sleep(0.0005)
                continue
            i += 1
        count.value = i


def bench_live_vcan(seconds: float, limit: int) -> None:
    if not Path("/sys/class/net", VCAN).exists():
        print(f"4. live, SocketCAN {VCAN}: skipped, no {VCAN} here (run it in the vcan VM: "
              f"bash bench/in-vm.sh bench/bench_monitor.py)")
        return
    ctx = mp.get_context("spawn")
    ready = ctx.Event()
    count = ctx.Value("q", 0)
    proc = ctx.Process(target=_vcan_producer, args=(seconds, limit, ready, count))
    with can.Bus(interface="socketcan", channel=VCAN, receive_own_messages=False) as rx:
        proc.start()
        time.sleep(1.0)  # the producer's interpreter starts
        ready.set()
        rl, dt = _consume(rx, seconds + 0.5)
        proc.join(10)
    print(f"4. live, SocketCAN {VCAN}, producer process at full speed for {seconds:g} s (at most {limit} frames):")
    _line("sent", count.value / seconds)
    _line(f"received and processed ({rl.frames_total})", rl.frames_total / seconds,
          f"  ({rl.frames_total / max(count.value, 1):.1%} of sent)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--frames", type=int, default=200000)
    args = ap.parse_args(argv)
    print(f"python-can {can.__version__}, Python {sys.version.split()[0]}; target 8,000 frames/s "
          "(1 Mbit/s saturated with 8-byte standard frames)")
    bench_add(100_000)
    bench_backlog(args.frames)
    bench_live_virtual(args.seconds)
    bench_live_vcan(args.seconds, args.frames)
    return 0


if __name__ == "__main__":
    sys.exit(main())
