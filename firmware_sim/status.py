"""The status frames the CAN task sends at 10 Hz: ``IMU_Status`` (cycle times, overruns, the filter, errors, the
mode), ``IMU_StatusTasks`` (each task's time, the configuration's CRC), ``PIL_Status`` (in a PIL mode, or once PIL
frames were rejected), the emulator's ``SIM_HostStatus`` (host stalls, counted apart from the firmware's overruns),
``IMU_Health`` and ``SIM_FaultStatus``."""
from __future__ import annotations

from typing import Protocol
from collections.abc import Iterator

import can

from vimu.firmware_sim.controller import CanController
from vimu.firmware_sim.faults import FaultPlan
from vimu.firmware_sim.filters import Filter
from vimu.firmware_sim.filters.base import Attitude
from vimu.firmware_sim.frames import Frames
from vimu.firmware_sim.protocol import ConfigServer
from vimu.firmware_sim.scheduler import Scheduler
from vimu.firmware_sim.sensors.pil import NORMAL, PilInputs

STATUS_PERIOD_NS = 100_000_000
#: IMU_Status.ErrSendFailed stays set this long after a failed send
SEND_ERROR_HOLD_NS = 1_000_000_000


class StatusView(Protocol):
    """What the status frames read of the node."""

    @property
    def scheduler(self) -> Scheduler: ...
    @property
    def filter(self) -> Filter | None: ...
    @property
    def attitude(self) -> Attitude: ...
    @property
    def store_status(self) -> str: ...
    @property
    def store_write_failed(self) -> bool: ...
    @property
    def server(self) -> ConfigServer: ...
    @property
    def config_crc(self) -> int: ...
    @property
    def mode(self) -> int: ...
    @property
    def pil(self) -> PilInputs: ...
    @property
    def faults(self) -> FaultPlan: ...
    @property
    def can(self) -> CanController: ...

    def health(self, now: int) -> dict[str, int]: ...


class StatusFrames:
    """When the status frames are due (every STATUS_PERIOD_NS, no burst after a stretched cycle) and what they say."""

    def __init__(self, frames: Frames, now_ns: int) -> None:
        self.frames = frames
        self._next_ns = now_ns
        self._counter = 0

    def due(self, now: int) -> bool:
        if now < self._next_ns:
            return False
        self._next_ns += STATUS_PERIOD_NS
        if self._next_ns <= now:  # after a stretched cycle: no burst of status frames
            self._next_ns = now + STATUS_PERIOD_NS
        return True

    def encode(self, n: StatusView, now: int) -> Iterator[can.Message]:
        """The frames, one at a time (each is sent before the next is made: IMU_Health counts the sends before)."""
        st, f, c = n.scheduler.stats, self.frames, n.pil.counters
        last_error = n.can.last_send_error_ns
        self._counter = (self._counter + 1) & 0xFF
        yield f.encode("IMU_Status", {
            "CycleTimeLast": st.last_period_ns * 1e-6, "CycleTimeMax": st.max_period_ns * 1e-6,
            "OverrunCount": min(st.overruns, 65535), "ActiveFilter": n.filter.code if n.filter is not None else 0,
            "FallbackActive": int(n.attitude.fallback),
            "ErrSendFailed": int(last_error is not None and now - last_error < SEND_ERROR_HOLD_NS),
            "ErrStoreCorrupt": int(n.store_status == "corrupt"), "ErrStoreWrite": int(n.store_write_failed),
            "ConfigUnlocked": int(n.server.unlocked(now)), "FrameCounter": self._counter & 0x3F, "Mode": n.mode})
        tasks = st.last_task_ns
        yield f.encode("IMU_StatusTasks", {
            "TaskReadTime": tasks.get("read", 0) * 1e-6, "TaskFilterTime": tasks.get("filter", 0) * 1e-6,
            "TaskTransmitTime": tasks.get("transmit", 0) * 1e-6, "ConfigCrc": n.config_crc})
        if n.mode != NORMAL or c.total_rejected():
            yield f.encode("PIL_Status", {
                "PilStepsLost": min(c.lost, 65535), "PilStepsRepeated": min(c.repeated, 65535),
                "PilInputsLate": min(c.late, 65535), "PilFramesRejected": min(c.total_rejected(), 65535)})
        yield f.encode("SIM_HostStatus", {
            "HostStallCount": min(st.host_stalls, 65535), "HostStallLast": st.last_host_stall_ns * 1e-6,
            "HostStallMax": st.max_host_stall_ns * 1e-6, "HostLatenessMax": st.max_lateness_ns * 1e-6})
        yield f.encode("IMU_Health", n.health(now))
        plan = n.faults
        yield f.encode("SIM_FaultStatus", {
            "FaultActiveMask": plan.active_mask, "FaultsStarted": min(plan.counters.started, 65535),
            "FaultsEnded": min(plan.counters.ended, 65535), "FaultRxDropped": min(plan.counters.rx_dropped, 65535)})
