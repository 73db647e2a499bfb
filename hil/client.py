"""The host side of the 0x0E5 configuration protocol (what the vendor tool does over a PCAN dongle).

    with can.Bus(...) as bus:
        node = ConfigClient(bus)
        node.set("accel-range", "4g")      # unlocks first
        node.save()
"""
from __future__ import annotations

import time
from typing import Any
from collections.abc import Callable, Mapping

import can
from cantools.database.errors import DecodeError

from vimu.firmware_sim import params
from vimu.firmware_sim.config import Config
from vimu.firmware_sim.errors import NackError, ResponseTimeoutError
from vimu.firmware_sim.frames import CONFIG_ID, Frames, decode_raw
from vimu.firmware_sim.params import TC_AXES, TC_COEFS, TC_QUANTITIES, TC_RANGES
from vimu.firmware_sim.protocol import COMMANDS, ERROR_NAMES, MAX_ATTEMPTS, MESSAGE, UNLOCK_KEY, filler_values

DEFAULT_TIMEOUT_S = 1.0


class ConfigClient:
    """The tool's side of the 0x0E5 protocol on ``bus``: identify, get, set, unlock, save, reset, as ``vimu config``
    and the PIL sessions use it; a NACK or no answer within ``timeout`` raises a :class:`ProtocolError`."""
    def __init__(self, bus: can.BusABC, timeout: float = DEFAULT_TIMEOUT_S, key: int = UNLOCK_KEY,
                 on_other: Callable[[can.Message], None] | None = None) -> None:
        self.bus = bus
        self.timeout = timeout
        #: called with every frame an exchange reads that is not its answer (a monitor beside the client)
        self.on_other = on_other
        #: the last exchange's time from the request sent to its answer (s)
        self.last_latency_s: float | None = None
        #: the unlock key the writes unlock with (the factory key unless the node's was changed: SetKey)
        self.key = key
        self.last_nack: dict[str, Any] | None = None
        self.frames = Frames()
        self._msg = self.frames.message(MESSAGE)

    # --- one exchange ----------------------------------------------------------------------------------------
    def request(self, command: str, signals: Mapping[str, Any] | None = None, write: bool = False) -> dict[str, Any]:
        """Send one request and return the node's ACK (raw signal values). Raises NackError, ResponseTimeoutError."""
        code = COMMANDS[command]
        payload = {"Command": code, "Response": 0, "Write": int(write), "ErrorCode": 0, **filler_values(code)}
        payload.update(signals or {})
        msg = self.frames.encode(MESSAGE, payload, scaling=False)
        self._drain()
        self.bus.send(msg)
        sent = time.monotonic()
        deadline = sent + self.timeout
        other = self.on_other
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise ResponseTimeoutError(
                    f"no response to {command} on 0x{CONFIG_ID:03X} within {self.timeout:g} s: "
                    "is the node on this bus?")
            rx = self.bus.recv(left)
            if rx is None:
                continue
            resp = None
            if rx.arbitration_id == CONFIG_ID and not rx.is_extended_id and len(rx.data) == 8:
                try:
                    resp = decode_raw(self._msg, bytes(rx.data))
                except DecodeError:  # a mux value (command) this DBC does not know: not our answer
                    resp = None
            rejected = resp is not None and resp["Command"] == COMMANDS["Invalid"] and \
                resp.get("RejectedCommand") == code
            if resp is None or not resp["Response"] or (resp["Command"] != code and not rejected):
                if other is not None:
                    other(rx)
                continue
            self.last_latency_s = time.monotonic() - sent
            err = int(resp["ErrorCode"])
            if err:
                self.last_nack = resp
                raise NackError(command, err, ERROR_NAMES.get(err, "unknown error"))
            return resp

    def _drain(self) -> None:
        for _ in range(10000):
            rx = self.bus.recv(0.0)
            if rx is None:
                return
            if self.on_other is not None:
                self.on_other(rx)

    # --- commands --------------------------------------------------------------------------------------------
    def unlock(self, key: int | None = None) -> None:
        """Unlock with ``key`` (default: the client's). A node locked out after wrong keys answers Busy: the
        NackError then says for how many seconds more."""
        try:
            self.request("Unlock", {"UnlockKey": self.key if key is None else key})
        except NackError as exc:
            if exc.reason == "Busy":
                raise NackError("Unlock", exc.code, f"Busy: locked out after {MAX_ATTEMPTS} wrong keys, "
                                                    f"{self._busy_left()} s left") from None
            raise

    def _busy_left(self) -> str:
        """The seconds a Busy answer to Unlock carried (its UnlockKey), as text."""
        return "?" if self.last_nack is None else str(int(self.last_nack.get("UnlockKey", 0)))

    def set_key(self, new_key: int, unlock: bool = True) -> None:
        """SetKey (after an Unlock with the current key): the node's key in RAM; ``save`` keeps it. The client
        then unlocks with the new one."""
        if unlock:
            self.unlock()
        self.request("SetKey", {"NewKey": int(new_key)}, write=True)
        self.key = int(new_key)

    def lock(self) -> None:
        self.request("Lock")

    def save(self) -> None:
        self.request("Save")

    def defaults(self) -> None:
        self.request("Defaults")

    def reset(self) -> None:
        self.request("Reset")

    def zero(self) -> None:
        self.request("Zero")

    def identify(self) -> dict[str, int]:
        r = self.request("Identify")
        return {k: int(r[k]) for k in ("ProtocolVersion", "FwMajor", "FwMinor", "FwPatch", "HwRevision")}

    def set_zero_input(self, grounded: bool) -> None:
        """Drive the emulated zero-offset input pin (the SIM_Pins frame; the node does not answer it)."""
        self.bus.send(self.frames.encode("SIM_Pins", {"ZeroInput": int(grounded)}))

    def press_zero_input(self, hold_s: float = 0.1) -> None:
        """Ground the pin for ``hold_s`` seconds, then open it: one zero capture."""
        self.set_zero_input(True)
        time.sleep(hold_s)
        self.set_zero_input(False)

    def get_raw(self, name: str) -> int:
        p = params.get(name)
        return int(self.request(p.signal)[p.signal])

    def get(self, name: str) -> float:
        """The parameter's physical value (Hz, g, deg/s, ...)."""
        p = params.get(name)
        return p.from_raw(self.get_raw(name))

    def set_raw(self, name: str, raw: int, unlock: bool = True) -> int:
        p = params.get(name)
        if unlock:
            self.unlock()
        return int(self.request(p.signal, {p.signal: raw}, write=True)[p.signal])

    def set(self, name: str, value: str | float, unlock: bool = True) -> int:
        """Set from human text ('4g', '500k', '0x200') or a physical number; checked locally first (ConfigError)."""
        p = params.get(name)
        raw = p.parse(value) if isinstance(value, str) else p.to_raw(value)
        return self.set_raw(name, raw, unlock)

    def read_config(self, all_ranges: bool = False) -> Config:
        """The node's active configuration as far as the protocol shows it: every parameter, the zero offsets and
        the temperature coefficients of the active ranges (of every range with ``all_ranges``)."""
        cfg = Config()
        for p in params.PARAMS:
            cfg.raw[p.signal] = self.get_raw(p.name)
        for q in TC_QUANTITIES:
            for a, axis in enumerate(TC_AXES):
                (cfg.zero_accel if q == "accel" else cfg.zero_gyro)[a] = self.zero_get(q, axis)
        active = {"accel": int(cfg.value("accel-range")), "gyro": int(cfg.value("gyro-range"))}
        for q in TC_QUANTITIES:
            for r in (TC_RANGES[q] if all_ranges else (active[q],)):
                for a, axis in enumerate(TC_AXES):
                    for c, coef in enumerate(TC_COEFS):
                        cfg.tc_set(q, TC_RANGES[q].index(r), a, c, self.tc_get(q, r, axis, coef))
        return cfg

    def tc_address(self, quantity: str, range_value: int, axis: str, coef: str) -> dict[str, int]:
        return {"TcQuantity": TC_QUANTITIES.index(quantity), "TcAxis": TC_AXES.index(axis),
                "TcRange": TC_RANGES[quantity].index(range_value), "TcCoef": TC_COEFS.index(coef)}

    def tc_get(self, quantity: str, range_value: int, axis: str, coef: str) -> float:
        return float(self.request("TempComp", self.tc_address(quantity, range_value, axis, coef))["TcValue"])

    def zero_get(self, quantity: str, axis: str) -> float:
        """One zero offset (g or deg/s) as the node holds it (float32)."""
        addr = {"ZoQuantity": TC_QUANTITIES.index(quantity), "ZoAxis": TC_AXES.index(axis)}
        return float(self.request("ZeroOffset", addr)["ZoValue"])

    def zero_set(self, quantity: str, axis: str, value: float, unlock: bool = True) -> float:
        if unlock:
            self.unlock()
        addr = {"ZoQuantity": TC_QUANTITIES.index(quantity), "ZoAxis": TC_AXES.index(axis)}
        return float(self.request("ZeroOffset", {**addr, "ZoValue": float(value)}, write=True)["ZoValue"])

    def tc_set(self, quantity: str, range_value: int, axis: str, coef: str, value: float,
               unlock: bool = True) -> float:
        if unlock:
            self.unlock()
        addr = self.tc_address(quantity, range_value, axis, coef)
        return float(self.request("TempComp", {**addr, "TcValue": float(value)}, write=True)["TcValue"])
