"""The 0x0E5 configuration protocol, node side.

Every frame on 0x0E5 is 8 bytes: ``Command`` (the multiplexer), ``Response`` (0 request, 1 response), ``Write``
(parameter commands: 0 read, 1 write), ``ErrorCode`` (responses: 0 ACK, otherwise the NACK reason), and the
command's own signals; all named in the DBC. Every request gets exactly one response:

* a parameter command (``CanBaseId`` ... ``MagOffsetZ``) reads or writes that parameter; the response carries the
  value (the new one after a write, the unchanged one after a NACK);
* ``TempComp`` reads or writes one coefficient of eq. 3.15, addressed by quantity, axis, range and coefficient;
* ``ZeroOffset`` reads or writes one zero offset (what ``Zero`` captured), addressed by quantity and axis;
* ``Unlock`` (with the key), ``Lock``, ``Save`` (to non-volatile memory), ``Defaults`` (restore the defaults in
  RAM; ``Save`` makes them permanent), ``Reset`` (reboot: reload the store, apply the bit rate, lock), ``Zero``
  (capture the current offsets), ``Identify`` (firmware and protocol version).

**Security access** (as UDS service 0x27 does it): the key is the configuration's (``SetKey``, after an Unlock, kept
by ``Save``; the factory key :data:`UNLOCK_KEY` until then; ``Defaults`` leaves it). After :data:`MAX_ATTEMPTS`
wrong keys in a row every ``Unlock`` is answered ``Busy`` for :data:`LOCKOUT_S`, the right key too, and the delay
doubles with each further lockout up to :data:`LOCKOUT_MAX_S`; a Busy answer carries the seconds left in
``UnlockKey``. Only the right key outside a delay ends it. The delay lives in the node's RAM beside the protocol
and survives a ``Reset`` (the command an attacker on the bus has); a power cycle clears it. The ConfigCrc on the bus
leaves the key out; the key itself crosses the bus in the clear in every Unlock (CAN has no confidentiality). What
this does and does not protect against: README.

Writes (parameter, TempComp and ZeroOffset writes, Save, Defaults, Zero, SetKey) need an Unlock first; the lock
returns on Reset, on Lock, and :data:`LOCK_TIMEOUT_S` after the last accepted write or unlock. Unknown command,
wrong DLC, out-of-range value, write while locked: NACK, and nothing changes. A request the node cannot parse at all
is answered with ``Command=Invalid`` and the rejected command byte.
"""
from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import Any, Protocol

import can
from cantools.database.errors import DecodeError
from cantools.database.errors import Error as CantoolsError

from vimu.firmware_sim import FIRMWARE_VERSION, PROTOCOL_VERSION, params
from vimu.firmware_sim.config import FACTORY_KEY, Config, valid_key
from vimu.firmware_sim.errors import ConfigError, StoreError, VimuError
from vimu.firmware_sim.frames import CONFIG_ID, Frames, decode_raw
from vimu.firmware_sim.params import TC_AXES, TC_QUANTITIES, ParamError

UNLOCK_KEY = FACTORY_KEY  # bytes 56 49 4D 55, "VIMU": the factory key
LOCK_TIMEOUT_S = 30.0
#: wrong keys in a row before a lockout
MAX_ATTEMPTS = 3
#: the first lockout (s), doubled with each further one up to LOCKOUT_MAX_S
LOCKOUT_S = 10.0
LOCKOUT_MAX_S = 320.0
CONFIG_DLC = 8
MESSAGE = "IMU_Config"

log = logging.getLogger("vimu.protocol")


def _error_codes() -> dict[str, int]:
    sig = Frames().message(MESSAGE).get_signal_by_name("ErrorCode")
    return {str(name): int(code) for code, name in (sig.choices or {}).items()}


def _commands() -> dict[str, int]:
    sig = Frames().message(MESSAGE).get_signal_by_name("Command")
    return {str(name): int(code) for code, name in (sig.choices or {}).items()}


ERROR_CODES = _error_codes()
ERROR_NAMES = {v: k for k, v in ERROR_CODES.items()}
COMMANDS = _commands()
COMMAND_NAMES = {v: k for k, v in COMMANDS.items()}


def filler_values(command: int) -> dict[str, Any]:
    """Every signal of ``command``'s multiplexed group at its smallest legal raw value (0 where 0 is legal): the
    payload of a request that reads, or of a NACK that carries no value."""
    out: dict[str, Any] = {}
    msg = Frames().message(MESSAGE)
    for sig in msg.signals:
        if sig.multiplexer_ids and command in sig.multiplexer_ids:
            lo = float(sig.minimum) if sig.minimum is not None else 0.0
            raw = 0 if lo <= 0 else int(round((lo - float(sig.offset)) / float(sig.scale)))
            out[sig.name] = 0.0 if sig.is_float else raw
    return out


class Device(Protocol):
    """What the protocol needs from the board."""

    config: Config
    #: the Identify answer's HwRevision: the processor (DBC value table)
    hw_revision: int

    def apply_config(self) -> None: ...
    def save(self) -> None: ...  # raises StoreError
    def restore_defaults(self) -> None: ...
    def request_reset(self) -> None: ...
    def zero(self) -> None: ...  # raises ConfigError when no data to zero on


class ConfigServer:
    """The node's side of the 0x0E5 protocol: decodes each request, checks the unlock window and the value, acts on
    the ``device`` and answers with one frame (an ACK with the value, or a NACK with its reason)."""
    def __init__(self, frames: Frames, device: Device) -> None:
        self.frames = frames
        self.device = device
        self._msg = frames.message(MESSAGE)
        self.unlocked_until_ns: int | None = None
        self.requests = 0
        self.nacks = 0
        #: wrong keys since the last lockout or right key; lockouts since the last right key; the current one's end
        self.failed_keys = 0
        self.lockouts = 0
        self.busy_until_ns: int | None = None

    # --- lock ------------------------------------------------------------------------------------------------
    def unlocked(self, now_ns: int) -> bool:
        return self.unlocked_until_ns is not None and now_ns < self.unlocked_until_ns

    def lock(self) -> None:
        self.unlocked_until_ns = None

    def _touch(self, now_ns: int) -> None:
        self.unlocked_until_ns = now_ns + int(LOCK_TIMEOUT_S * 1e9)

    # --- requests --------------------------------------------------------------------------------------------
    def _reply(self, command: int, error: str = "Ack", write: int = 0,
               values: Mapping[str, Any] | None = None) -> can.Message:
        signals: dict[str, Any] = {"Command": command, "Response": 1, "Write": write, "ErrorCode": ERROR_CODES[error]}
        signals.update(values or {})
        if error == "Ack":
            return self.frames.encode(MESSAGE, signals, scaling=False)
        self.nacks += 1
        # a NACK echoes what it refuses, which may lie outside the DBC range: no range check on this encode
        data = self._msg.encode(signals, scaling=False, padding=False, strict=False)
        return can.Message(arbitration_id=CONFIG_ID, data=data, is_extended_id=False)

    def _invalid(self, rejected: int, error: str) -> can.Message:
        return self._reply(COMMANDS["Invalid"], error, values={"RejectedCommand": rejected & 0xFF})

    def handle(self, msg: can.Message, now_ns: int) -> can.Message | None:
        """The response to one frame on 0x0E5, or None when the frame is not a request (e.g. a response)."""
        try:
            return self._handle(msg, now_ns)
        # one frame never stops the node: a reply the DBC cannot encode (cantools' EncodeError: a stored value out of
        # its signal's range), a value error (ConfigError, NaN in a scaling), a table without the entry, the store
        except (CantoolsError, ValueError, LookupError, VimuError):
            log.exception("internal error while handling %s", msg)
            return self._invalid(bytes(msg.data)[0] if msg.data else 0xFF, "BadRequest")

    def _handle(self, msg: can.Message, now_ns: int) -> can.Message | None:
        if msg.arbitration_id != CONFIG_ID or msg.is_extended_id or msg.is_error_frame:
            return None
        data = bytes(msg.data)
        if msg.is_remote_frame or len(data) != CONFIG_DLC:
            if len(data) >= 2 and data[1] & 0x01:
                return None  # a (malformed) response from someone else: not ours to answer
            self.requests += 1
            command = data[0] if data else COMMANDS["Invalid"]
            if command in COMMAND_NAMES and command != COMMANDS["Invalid"]:
                return self._reply(command, "WrongDlc", values=self._current_values(command))
            return self._invalid(command, "WrongDlc")
        if data[1] & 0x01:
            return None  # a response (ours, echoed, or another node's)
        self.requests += 1
        try:
            req = decode_raw(self._msg, data)
        except DecodeError:
            return self._invalid(data[0], "UnknownCommand")
        command = int(req["Command"])
        if command == COMMANDS["Invalid"]:
            return self._invalid(command, "UnknownCommand")
        if int(req["ErrorCode"]) != 0:
            return self._reply(command, "BadRequest", int(req["Write"]), self._current_values(command))
        return self._dispatch(command, req, now_ns)

    def _current_values(self, command: int) -> dict[str, Any]:
        """What a NACK to ``command`` carries: the parameter's unchanged value, else the filler."""
        p = params.by_command(command)
        if p is not None:
            return {p.signal: self.device.config.raw[p.signal]}
        return filler_values(command)

    def _dispatch(self, command: int, req: dict[str, Any], now_ns: int) -> can.Message:
        name = COMMAND_NAMES[command]
        dev = self.device
        write = int(req["Write"])
        p = params.by_command(command)
        if p is not None:
            current = dev.config.raw[p.signal]
            if not write:
                return self._reply(command, values={p.signal: current})
            if not self.unlocked(now_ns):
                return self._reply(command, "Locked", 1, {p.signal: current})
            raw = int(req[p.signal])
            try:
                dev.config.set_raw(p.name, raw)  # checked: its range, and against the others (the IDs)
            except ParamError as exc:
                log.info("NACK %s: %s", name, exc)
                return self._reply(command, exc.reason, 1, {p.signal: current})
            dev.apply_config()
            self._touch(now_ns)
            return self._reply(command, write=1, values={p.signal: raw})
        if name == "TempComp":
            return self._tempcomp(command, req, write, now_ns)
        if name == "ZeroOffset":
            return self._zero_offset(command, req, write, now_ns)
        if name == "Unlock":
            return self._unlock(command, int(req["UnlockKey"]), now_ns)
        if name == "Lock":
            self.lock()
            return self._reply(command)
        if name == "Identify":
            major, minor, patch = FIRMWARE_VERSION
            return self._reply(command, values={"ProtocolVersion": PROTOCOL_VERSION, "FwMajor": major,
                                               "FwMinor": minor, "FwPatch": patch,
                                               "HwRevision": dev.hw_revision})
        if name == "Reset":
            dev.request_reset()
            return self._reply(command)
        # the remaining commands write
        if not self.unlocked(now_ns):
            return self._reply(command, "Locked", write, filler_values(command))
        if name == "Save":
            try:
                dev.save()
            except StoreError as exc:
                log.error("%s", exc)
                return self._reply(command, "StoreFailed")
        elif name == "Defaults":
            dev.restore_defaults()
        elif name == "SetKey":
            key = int(req["NewKey"])
            if not valid_key(key):
                return self._reply(command, "OutOfRange", 1, {"NewKey": 0})
            dev.config.unlock_key = key
            log.info("unlock key changed (Save keeps it)")
            self._touch(now_ns)
            return self._reply(command, write=1, values={"NewKey": key})
        elif name == "Zero":
            try:
                dev.zero()
            except ConfigError as exc:
                log.info("NACK Zero: %s", exc)
                return self._reply(command, "Busy")
        else:  # a command in the DBC this firmware does not implement
            return self._reply(command, "NotSupported", values=filler_values(command))
        self._touch(now_ns)
        return self._reply(command)

    def _unlock(self, command: int, key: int, now_ns: int) -> can.Message:
        """Unlock with the brute-force delay (see the module docstring)."""
        if self.busy_until_ns is not None and now_ns < self.busy_until_ns:
            left = -(-(self.busy_until_ns - now_ns) // 1_000_000_000)  # whole seconds, rounded up
            return self._reply(command, "Busy", values={"UnlockKey": int(left)})
        if key != self.device.config.unlock_key:
            self.lock()
            self.failed_keys += 1
            if self.failed_keys >= MAX_ATTEMPTS:
                delay = min(LOCKOUT_S * 2.0 ** self.lockouts, LOCKOUT_MAX_S)
                self.busy_until_ns = now_ns + int(delay * 1e9)
                self.lockouts += 1
                self.failed_keys = 0
                log.warning("%d wrong unlock keys: Unlock answers Busy for %g s (lockout %d)", MAX_ATTEMPTS, delay,
                            self.lockouts)
            return self._reply(command, "BadKey", values={"UnlockKey": 0})
        self.failed_keys = 0
        self.lockouts = 0
        self.busy_until_ns = None
        self._touch(now_ns)
        return self._reply(command, values={"UnlockKey": key})

    def _zero_offset(self, command: int, req: dict[str, Any], write: int, now_ns: int) -> can.Message:
        q, a = int(req["ZoQuantity"]), int(req["ZoAxis"])
        addr = {"ZoQuantity": q, "ZoAxis": a}
        cfg = self.device.config
        if a >= len(TC_AXES):
            return self._reply(command, "OutOfRange", write, {**addr, "ZoValue": 0.0})
        offsets = cfg.zero_accel if q == 0 else cfg.zero_gyro
        current = offsets[a]
        if not write:
            return self._reply(command, values={**addr, "ZoValue": current})
        if not self.unlocked(now_ns):
            return self._reply(command, "Locked", 1, {**addr, "ZoValue": current})
        try:
            cfg.set_zero(TC_QUANTITIES[q], a, float(req["ZoValue"]))
        except ParamError:
            return self._reply(command, "OutOfRange", 1, {**addr, "ZoValue": current})
        self.device.apply_config()
        self._touch(now_ns)
        return self._reply(command, write=1, values={**addr, "ZoValue": offsets[a]})

    def _tempcomp(self, command: int, req: dict[str, Any], write: int, now_ns: int) -> can.Message:
        q, a, r, c = int(req["TcQuantity"]), int(req["TcAxis"]), int(req["TcRange"]), int(req["TcCoef"])
        addr = {"TcQuantity": q, "TcAxis": a, "TcRange": r, "TcCoef": c}
        cfg = self.device.config
        try:
            quantity = TC_QUANTITIES[q]
            if a >= len(TC_AXES):
                raise ParamError(f"axis {a}")
            current = cfg.tc_get(quantity, r, a, c)
        except (IndexError, ParamError):
            return self._reply(command, "OutOfRange", write, {**addr, "TcValue": 0.0})
        if not write:
            return self._reply(command, values={**addr, "TcValue": current})
        if not self.unlocked(now_ns):
            return self._reply(command, "Locked", 1, {**addr, "TcValue": current})
        try:
            cfg.tc_set(quantity, r, a, c, float(req["TcValue"]))
        except ParamError:
            return self._reply(command, "OutOfRange", 1, {**addr, "TcValue": current})
        self.device.apply_config()
        self._touch(now_ns)
        return self._reply(command, write=1, values={**addr, "TcValue": cfg.tc_get(quantity, r, a, c)})
