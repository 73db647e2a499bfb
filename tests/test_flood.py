"""A flooded bus, in-process (issue 12, section 2): the node on python-can's ``virtual`` bus, on the real clock in a
thread of its own, while a flooder thread sends 8,000 frames/s of foreign IDs and 1,000 frames/s on 0x0E5 (the mix
of vimu.hil.flood: Gets, unknown commands, wrong DLC, BadRequest, others' answers; never a wrong Unlock key), with a
burst beyond the RX FIFO every second, and a legitimate client Gets a parameter every 100 ms. Behaviour only, never
speed: the node's own cycle median, every legitimate Get answered, one answer per flood request, the overflow counted.
The figures (p99, the config latency against its 50 ms goal, RSS over 60 s) are bench/bench_flood.py's.

Both threads share the interpreter (the GIL): a flooder in another process cannot reach the in-process virtual bus.
The same on SocketCAN vcan0 in the VM: ``bash bench/in-vm.sh bench/bench_flood.py --vcan``."""
from __future__ import annotations

import statistics
import threading
import time
import uuid

import can
import pytest

from vimu.firmware_sim.clock import RealClock
from vimu.firmware_sim.node import RX_FIFO_DEPTH, Node
from vimu.firmware_sim.sensors.bmi160 import Bmi160Noise
from vimu.firmware_sim.errors import ResponseTimeoutError
from vimu.hil.client import ConfigClient
from vimu.hil.flood import LEGIT_PARAM, FloodCounts, collect_answers, run_flood
from nodeutil import FRAMES

FLOOD_S = 4.0
BURST = 3 * RX_FIFO_DEPTH
CLIENT_EVERY_S = 0.1
START_TIMEOUT_S = 20.0
CLIENT_TIMEOUT_S = 2.0


@pytest.mark.slow
def test_a_flooded_virtual_bus_the_node_keeps_its_cycle_and_answers() -> None:
    channel = f"flood-{uuid.uuid4().hex}"
    node_bus = can.Bus(interface="virtual", channel=channel)
    flood_bus = can.Bus(interface="virtual", channel=channel)
    client_bus = can.Bus(interface="virtual", channel=channel)
    node = Node(RealClock(), port=node_bus, noise=Bmi160Noise.none())
    stop = threading.Event()
    runner = threading.Thread(target=node.run, kwargs={"duration_s": 60.0, "should_stop": stop.is_set}, daemon=True)
    counts: list[FloodCounts] = []
    guard = threading.Lock()  # the client's request never goes out into a burst
    health_id = FRAMES.frame_id("IMU_Health")
    flooder = threading.Thread(target=lambda: counts.append(run_flood(
        flood_bus.send, lambda: flood_bus.recv(0.0), FLOOD_S, burst=BURST, burst_every_s=1.0, seed=1,
        health_id=health_id, guard=guard)), daemon=True)
    try:
        runner.start()
        deadline = time.monotonic() + START_TIMEOUT_S
        while node.scheduler.stats.cycles < 20 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert node.scheduler.stats.cycles >= 20, "the node did not start"
        cycles0 = node.scheduler.stats.cycles
        flooder.start()
        client = ConfigClient(client_bus, timeout=CLIENT_TIMEOUT_S)
        expected_rate = client.get_raw(LEGIT_PARAM)
        legit = gets = 1
        lost: list[int] = []  # the overflow count when a Get went unanswered
        for _ in range(int(2 * FLOOD_S / CLIENT_EVERY_S)):  # bounded; ends with the flood
            if not flooder.is_alive():
                break
            time.sleep(CLIENT_EVERY_S)
            gets += 1
            for _attempt in range(2):
                legit += 1
                overflows = node.rx_overflows
                try:
                    with guard:
                        value = client.get_raw(LEGIT_PARAM)
                    break
                except ResponseTimeoutError:  # a request lost to an overflow (a host stall): counted, asked again
                    lost.append(node.rx_overflows - overflows)
            else:
                raise AssertionError(f"Get {gets} unanswered twice; overflows {node.rx_overflows}")
            assert value == expected_rate
        flooder.join(FLOOD_S + 10.0)
        assert counts, "the flooder did not finish"
        c = counts[0]
        collect_answers(lambda: flood_bus.recv(0.0), c, 0.3)
        periods = list(node.scheduler.stats.periods_ns)[-(node.scheduler.stats.cycles - cycles0):]
    finally:
        stop.set()
        runner.join(10.0)
        for b in (client_bus, flood_bus, node_bus):
            b.shutdown()
    assert not runner.is_alive()
    print(f"flood {c.seconds:.1f} s: {c.foreign} foreign, {c.config} on 0x0E5 ({c.kinds}), {c.bursts} bursts of "
          f"{BURST}; {c.answers} answers to {c.expected} requests answered; legitimate Gets {legit}; node cycle "
          f"median {statistics.median(periods) * 1e-6:.3f} ms over {len(periods)} cycles; "
          f"Gets asked again {len(lost)}; overflows {node.rx_overflows}; requests handled {node.server.requests}")

    # the flood went out at its rates (a bound on the traffic, not the host's speed: each tick's share is sent)
    assert c.foreign >= 0.5 * 8000 * FLOOD_S and c.config >= 0.5 * 1000 * FLOOD_S, c
    assert c.send_errors == 0
    # the node's own cycle: 10 ms median
    assert abs(statistics.median(periods) - 10_000_000) <= 500_000
    # exactly one answer per request the node handled; every request the flood sent was handled but for those an
    # overflow lost (the flood's requests pause after each burst: none there; a host stall of 64 ms could)
    assert c.answers == node.server.requests - (legit - len(lost))
    assert c.answers <= c.expected and c.expected - c.answers <= node.rx_overflows
    # every legitimate Get answered (asked again only when an overflow was counted meanwhile)
    assert all(n > 0 for n in lost), lost
    # the bursts overflowed the RX FIFO: counted, in IMU_Health too (the flooder heard the status frames)
    assert c.bursts >= FLOOD_S - 1 and node.rx_overflows > 0
    assert node.rx_overflows <= c.bursts * (BURST - 1)
    assert c.last_health is not None
    health = FRAMES.decode(can.Message(arbitration_id=health_id, data=c.last_health, is_extended_id=False))
    assert health is not None and 0 < health.signals["RxOverflowCount"] <= node.rx_overflows
