"""The one place where received data frames become readings (beside the sensor models): the ECU's wheel speeds,
the sensor board's frames (the estimator), and in HIL the rig's shaft (its motion drives the sensor models) and the
GPS node's fixes (the board's GPS input). The PIL inputs are :class:`~vimu.firmware_sim.sensors.pil.PilInputs`'."""
from __future__ import annotations

import time

import can
from cantools.database.errors import DecodeError

from vimu.firmware_sim.clock import Clock
from vimu.firmware_sim.frames import Frames, decode_raw
from vimu.firmware_sim.scenarios.rig import RigMotion
from vimu.firmware_sim.sensors.gps import BusGps
from vimu.firmware_sim.sensors.remote import RemoteImu
from vimu.firmware_sim.sensors.wheel import WheelInput
from vimu.firmware_sim.units import DEG

#: the HIL rig's and the GPS node's frames (fixed IDs): the motion and the fixes of a node in HIL mode
RIG_STATE_NAME = "RIG_State"
GPS_VELOCITY_NAME = "GPS_Velocity"
#: a received frame's age from its timestamp is believed up to this (s); beyond, the clocks disagree: age 0
MAX_FRAME_AGE_S = 0.1


class BusInputs:
    """The data frames a node takes from the bus, by ID: ``wheel`` always, ``remote`` (the estimator), ``rig``
    (HIL: the scenario is the rig's motion) and ``gps`` (a GPS on the bus) when the node has them."""

    def __init__(self, frames: Frames, clock: Clock, wheel: WheelInput, remote: RemoteImu | None = None,
                 rig: RigMotion | None = None, gps: BusGps | None = None) -> None:
        self.frames, self.clock, self.wheel, self.remote, self.rig, self.gps = frames, clock, wheel, remote, rig, gps
        self.rig_id = frames.frame_id(RIG_STATE_NAME) if rig is not None else -1
        self.gps_id = frames.frame_id(GPS_VELOCITY_NAME) if gps is not None else -1

    def ids(self) -> set[int]:
        remote = set(self.remote.ids) if self.remote is not None else set()
        return {self.frames.wheel_id} | remote | ({self.rig_id, self.gps_id} - {-1})

    def accept(self, msg: can.Message, t: float) -> bool | None:
        """Take a frame received at ``t`` (node time, s): None when it is none of these, False for one that
        cannot be read (too short for the DBC, or a remote frame on the rig's or the GPS's ID: a receive error)."""
        fid = msg.arbitration_id
        if fid == self.frames.wheel_id:
            return self.wheel.accept(msg)
        if self.remote is not None and fid in self.remote.ids:
            self.remote.accept(msg)
            return True
        if fid not in (self.rig_id, self.gps_id):
            return None
        if msg.is_remote_frame:
            return False
        message = self.frames.message(RIG_STATE_NAME if fid == self.rig_id else GPS_VELOCITY_NAME)
        try:
            raw = decode_raw(message, bytes(msg.data[:message.length]))
        except DecodeError:  # too short: one bad frame, not a stopped node
            return False
        v = {sig.name: raw[sig.name] * float(sig.scale) + float(sig.offset) for sig in message.signals}
        if fid == self.rig_id and self.rig is not None:
            self.rig.feed(float(v["RigAngle"]) * DEG, float(v["RigRate"]) * DEG, t - self._age(msg),
                          int(v["RigCounter"]))
        elif self.gps is not None:
            self.gps.accept(float(v["GpsVelN"]), float(v["GpsVelE"]), float(v["GpsVelD"]), int(v["GpsFix"]),
                            int(v["GpsCounter"]))
        return True

    def _age(self, msg: can.Message) -> float:
        """The rig's report is as old as the frame: its bus timestamp (a real clock) tells, in real time."""
        if self.clock.is_virtual or not msg.timestamp:
            return 0.0
        age = time.time() - float(msg.timestamp)
        return age if 0.0 <= age <= MAX_FRAME_AGE_S else 0.0
