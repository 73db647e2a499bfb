"""PIL tests of the lean gate with vimu's pytest plugin: the gate reads the virtual IMU's angle frames from the bus
while the plugin's PIL session drives the node through a ride in lockstep.

    pip install vimu              # the plugin comes with it (entry point pytest11)
    pytest examples/traction_control
"""
from __future__ import annotations

import can
import numpy as np
import pytest

from lean_gate import LeanGate

from vimu import dbc
import cantools

LIMIT = 50.0  # deg; the ride leans to 50-55 deg in its deep corners and the hairpin


@pytest.mark.vimu_node(filter="ekf-gps")
def test_the_gate_cuts_torque_above_the_lean_limit_on_a_ride(vimu_pil, vimu_open_bus) -> None:
    ecu_bus = vimu_open_bus()  # the ECU's own connection to the bus, as on the bike
    gate = LeanGate(limit_deg=LIMIT)
    by_step: dict[int, float] = {}
    state = dbc.load().get_message_by_name("PIL_State")

    class Ecu(can.Listener):
        """The ECU's receive path: every frame to the gate. The test also notes which PIL step each angle frame
        belonged to (the node's PIL_State follows the angle frame of its cycle), to compare with the truth."""

        def __init__(self) -> None:
            self.factor: float | None = None

        def on_message_received(self, msg: can.Message) -> None:
            gate.on_frame(msg, msg.timestamp)
            if msg.arbitration_id == 0x102:
                self.factor = gate.torque_factor(msg.timestamp)
            elif msg.arbitration_id == state.frame_id and self.factor is not None:
                echo = int(state.decode(bytes(msg.data), decode_choices=False)["PilStepEcho"])
                by_step.setdefault(echo, self.factor)

    notifier = can.Notifier(ecu_bus, [Ecu()], timeout=0.1)
    try:
        # 10x real time: the gate is Python in this busy process, reading its own socket; faster, it falls behind
        result = vimu_pil(scenario="ride", filter="ekf-gps", seed=1, max_rate=1000).run(60.0)
    finally:
        notifier.stop()
    assert result.answered == result.sent == 6000 and result.lost == 0
    steps = np.array(sorted(k for k in by_step if k < 6000))
    # the ECU heard the angle frame of nearly every step (udp_multicast drops what a reader in a busy process takes
    # too late; a CAN controller would keep them all)
    assert len(steps) > 0.9 * 6000
    factors = np.array([by_step[k] for k in steps])
    lean = np.abs(result.truth[steps, 0])
    settled = result.t[steps] > 5.0
    # cut where the bike leans past the limit (with a margin for the estimate's error), full torque where upright
    assert (settled & (lean > LIMIT + 1.5)).sum() > 50  # the ride does lean that far
    assert np.all(factors[settled & (lean > LIMIT + 1.5)] == 0.0)
    assert np.all(factors[settled & (lean < LIMIT - 5.0 - 1.5)] == 1.0)


def test_the_gate_fails_safe_without_valid_angles() -> None:
    msg_db = cantools.database.load_file(str(dbc.PATH)).get_message_by_name("IMU_Angles")

    def frame(roll: float, valid: int) -> can.Message:
        data = msg_db.encode({"Roll": roll, "Pitch": 0.0, "Yaw": 0.0, "AngleFilter": 1, "AngleValid": valid,
                              "AngleFallback": 0, "AngleSpeedAided": 0, "AngleInputLate": 0, "AngleCounter": 0})
        return can.Message(arbitration_id=0x102, data=data, is_extended_id=False)

    gate = LeanGate(limit_deg=LIMIT, fallback=0.3, timeout_s=0.05)
    assert gate.torque_factor(0.0) == 0.3  # nothing heard yet
    gate.on_frame(frame(10.0, 1), 1.00)
    assert gate.torque_factor(1.01) == 1.0
    gate.on_frame(frame(47.5, 1), 1.02)
    assert gate.torque_factor(1.02) == pytest.approx(0.5)
    gate.on_frame(frame(10.0, 0), 1.03)  # the IMU lost its estimate
    assert gate.torque_factor(1.03) == 0.3
    gate.on_frame(frame(10.0, 1), 1.04)
    assert gate.torque_factor(1.04) == 1.0 and gate.torque_factor(1.2) == 0.3  # silent for 160 ms


@pytest.mark.vimu_node(filter="ekf-gps")
def test_the_node_reports_valid_angles_to_the_gate(vimu_node, vimu_client, vimu_open_bus) -> None:
    """Against the node in normal mode: its 0x102 frames keep the gate at full torque at rest."""
    assert vimu_client.get("filter") == 1  # set by the marker
    bus = vimu_open_bus()
    gate = LeanGate(limit_deg=LIMIT)
    seen = 0
    for _ in range(1000):
        msg = bus.recv(1.0)
        assert msg is not None, "no frame from the node"
        gate.on_frame(msg, msg.timestamp)
        if msg.arbitration_id == 0x102:
            seen += 1
            if seen == 50:
                break
    assert gate.torque_factor(gate.last_frame_s or 0.0) == 1.0
