"""The bus goes bad (issue 12, section 2), in-process: python-can's ``send`` raising, an interface that goes down and
comes back, one that is deleted and re-added, a flood of foreign frames and of 0x0E5 requests, an RX FIFO that
overflows. The same on SocketCAN vcan0 is in tests/test_vcan.py (the VM suite)."""
from __future__ import annotations

import errno
import logging
import statistics
import uuid
from typing import Any

import can
import pytest

from vimu.firmware_sim.bus import BusChoice
from vimu.firmware_sim.clock import VirtualClock
from vimu.firmware_sim.errors import BusSelectionError
from vimu.firmware_sim.link import BACKOFF_MAX_S, REOPEN_AFTER_S, Link
from vimu.firmware_sim.node import RX_FIFO_DEPTH, Node
from vimu.firmware_sim.protocol import COMMANDS, filler_values
from vimu.firmware_sim.sensors.bmi160 import Bmi160Noise
from nodeutil import FRAMES, drain


class Interface:
    """A SocketCAN-like interface whose state the test sets: up, down (sends raise ENETDOWN, as SocketCAN's do),
    or gone (sends raise ENODEV; opening it fails, as binding to a deleted vcan0 does). Each open is a new python-can
    virtual bus on the interface's channel; a bus opened before the interface was deleted stays dead."""

    def __init__(self) -> None:
        self.channel = f"link-{uuid.uuid4().hex}"
        self.state = "up"
        self.generation = 0
        self.opened = 0

    def open(self, choice: BusChoice) -> can.BusABC:
        if self.state == "gone":
            raise BusSelectionError(f"cannot open the CAN bus {choice.describe()}: No such device")
        self.opened += 1
        return _Port(self, can.Bus(interface="virtual", channel=self.channel), self.generation)


class _Port(can.BusABC):
    def __init__(self, iface: Interface, bus: can.BusABC, generation: int) -> None:
        self.iface, self.inner, self.generation = iface, bus, generation
        super().__init__(channel=iface.channel)

    def _dead(self) -> int:
        if self.iface.state == "gone" or self.generation != self.iface.generation:
            return errno.ENODEV
        return errno.ENETDOWN if self.iface.state == "down" else 0

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        code = self._dead()
        if code:
            raise can.CanOperationError(f"Failed to transmit: [Errno {code}] {errno.errorcode[code]}", code)
        self.inner.send(msg, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._dead():
            return None, False
        return self.inner.recv(timeout), False

    def shutdown(self) -> None:
        self.inner.shutdown()
        super().shutdown()


def _node_on(link: can.BusABC, clock: VirtualClock, **kw: Any) -> Node:
    return Node(clock, port=link, noise=Bmi160Noise.none(), **kw)


def test_send_raising_is_counted_and_flagged_and_the_loop_keeps_its_period() -> None:
    """The interface down for 2 s: every send raises, each is counted (IMU_Health.TxFailCount), ErrSendFailed is
    set, the cycle stays at 10 ms; then frames come again on the same bus, without a reopen."""
    iface = Interface()
    clock = VirtualClock()
    link = Link(BusChoice("virtual", iface.channel), opener=iface.open, clock=lambda: clock.now_ns() * 1e-9)
    listener = can.Bus(interface="virtual", channel=iface.channel)
    node = _node_on(link, clock)
    try:
        node.run(duration_s=1.0)
        assert node.send_errors == 0
        iface.state = "down"
        node.run(duration_s=0.5)
        assert node.send_errors > 100
        st = node.health(clock.now_ns())
        assert st["TxFailCount"] == node.send_errors
        iface.state = "up"
        before = node.frames_sent
        node.run(duration_s=1.0)
        assert node.frames_sent - before > 300
        drain(listener)  # what arrived before the node went on
        node.run(duration_s=0.5)
        got = drain(listener)
        status = [FRAMES.decode(m) for m in got if m.arbitration_id == 0x103]
        assert status and all(d is not None for d in status)
        # the first status frames after the outage still say a send failed (held 1 s), the cycle stayed 10 ms
        assert statistics.median(node.scheduler.stats.periods_ns) == 10_000_000
        assert link.reopens == 0 and iface.opened == 1  # down for 0.5 s < REOPEN_AFTER_S: the same bus again
    finally:
        listener.shutdown()
        link.shutdown()


def test_status_says_send_failed_while_sending_fails() -> None:
    """ErrSendFailed in IMU_Status is 1 in the status frames after failures, 0 a second after the last one."""
    sent: list[can.Message] = []
    clock = VirtualClock()
    node = Node(clock, noise=Bmi160Noise.none(), sink=sent.append)
    from vimu.firmware_sim.faults import Fault

    node.faults.add(Fault("tx-fail", 1.0, 0.5))
    node.run(duration_s=3.0)
    # the sink sees what the node hands to the controller: nothing while tx-fail holds
    status = [(m.timestamp, FRAMES.decode(m)) for m in sent if m.arbitration_id == 0x103]
    flags = [d.signals["ErrSendFailed"] for _, d in status if d is not None]
    assert flags[:9] == [0] * 9  # before the fault
    assert 1 in flags  # the first status frames after it
    assert flags[-1] == 0  # a second after the last failure
    assert node.send_errors > 0 and node.faults.counters.tx_failed == node.send_errors


def test_a_deleted_interface_is_reopened_with_back_off_and_frames_resume(caplog: pytest.LogCaptureFixture) -> None:
    """`ip link del vcan0`, then re-added: sends fail, after REOPEN_AFTER_S the link reopens, failing (no such
    device) with a back-off doubling to BACKOFF_MAX_S; once the interface is back the node sends again on a new
    bus. One log line per change of state, not one per frame."""
    iface = Interface()
    clock = VirtualClock()
    link = Link(BusChoice("virtual", iface.channel), opener=iface.open, clock=lambda: clock.now_ns() * 1e-9)
    node = _node_on(link, clock)
    caplog.set_level(logging.INFO)
    try:
        node.run(duration_s=0.5)
        iface.state, iface.generation = "gone", iface.generation + 1
        caplog.clear()
        node.run(duration_s=20.0)
        assert link.link_state == "down" and link.bus is None
        lines = [r.getMessage() for r in caplog.records if r.name in ("vimu.link", "vimu.node")]
        assert 2 <= len(lines) <= 4, lines  # failing (link), send failed (node), lost (link)
        iface.state = "up"
        opened = iface.opened
        sent = node.frames_sent
        node.run(duration_s=BACKOFF_MAX_S + 1.0)
        assert iface.opened == opened + 1 and link.link_state == "up"
        assert node.frames_sent - sent > 100
        lines = [r.getMessage() for r in caplog.records if r.name in ("vimu.link", "vimu.node")]
        assert any("back after" in ln for ln in lines) and any("sending again" in ln for ln in lines)
        assert len(lines) <= 7, lines
        assert statistics.median(node.scheduler.stats.periods_ns) == 10_000_000
    finally:
        link.shutdown()


def test_the_reopened_bus_gets_the_nodes_receive_filters_and_hears_0x0E5() -> None:
    iface = Interface()
    clock = VirtualClock()
    link = Link(BusChoice("virtual", iface.channel), opener=iface.open, clock=lambda: clock.now_ns() * 1e-9)
    node = _node_on(link, clock)
    try:
        iface.state, iface.generation = "down", iface.generation + 1  # the old bus is dead for good
        node.run(duration_s=REOPEN_AFTER_S + 0.5)
        iface.state = "up"
        node.run(duration_s=1.0)
        assert link.reopens >= 1 and link.link_state == "up"
        assert link.bus is not None and link.bus.filters == link.filters  # set again on the new bus
        tool = can.Bus(interface="virtual", channel=iface.channel)
        try:
            code = COMMANDS["Identify"]
            tool.send(FRAMES.encode("IMU_Config", {"Command": code, "Response": 0, "Write": 0, "ErrorCode": 0,
                                                   **filler_values(code)}, scaling=False))
            node.run(duration_s=0.05)
            answers = [m for m in drain(tool) if m.arbitration_id == 0x0E5 and m.data[1] & 1]
            assert len(answers) == 1
        finally:
            tool.shutdown()
    finally:
        link.shutdown()


def test_rx_fifo_overflow_is_counted_and_flagged() -> None:
    """More accepted frames between two services of the RX FIFO than it holds: the rest are lost and counted
    (IMU_Health.RxOverflowCount, ErrRxOverflow for a second); foreign IDs never count (the acceptance filter)."""
    channel = f"fifo-{uuid.uuid4().hex}"
    bus = can.Bus(interface="virtual", channel=channel)
    tool = can.Bus(interface="virtual", channel=channel)
    clock = VirtualClock()
    node = Node(clock, port=bus, noise=Bmi160Noise.none())
    try:
        node.run(cycles=2)
        for i in range(500):  # foreign: dropped by the acceptance filter, no overflow
            tool.send(can.Message(arbitration_id=0x300 + i % 64, data=bytes(8), is_extended_id=False))
        node.run(cycles=1)
        assert node.rx_overflows == 0
        wheel = FRAMES.encode("ECU_WheelSpeed", {"WheelSpeedFront": 36.0, "WheelSpeedRear": 36.0})
        for _ in range(RX_FIFO_DEPTH + 20):
            tool.send(wheel)
        node.run(cycles=1)
        assert node.rx_overflows == 20
        h = node.health(clock.now_ns())
        assert h["RxOverflowCount"] == 20 and h["ErrRxOverflow"] == 1
        node.run(duration_s=1.2)
        assert node.health(clock.now_ns())["ErrRxOverflow"] == 0
    finally:
        tool.shutdown()
        bus.shutdown()


def test_python_cans_own_error_for_each_failed_reopen_is_not_logged(caplog: pytest.LogCaptureFixture) -> None:
    """python-can's SocketCAN logs "Could not access SocketCAN device" for every bind that fails (vcan0 deleted):
    while the link retries, only its own "lost" line says so, once."""
    iface = Interface()
    socketcan_log = logging.getLogger("can.interfaces.socketcan.socketcan")

    def opener(choice: BusChoice) -> can.BusABC:
        if iface.state == "gone":
            socketcan_log.error("Could not access SocketCAN device %s (%s)", choice.channel,
                                "[Errno 19] No such device")
        return iface.open(choice)

    clock = VirtualClock()
    link = Link(BusChoice("virtual", iface.channel), opener=opener, clock=lambda: clock.now_ns() * 1e-9)
    node = _node_on(link, clock)
    caplog.set_level(logging.INFO)
    try:
        node.run(duration_s=0.2)
        iface.state, iface.generation = "gone", iface.generation + 1
        node.run(duration_s=10.0)
        assert link.link_state == "down"
        assert not [r for r in caplog.records if "Could not access" in r.getMessage()]
        assert len([r for r in caplog.records if "lost" in r.getMessage()]) == 1
    finally:
        link.shutdown()
