"""The node's link to the bus: a python-can bus that survives its interface going away.

A board's CAN controller keeps running when the bus goes bad (bus-off, a cable pulled, the interface reset) and
takes up sending when the bus is back; a python-can bus object does not: on SocketCAN, ``ip link set vcan0 down``
makes every ``send`` raise (``ENETDOWN``) until the link is up again, and ``ip link del vcan0`` leaves the socket
bound to an interface that no longer exists, so that even a re-added ``vcan0`` never hears it.

:class:`Link` wraps the bus ``vimu run`` opened (a :class:`can.BusABC` itself, so the node does not know):

* a failing ``send`` raises as python-can's does (the node counts it and sets ``ErrSendFailed``);
* once sending or receiving has failed for :data:`REOPEN_AFTER_S` without a success in between, the bus is shut
  down and opened again from the same :class:`~vimu.firmware_sim.bus.BusChoice`, and again with a back-off doubling from
  :data:`BACKOFF_MIN_S` to :data:`BACKOFF_MAX_S` while it fails (the interface deleted: opening it fails);
* while there is no bus, ``send`` raises at once (no wait) and ``recv`` returns nothing;
* the receive filters the node set are set again on the reopened bus;
* one log line per change of state (sending fails, reopening, the bus back), never one per frame.
"""
from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

import can

from vimu.firmware_sim.bus import BusChoice, open_bus
from vimu.firmware_sim.errors import VimuError
from vimu.firmware_sim.udp_filter import receive_only, standard_ids

log = logging.getLogger("vimu.link")

#: failures for this long without a success in between: the bus is reopened
REOPEN_AFTER_S = 1.0
BACKOFF_MIN_S = 0.25
BACKOFF_MAX_S = 5.0
#: the longest a ``recv`` waits on a bus that is not there (its caller's loop runs on)
DOWN_WAIT_MAX_S = 0.05

UP, FAILING, DOWN = "up", "failing", "down"
#: python-can's SocketCAN logs an error of its own for every bind that fails (the interface deleted); the link
#: says it once ("lost") and retries quietly
_PYTHON_CAN_OPEN_LOGGERS = ("can.interfaces.socketcan.socketcan",)


class _QuietOpenFailure(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith("Could not access")


class BusDownError(can.CanOperationError):
    """The link has no bus at the moment (it is being reopened)."""


class Link(can.BusABC):
    """``choice``'s bus, reopened when it goes away (see the module). ``opener`` opens a bus from a choice
    (:func:`vimu.firmware_sim.bus.open_bus`; tests give their own); ``clock`` reads monotonic seconds."""

    def __init__(self, choice: BusChoice, opener: Callable[[BusChoice], can.BusABC] = open_bus,
                 clock: Callable[[], float] = time.monotonic, bus: can.BusABC | None = None) -> None:
        self.choice = choice
        self._opener = opener
        self._clock = clock
        self._bus: can.BusABC | None = bus if bus is not None else opener(choice)
        self.link_state = UP
        self.reopens = 0
        self.failed_sends = 0
        self._fail_since: float | None = None
        self._next_attempt = 0.0
        self._backoff = BACKOFF_MIN_S
        self._down_since: float | None = None
        self._not_sent = 0
        self.channel_info = f"{choice.interface} {choice.channel}"
        self._is_filtered = False
        super().__init__(channel=choice.channel)

    @property
    def bus(self) -> can.BusABC | None:
        """The python-can bus under the link (None while it is being reopened)."""
        return self._bus

    # --- python-can's interface ----------------------------------------------------------------------------
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        bus = self._current()
        if bus is None:
            self._not_sent += 1
            raise BusDownError(f"the CAN bus {self.channel_info} is down (reopening)")
        try:
            bus.send(msg, timeout)
        except (can.CanError, OSError) as exc:
            self.failed_sends += 1
            self._not_sent += 1
            self._failed(exc)
            raise
        self._succeeded()

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        bus = self._current()
        if bus is None:
            if timeout:
                time.sleep(min(float(timeout), DOWN_WAIT_MAX_S))
            return None, True
        try:
            msg = bus.recv(timeout)
        except (can.CanError, OSError) as exc:
            self._failed(exc)
            return None, True
        if msg is not None:
            self._succeeded()
        return msg, True  # the bus under the link applied the filters (in its kernel or in python-can)

    def _apply_filters(self, filters: can.typechecking.CanFilters | None) -> None:
        bus = self._bus
        if bus is None:
            self._is_filtered = False
            return
        # udp_multicast: the other IDs dropped in the kernel, before python-can unpacks them (a superset of the
        # filters: the node checks IDs itself)
        in_kernel = receive_only(bus, standard_ids(filters))
        bus.set_filters(None if in_kernel else filters)
        self._is_filtered = in_kernel or bool(getattr(bus, "_is_filtered", False))

    def shutdown(self) -> None:
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None
        super().shutdown()

    # --- the state machine ---------------------------------------------------------------------------------
    def reopen(self, **options: Any) -> None:
        """Shut the bus down and open it again now (``options`` change the choice first, e.g. a new bit rate);
        raises :class:`~vimu.firmware_sim.errors.BusSelectionError` when it cannot be opened (the link retries)."""
        self.choice.options.update(options)
        self._close()
        try:
            self._open()
        except VimuError:
            now = self._clock()
            self.link_state, self._down_since, self._fail_since = DOWN, now, now
            self._next_attempt = now + self._backoff
            raise

    def _current(self) -> can.BusABC | None:
        if self.link_state != UP and self._clock() >= self._next_attempt and (
                self._bus is None or self._fail_since is not None
                and self._clock() - self._fail_since >= REOPEN_AFTER_S):
            self._try_reopen()
        return self._bus

    def _failed(self, exc: BaseException) -> None:
        now = self._clock()
        if self._fail_since is None:
            self._fail_since = now
        if self.link_state == UP:
            self.link_state = FAILING
            self._down_since = now
            self._not_sent = 1
            self._next_attempt = now + REOPEN_AFTER_S
            log.warning("CAN bus %s: %s; frames are counted, not sent; reopening it if this lasts %.1f s",
                        self.channel_info, exc, REOPEN_AFTER_S)

    def _succeeded(self) -> None:
        if self.link_state != UP:
            took = self._clock() - (self._down_since if self._down_since is not None else self._clock())
            log.info("CAN bus %s back after %.1f s (%d frames not sent)", self.channel_info, took, self._not_sent)
            self.link_state = UP
            self._backoff = BACKOFF_MIN_S
        self._fail_since = None

    def _try_reopen(self) -> None:
        now = self._clock()
        first = self.link_state != DOWN
        self.link_state = DOWN
        self._close()
        try:
            self._open()
        except VimuError as exc:
            self._next_attempt = now + self._backoff
            if first:
                log.warning("CAN bus %s lost: %s; retrying every %.2f..%.0f s", self.channel_info, exc,
                            BACKOFF_MIN_S, BACKOFF_MAX_S)
            self._backoff = min(BACKOFF_MAX_S, 2.0 * self._backoff)
            return
        self.reopens += 1
        # sending may still fail on the new bus (a link that is down, not gone): the failure clock starts again
        self._fail_since = now
        self._next_attempt = now + self._backoff
        self._backoff = min(BACKOFF_MAX_S, 2.0 * self._backoff)
        if first:
            log.info("CAN bus %s reopened", self.channel_info)

    def _close(self) -> None:
        bus, self._bus = self._bus, None
        if bus is not None:
            try:
                bus.shutdown()
            except (can.CanError, OSError) as exc:
                log.debug("shutting the failed bus down: %s", exc)

    def _open(self) -> None:
        quiet = _QuietOpenFailure()
        loggers = [logging.getLogger(name) for name in _PYTHON_CAN_OPEN_LOGGERS]
        for lg in loggers:
            lg.addFilter(quiet)
        try:
            self._bus = self._opener(self.choice)
        finally:
            for lg in loggers:
                lg.removeFilter(quiet)
        self._apply_filters(self._filters)
