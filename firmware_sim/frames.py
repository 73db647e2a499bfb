"""Every frame the board sends or receives, encoded and decoded through cantools and ``dbc/vimu.dbc``.

The DBC defines the output frames at the default base ID 0x100 (``IMU_Accel`` = base+0 ... ``SIM_HostStatus`` =
base+7, ``IMU_Health`` = base+8, ``SIM_FaultStatus`` = base+9). When the configured base ID moves, every output
frame moves by the same offset; ``IMU_Config`` (0x0E5, reserved by the datasheet), the emulated pin frame
``SIM_Pins`` (0x7F0), the processor-in-the-loop frames (``PIL_*``, 0x7F1-0x7FC) and the fault injection frame
``SIM_Fault`` (0x7FD) never move.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from collections.abc import Iterable, Mapping
from typing import TYPE_CHECKING, Any

import can

from vimu import dbc

if TYPE_CHECKING:
    from cantools.database.can import Database, Message

DBC_BASE_ID = 0x100
CONFIG_ID = 0x0E5
OUTPUT_NAMES = ("IMU_Accel", "IMU_Gyro", "IMU_Angles", "IMU_Status", "IMU_StatusTasks", "IMU_Mag", "IMU_MagRaw",
                "SIM_HostStatus", "IMU_Health", "SIM_FaultStatus")
#: the processor-in-the-loop frames: inputs the host sends (the step last), outputs the node answers each step
PIL_INPUT_NAMES = ("PIL_Accel", "PIL_Gyro", "PIL_Mag", "PIL_Gps", "PIL_Step")
PIL_OUTPUT_NAMES = ("PIL_Attitude", "PIL_State", "PIL_Filter", "PIL_Bias", "PIL_Status")
#: the emulator's fault injection frame (host -> node, never moves)
FAULT_NAME = "SIM_Fault"
FIXED_NAMES = ("IMU_Config", "SIM_Pins", FAULT_NAME) + PIL_INPUT_NAMES + PIL_OUTPUT_NAMES
#: the ECU's wheel-speed frame the node listens to, at the DBC's ID by default (parameter wheel-id moves it)
WHEEL_SPEED_NAME = "ECU_WheelSpeed"
#: the IDs from here up (SIM_Pins 0x7F0, the PIL frames 0x7F1-0x7FC) never move; the output block stays below
RESERVED_TOP_ID = 0x7F0


@cache
def wheel_speed_id() -> int:
    """The DBC's ID of the wheel-speed frame (read on first use: importing this module parses no DBC)."""
    return int(dbc.load().get_message_by_name(WHEEL_SPEED_NAME).frame_id)


def resolution_digits(scale: float) -> int:
    """The decimals a signal's resolution has (0.01 -> 2, 0.042 -> 3, 1 -> 0): physical values are rounded to
    them, so that 68 x 0.1 reads 6.8, not 6.800000000000001."""
    text = f"{float(scale):.12f}".rstrip("0")
    return len(text.split(".")[1]) if "." in text else 0


def decode_raw(message: Message, data: bytes) -> dict[str, Any]:
    """Raw signal values (no scaling, no choice names) of one frame; raises cantools' DecodeError."""
    values = message.decode(data, decode_choices=False, scaling=False, allow_truncated=False)
    if not isinstance(values, dict):
        raise TypeError(f"{message.name} is a container message")
    return values


@dataclass(frozen=True)
class Decoded:
    """A received frame decoded through the DBC."""

    name: str
    signals: dict[str, Any]
    message: can.Message


class Frames:
    """The DBC at a given base ID: encode by message name, decode any received frame."""

    def __init__(self, base_id: int = DBC_BASE_ID, database: Database | None = None,
                 wheel_id: int | None = None) -> None:
        self.db = database if database is not None else dbc.load()
        self._msgs: dict[str, Message] = {m.name: m for m in self.db.messages}
        # the decimals of each scaled integer signal, for rounding decoded values (floats are left as they are)
        self._digits: dict[str, dict[str, int]] = {
            m.name: {s.name: resolution_digits(float(s.scale)) for s in m.signals
                     if not s.is_float and float(s.scale) != 1.0}
            for m in self.db.messages
        }
        # signal ranges for clamping (saturating) before the encode
        self._limits: dict[str, tuple[tuple[str, float, float], ...]] = {
            m.name: tuple((s.name, float(s.minimum), float(s.maximum)) for s in m.signals
                          if s.minimum is not None and s.maximum is not None)
            for m in self.db.messages
        }
        self.base_id = DBC_BASE_ID
        self.wheel_id = int(wheel_id) if wheel_id is not None else wheel_speed_id()
        self.set_base(base_id)

    # --- IDs -----------------------------------------------------------------------------------------------
    def set_base(self, base_id: int, wheel_id: int | None = None) -> None:
        self.base_id = int(base_id)
        if wheel_id is not None:
            self.wheel_id = int(wheel_id)
        self._ids = {name: self.frame_id(name) for name in self._msgs}
        self._by_id = {fid: self._msgs[name] for name, fid in self._ids.items()}

    def frame_id(self, name: str) -> int:
        """The arbitration ID of a message at the current base ID."""
        dbc_id = self._msgs[name].frame_id
        if name in OUTPUT_NAMES:
            return dbc_id - DBC_BASE_ID + self.base_id
        if name == WHEEL_SPEED_NAME:
            return self.wheel_id
        return dbc_id

    def message(self, name: str) -> Message:
        return self._msgs[name]

    def output_ids(self) -> list[int]:
        return [self._ids[n] for n in OUTPUT_NAMES]

    # --- encode / decode -----------------------------------------------------------------------------------
    def encode_data(self, name: str, signals: Mapping[str, Any], clamp: bool = True, scaling: bool = True) -> bytes:
        """The payload of ``name``; numeric values outside the DBC range saturate at it when ``clamp``.

        ``scaling=False`` takes raw signal values (as the 0x0E5 protocol carries them) and never clamps.
        """
        msg = self._msgs[name]
        if not scaling or not clamp:
            return bytes(msg.encode(dict(signals), scaling=scaling, padding=False, strict=True))
        clamped: dict[str, Any] | None = None  # the caller's mapping stays as it was: a copy, only when one saturates
        for key, lo, hi in self._limits[name]:  # only the signals that have a range
            value: Any = signals.get(key)
            try:
                if not (value < lo or value > hi):  # inside (NaN: as it is)
                    continue
            except TypeError:  # not given (cantools says so), a choice's name
                continue
            if clamped is None:
                clamped = dict(signals)
            clamped[key] = lo if value < lo else hi
        # every numeric value is inside its DBC range now; cantools still checks that every signal is given
        return bytes(msg.encode(signals if clamped is None else clamped, scaling=True, padding=False, strict=False))

    def encode(self, name: str, signals: Mapping[str, Any], clamp: bool = True, scaling: bool = True) -> can.Message:
        """A python-can message ready to send."""
        msg = self._msgs[name]
        return can.Message(
            arbitration_id=self._ids[name],
            data=self.encode_data(name, signals, clamp, scaling),
            is_extended_id=msg.is_extended_frame,
        )

    def lookup(self, arbitration_id: int, is_extended_id: bool = False) -> Message | None:
        msg = self._by_id.get(arbitration_id)
        if msg is None or msg.is_extended_frame != is_extended_id:
            return None
        return msg

    def decode(self, message: can.Message, decode_choices: bool = True, scaling: bool = True) -> Decoded | None:
        """Decode a received frame; ``None`` for an ID the DBC does not know. Raises cantools' DecodeError."""
        msg = self.lookup(message.arbitration_id, message.is_extended_id)
        if msg is None or message.is_remote_frame or message.is_error_frame:
            return None
        values = msg.decode(bytes(message.data), decode_choices=decode_choices, scaling=scaling,
                            allow_truncated=False)
        if not isinstance(values, dict):
            raise TypeError(f"{msg.name} is a container message")
        if scaling:
            for key, n in self._digits[msg.name].items():  # cantools' dict is this call's own: rounded in place
                value = values.get(key)
                if isinstance(value, float):
                    values[key] = round(value, n)
        return Decoded(msg.name, values, message)


def accept_only(bus: can.BusABC | None, ids: Iterable[int]) -> None:
    """Receive only the standard ``ids`` on ``bus`` where the bus filters below python-can (SocketCAN's kernel; the
    node's link on udp_multicast, a socket filter in the kernel: foreign frames never wake the process). Elsewhere no
    filter: python-can would filter in ``recv``, whose ``recv(0)`` answers None after a foreign frame with more queued
    behind it, so the caller checks IDs itself (also where the kernel filters: udp_multicast's keeps a superset)."""
    if bus is None:
        return
    try:
        bus.set_filters([{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in ids])
        if not getattr(bus, "_is_filtered", False):
            bus.set_filters(None)
    except (can.CanError, NotImplementedError, OSError):
        bus.set_filters(None)
