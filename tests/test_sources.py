"""The node's reading source is chosen at build time by its role and scenario, and swapped by a PIL mode; malformed
frames on each input (the ones cantools cannot decode) are counted, never raised."""
from __future__ import annotations

import can

from vimu.firmware_sim.clock import VirtualClock
from vimu.firmware_sim.frames import FAULT_NAME
from vimu.firmware_sim.node import Node
from vimu.firmware_sim.sensors.pil import LOCKSTEP, NORMAL
from vimu.firmware_sim.sensors.source import ChipSource, PilSource, RemoteSource


def test_the_role_chooses_the_source_and_a_pil_mode_swaps_it() -> None:
    board, estimator = Node(VirtualClock()), Node(VirtualClock(), role="estimator")
    assert isinstance(board.source, ChipSource) and isinstance(estimator.source, RemoteSource)
    assert not estimator.serves_config and not board.duties.remote and board.duties.sends_readings
    board.config.raw["Mode"] = LOCKSTEP
    board.apply_config()
    assert board.mode == LOCKSTEP and isinstance(board.source, PilSource)
    board.config.raw["Mode"] = NORMAL
    board.apply_config()
    assert board.source is board.base_source


def test_short_frames_on_every_input_are_counted_not_raised() -> None:
    node = Node(VirtualClock())
    f = node.frames
    short = [can.Message(arbitration_id=i, data=b"\x01", is_extended_id=False)
             for i in (f.frame_id(FAULT_NAME), f.wheel_id)]
    for msg in short:
        node.inject(msg)
    node.run(cycles=1)
    assert node.rx_errors == 2 and not node.faults.active
    node.config.raw["Mode"] = LOCKSTEP
    node.apply_config()
    before = node.pil.counters.rejected
    for name in ("PIL_Accel", "PIL_Step"):
        node.receive(can.Message(arbitration_id=f.frame_id(name), data=b"\x01", is_extended_id=False), 0)
    assert node.pil.counters.rejected == before + 2 and node.scheduler.stats.cycles == 1
