"""The board's CAN controller: its transmit path (a python-can ``BusABC``, or none offline; a ``sink`` sees every
frame), its acceptance filter and RX FIFO, and the bus faults applied at this seam (tx-fail on send, rx-loss on
receive). Sending and receiving never stop the node: failures are counted (IMU_Health) and logged once."""
from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Callable, Iterable

import can

from vimu.firmware_sim.checks import HEALTH_HOLD_S
from vimu.firmware_sim.clock import Clock
from vimu.firmware_sim.faults import FaultPlan
from vimu.firmware_sim.frames import CONFIG_ID, accept_only

log = logging.getLogger("vimu.node")
#: what the controller's receive returns for a frame it could not read (or one the rx-loss fault dropped)
RX_ERROR = can.Message(arbitration_id=0x7FF, is_error_frame=True)
RX_FIFO_DEPTH = 64
#: the zero-offset input pin's frame (bit 0: grounded)
PIN_ID = 0x7F0
SEND_TIMEOUT_S = 0.002
#: at most this many frames are taken from the bus per service of the RX FIFO (the rest wait for the next cycle):
#: the acceptance filter drops foreign IDs for free, a flood cannot hold the CAN task longer than this
RX_DRAIN_MAX = 1024


class CanController:
    """Send, receive, filter; the counters IMU_Health reports (``send_errors``, ``rx_errors``, ``rx_overflows``)."""

    def __init__(self, clock: Clock, faults: FaultPlan, sink: Callable[[can.Message], None] | None = None) -> None:
        self.clock, self.faults, self.sink = clock, faults, sink
        self.port: can.BusABC | None = None
        self.frames_sent = self.send_errors = self.rx_errors = self.rx_overflows = 0
        self.last_send_error_ns: int | None = None
        #: sending fails since (a frame sent clears it): the rest of the cycle's frames do not wait for the queue
        self._failing_since_ns: int | None = None
        self._unsent = 0
        self._rx_error_logged = False
        #: when the RX FIFO last overflowed (clock time, ns); frames accepted since the CAN task last emptied it
        self.overflow_ns: float = -math.inf
        self.accepted = 0
        self.rx_ids: set[int] = set()
        #: frames injected (offline runs, tests) or kept for the CAN task
        self.inbox: deque[can.Message] = deque()

    def health(self, now: int) -> dict[str, int]:
        """The controller's IMU_Health signals at ``now`` (ns): its counters, the RX overflow flag (held a second)."""
        return {"TxFailCount": min(self.send_errors, 65535), "RxOverflowCount": min(self.rx_overflows, 65535),
                "RxErrorCount": min(self.rx_errors, 255),
                "ErrRxOverflow": int(now - self.overflow_ns < HEALTH_HOLD_S * 1e9)}

    def accept_only(self, ids: Iterable[int]) -> None:
        """The acceptance filter: kernel receive filters where the interface has them (SocketCAN); elsewhere the
        controller filters by itself, so that ``recv(0)`` returning None always means an empty FIFO."""
        self.rx_ids = set(ids)
        accept_only(self.port, self.rx_ids)

    def send(self, msg: can.Message) -> None:
        """Hand a frame to the bus. A send that raises (python-can's CanError on a full queue, bus-off, an
        interface down; the tx-fail fault) is counted and the frame lost; while sending fails the cycle's other
        frames do not wait for the queue (timeout 0)."""
        try:
            if self.faults.active and self.faults.tx_failing:
                self.faults.counters.tx_failed += 1
                raise can.CanOperationError("the transmit queue is full (injected fault tx-fail)")
            if self.sink is not None:
                self.sink(msg)
            if self.port is not None:
                self.port.send(msg, timeout=SEND_TIMEOUT_S if self._failing_since_ns is None else 0.0)
        except (can.CanError, OSError) as exc:
            self._send_failed(exc)
            return
        if self._failing_since_ns is not None:
            took = (self.clock.now_ns() - self._failing_since_ns) * 1e-9
            log.info("sending again after %.1f s (%d frames not sent)", took, self._unsent)
            self._failing_since_ns = None
        self.frames_sent += 1

    def _send_failed(self, exc: BaseException) -> None:
        self.send_errors += 1
        self._unsent += 1
        now = self.last_send_error_ns = self.clock.now_ns()
        if self._failing_since_ns is None:
            self._failing_since_ns, self._unsent = now, 1
            log.warning("send failed: %s (frames counted in IMU_Health.TxFailCount, ErrSendFailed set, not logged "
                        "each)", exc)

    def recv(self, timeout: float) -> can.Message | None:
        """One frame from the bus (None: none came). A receive error is counted (logged once, until frames come
        again) and returned as ``RX_ERROR``; the rx-loss fault drops frames here, before the RX FIFO."""
        assert self.port is not None
        try:
            msg = self.port.recv(timeout)
        except (can.CanError, OSError, ValueError) as exc:  # a malformed packet must not stop the node
            self.rx_errors += 1
            if not self._rx_error_logged:
                self._rx_error_logged = True
                log.warning("receive error: %s (counted in IMU_Health.RxErrorCount, not logged again until frames "
                            "come)", exc)
            return RX_ERROR
        if msg is not None:
            self._rx_error_logged = False
            if self.faults.active and self.faults.drop_rx():
                return RX_ERROR
        return msg

    def take(self) -> can.Message | None:
        """The next frame from the bus past the acceptance filter and the FIFO (RX_ERROR for one lost)."""
        msg = self.recv(0.0)
        if msg is None or msg is RX_ERROR:
            return msg
        return msg if self.fifo_accepts(msg) else RX_ERROR

    def fifo_accepts(self, msg: can.Message) -> bool:
        """The acceptance filter (foreign IDs never reach the firmware), then the RX FIFO: beyond RX_FIFO_DEPTH
        frames accepted since the CAN task last emptied it, a frame is lost and counted."""
        if msg.is_extended_id or msg.arbitration_id not in self.rx_ids:
            return False
        self.accepted += 1
        if self.accepted > RX_FIFO_DEPTH:
            self.rx_overflows += 1
            self.overflow_ns = self.clock.now_ns()
            return False
        return True

    def drain_inputs(self, handle: Callable[[can.Message], None]) -> None:
        """The read task empties the RX FIFO of its inputs (pil-realtime): data frames to ``handle``, configuration
        requests and the pin kept for the CAN task."""
        kept = (CONFIG_ID, PIN_ID)
        while self.inbox and self.inbox[0].arbitration_id not in kept:
            handle(self.inbox.popleft())
        for _ in range(RX_DRAIN_MAX if self.port is not None else 0):
            msg = self.take()
            if msg is None:
                return
            if msg is not RX_ERROR:
                if msg.arbitration_id in kept:
                    self.inbox.append(msg)
                else:
                    handle(msg)

    def service(self, handle: Callable[[can.Message], None], from_bus: bool, skip_id: int) -> None:
        """The CAN task empties the RX FIFO: the frames injected or kept for it, then (``from_bus``) what the bus
        holds, at most RX_DRAIN_MAX a cycle; frames of ``skip_id`` are dropped (a lockstep step is the main loop's)."""
        for _ in range(RX_DRAIN_MAX):
            if self.inbox:
                msg: can.Message | None = self.inbox.popleft()
            elif self.port is not None and from_bus:
                msg = self.take()
                if msg is RX_ERROR:
                    continue
            else:
                msg = None
            if msg is None:
                break
            if msg.arbitration_id != skip_id:
                handle(msg)
        self.accepted = 0
