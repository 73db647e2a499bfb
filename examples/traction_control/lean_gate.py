"""An ECU-side function, as a user of vimu writes one: a traction-control lean gate.

The engine controller cuts the torque when the bike leans too far: it reads the IMU's angle frame (``IMU_Angles``,
0x102 at the default base ID) from the CAN bus and gives a torque factor: 1.0 (full torque) upright and in normal
corners, falling linearly to 0.0 between ``limit - ramp`` and ``limit`` degrees of lean. It fails safe: no angle frame
for ``timeout_s`` or a frame with ``AngleValid = 0`` (the IMU does not know its lean) gives the reduced
``fallback`` factor until valid frames come again.

It decodes the frame with cantools and the IMU's DBC, as an ECU project would with the supplier's DBC file.
"""
from __future__ import annotations

import can
import cantools

from vimu import dbc  # vimu's DBC (dbc/vimu.dbc); a project would keep its own copy of the supplier's file


class LeanGate:
    def __init__(self, limit_deg: float = 50.0, ramp_deg: float = 5.0, fallback: float = 0.3,
                 timeout_s: float = 0.05, angles_id: int = 0x102) -> None:
        self.db = cantools.database.load_file(str(dbc.PATH))
        self.message = self.db.get_message_by_name("IMU_Angles")
        self.angles_id = angles_id
        self.limit, self.ramp, self.fallback, self.timeout = limit_deg, ramp_deg, fallback, timeout_s
        self.roll: float | None = None
        self.valid = False
        self.last_frame_s: float | None = None

    def on_frame(self, msg: can.Message, now_s: float) -> None:
        if msg.arbitration_id != self.angles_id or msg.is_extended_id or len(msg.data) != 8:
            return
        d = self.message.decode(bytes(msg.data), decode_choices=False)
        self.roll = float(d["Roll"])
        self.valid = bool(d["AngleValid"])
        self.last_frame_s = now_s

    def torque_factor(self, now_s: float) -> float:
        if self.last_frame_s is None or now_s - self.last_frame_s > self.timeout or not self.valid:
            return self.fallback
        assert self.roll is not None
        lean = abs(self.roll)
        if lean <= self.limit - self.ramp:
            return 1.0
        if lean >= self.limit:
            return 0.0
        return (self.limit - lean) / self.ramp
