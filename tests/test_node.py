"""The node on a bus: bad input and failing sends never stop it; the run command end to end."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import can

from vimu.tools import run
from vimu.firmware_sim.clock import VirtualClock
from vimu.firmware_sim.node import Node
from vimu.firmware_sim.sensors.bmi160 import Bmi160Noise
from nodeutil import FRAMES


class FlakyBus(can.BusABC):
    """A bus whose sends fail while ``failing`` and whose receive raises once (a malformed packet)."""

    def __init__(self, **kw: Any) -> None:
        super().__init__(channel="flaky", **kw)
        self.failing = True
        self.sent: list[can.Message] = []
        self.rx: list[Any] = [can.CanOperationError("could not unpack received message")]

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.failing:
            raise can.CanOperationError("Transmit buffer full")
        self.sent.append(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self.rx:
            item = self.rx.pop(0)
            if isinstance(item, Exception):
                raise item
            return item, False
        return None, False


def test_failed_sends_are_counted_flagged_and_keep_the_timing() -> None:
    seen: list[can.Message] = []
    bus = FlakyBus()
    clock = VirtualClock()
    node = Node(clock, port=bus, sink=seen.append, noise=Bmi160Noise.none())
    node.run(cycles=50)
    assert node.send_errors >= 150 and node.frames_sent == 0 and node.rx_errors == 1
    assert clock.now_ns() == 49 * 10_000_000  # the loop kept its 10 ms tick
    status = [FRAMES.decode(m).signals for m in seen if m.arbitration_id == 0x103]
    assert status[-1]["ErrSendFailed"] == 1
    bus.failing = False
    node.run(cycles=150)  # more than a second without failures
    health = [m for m in bus.sent if m.arbitration_id == 0x103]
    assert bus.sent and FRAMES.decode(health[-1]).signals["ErrSendFailed"] == 0


def test_config_frames_over_a_virtual_bus() -> None:
    with can.Bus(interface="virtual", channel="node-cfg") as port, \
            can.Bus(interface="virtual", channel="node-cfg") as tool:
        node = Node(VirtualClock(), port=port, noise=Bmi160Noise.none())
        tool.send(FRAMES.encode("IMU_Config", {"Command": 7, "Response": 0, "Write": 0, "ErrorCode": 0,
                                               "ProtocolVersion": 0, "FwMajor": 0, "FwMinor": 0, "FwPatch": 0,
                                               "HwRevision": 0}, scaling=False))
        node.run(cycles=1)
        answers = [m for m in iter(lambda: tool.recv(0), None) if m.arbitration_id == 0x0E5]
        assert len(answers) == 1 and FRAMES.decode(answers[0]).signals["FwMinor"] == 1


def test_bitrate_takes_effect_on_reset_through_the_hook(tmp_path: Path) -> None:
    from vimu.firmware_sim.store import NvStore

    node = Node(VirtualClock(), store=NvStore(tmp_path / "ee.json"), noise=Bmi160Noise.none())
    calls: list[int] = []
    node.on_bitrate_change = calls.append
    node.config.set("bitrate", 250)
    node.apply_config()
    node.run(cycles=2)
    assert calls == [] and node.active_bitrate == 1000
    node.settings.save()
    node.request_reset()
    node.run(cycles=1)
    assert calls == [250_000] and node.active_bitrate == 250
    node.request_reset()
    node.run(cycles=1)
    assert calls == [250_000]  # unchanged: no second call


def test_run_virtual_time_sends_one_frame_set_per_virtual_tick(tmp_path: Path) -> None:
    with can.Bus(interface="virtual", channel="run-vt") as listener:
        rc = run.main(["-i", "virtual", "-c", "run-vt", "--virtual-time", "--duration", "2", "--quiet",
                       "--config-store", str(tmp_path / "ee.json")])
        assert rc == 0
        ids = [m.arbitration_id for m in iter(lambda: listener.recv(0), None)]
    assert ids.count(0x100) == ids.count(0x101) == ids.count(0x102) == 200
    assert ids.count(0x103) == 20
