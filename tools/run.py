"""``vimu run``: the virtual IMU node on a bus (same as ``python -m vimu run``)."""
from __future__ import annotations

import argparse
import logging
import sys
import time
from collections.abc import Callable, Sequence

from vimu.firmware_sim import assembly, kernels, presence
from vimu.firmware_sim.assembly import PROG, NodeOptions
from vimu.firmware_sim.bus import BusChoice, choose
from vimu.firmware_sim.clock import RealClock, VirtualClock, freeze_heap
from vimu.firmware_sim.errors import VimuError
from vimu.firmware_sim.link import Link
from vimu.firmware_sim.node import Node
from vimu.firmware_sim.scenarios import Scenario
from vimu.firmware_sim.sensors.board import SensorBoard
from vimu.firmware_sim.store import NvStore
from vimu.tools.common import until_signal
from vimu.tools.nodeargs import add_run_arguments
from vimu.tools.status import StatusLine, status_line

#: interfaces where python-can sets no bit rate (virtual buses; SocketCAN's is set with `ip link`)
NO_BITRATE_INTERFACES = ("virtual", "udp_multicast", "socketcan")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run the virtual IMU node", description=__doc__)
    add_run_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """``vimu run``: the node of ``args`` on its bus until ``--duration``, a telemetry file's end or a signal. A
    VimuError when it cannot start (a bad option, no bus, its store held by another node): nothing was sent."""
    logging.basicConfig(level=logging.INFO, format="vimu: %(message)s", stream=sys.stderr)
    opts = NodeOptions.of(args)
    try:
        source = assembly.make_source(opts)
        # before the board and the filters are built: with the kernels' cache empty they start on their numpy code
        # and switch when the compile in the background is done (virtual time waits for it: a deterministic run)
        compiling = None if args.virtual_time else kernels.background()
        board = assembly.make_board(opts)
        if args.config_file is not None:  # the file on its own, before the bus (its values are applied below)
            from vimu.firmware_sim.configfile import read_export

            read_export(args.config_file)
        choice = choose(args.interface, args.channel, args.bitrate)
        store = assembly.store_of(args.config_store, choice, args.node_id, args.mcu)
        # before the store is taken: a bus that cannot be opened leaves nothing behind. Once open, the link
        # reopens it when it goes away (an interface down or deleted) and the node goes on meanwhile
        bus = Link(choice)
    except OSError as exc:  # VimuError goes as it is
        raise exc if isinstance(exc, VimuError) else VimuError(str(exc)) from None
    try:
        store.acquire()
    except VimuError:  # another node holds this store: nothing was sent yet
        bus.shutdown()
        raise
    try:
        return _run(args, opts, source, board, choice, store, bus, compiling)
    finally:
        store.release()


def _run(args: argparse.Namespace, opts: NodeOptions, source: Scenario, board: SensorBoard, choice: BusChoice,
         store: NvStore, bus: Link, compiling: str | None = None) -> int:
    print(f"{PROG}: bus {choice.describe()}", file=sys.stderr, flush=True)
    if compiling is not None:
        print(f"{PROG}: {compiling}", file=sys.stderr, flush=True)
    with until_signal() as stopped:
        try:
            spin = None if args.spin_us is None else args.spin_us * 1000
            clock = VirtualClock() if args.virtual_time else RealClock(spin_ns=spin)
            node = assembly.build_node(opts, clock, bus, store, source, board)
            # before the node sends anything: is another node on its IDs?
            if not presence.at_start(PROG, bus, node, choice.interface, args.allow_duplicate):
                return 2
            _watch(args, node, choice, bus)
            _cycle(args, node, source, stopped)
        finally:
            bus.shutdown()
    return 0


def _watch(args: argparse.Namespace, node: Node, choice: BusChoice, bus: Link) -> None:
    """The status line on stderr (unless ``--quiet``) and a new bit rate from 0x0E5 onto the link."""
    status = StatusLine(sys.stderr.isatty(), _write, time.monotonic())
    if not args.quiet:
        node.scheduler.on_cycle = lambda _: status.on_cycle(node, time.monotonic())

    def _on_bitrate(bitrate: int) -> None:
        if choice.interface in NO_BITRATE_INTERFACES:
            logging.getLogger("vimu.node").info(
                "the %s interface has no bit rate of its own: the bus stays as it is", choice.interface)
            return
        try:
            bus.reopen(bitrate=bitrate)
        except VimuError as exc:  # the link retries with its back-off
            logging.getLogger("vimu.node").error("%s", exc)

    node.on_bitrate_change = _on_bitrate


def _write(text: str) -> None:
    sys.stderr.write(text)
    sys.stderr.flush()


def _cycle(args: argparse.Namespace, node: Node, source: Scenario, stopped: Callable[[], bool]) -> None:
    """The node's cycles until ``--duration``, the telemetry file's end or a signal, then the final line."""
    if not args.virtual_time:
        freeze_heap()  # no full garbage collection of the start-up's objects inside a cycle
    duration = args.duration
    end = source.end
    if end is not None and (duration is None or duration > end):
        duration = end
    node.run(duration_s=duration, should_stop=stopped)
    if sys.stderr.isatty() and not args.quiet:
        sys.stderr.write("\n")
    elapsed = (node.clock.now_ns() - node.t0_ns) * 1e-9
    if end is not None and duration == end and not stopped():
        print(f"{PROG}: end of the telemetry file {args.telemetry} ({end:g} s of readings); --loop replays it "
              f"again", file=sys.stderr, flush=True)
    print(f"{PROG}: stopped after {node.scheduler.stats.cycles} cycles ({elapsed:.2f} s); {status_line(node)}",
          file=sys.stderr, flush=True)


def main(argv: Sequence[str] | None = None) -> int:
    """``vimu run ARGV`` in this process, as the command line runs it (the exit code)."""
    from vimu.tools import cli

    return cli.main(["run", *(argv or [])])
