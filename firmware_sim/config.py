"""The board's active configuration (its RAM image): parameters, temperature compensation, zero offsets."""
from __future__ import annotations

import binascii
import json
import math
import struct
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from vimu.firmware_sim import params
from vimu.firmware_sim.errors import ConfigError
from vimu.firmware_sim.params import PARAMS, TC_AXES, TC_COEFS, TC_QUANTITIES, TC_RANGES, ParamError

if TYPE_CHECKING:
    import numpy as np


def _f32(value: float) -> float:
    """Round to the nearest float32, as the coefficient travels in the TcValue signal (finite, in range)."""
    return float(struct.unpack("<f", struct.pack("<f", value))[0])


def _zero_tc() -> dict[str, list[list[list[float]]]]:
    return {q: [[[0.0] * len(TC_COEFS) for _ in TC_AXES] for _ in TC_RANGES[q]] for q in TC_QUANTITIES}


#: the unlock key a board leaves the factory with (bytes 56 49 4D 55, "VIMU"); SetKey changes it
FACTORY_KEY = 0x554D4956


def valid_key(key: int) -> bool:
    """A key SetKey takes: 32 bits, not all zeros nor all ones (an erased or blank memory's)."""
    return 0 < key < 0xFFFFFFFF


@dataclass
class Config:
    """Raw parameter values by DBC signal name, plus the tables that are not single parameters."""

    raw: dict[str, int] = field(default_factory=lambda: {p.signal: p.default_raw for p in PARAMS})
    #: tempcomp[quantity][range index][axis][coef] (eq. 3.15: Comp(T) = A T^3 + B T^2 + C T + D)
    tempcomp: dict[str, list[list[list[float]]]] = field(default_factory=_zero_tc)
    #: offsets captured by the Zero command, subtracted from the readings (g and deg/s)
    zero_accel: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    zero_gyro: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    #: the 0x0E5 unlock key (not a parameter: no command reads it back)
    unlock_key: int = FACTORY_KEY

    # --- parameters --------------------------------------------------------------------------------------------
    def value(self, name: str) -> float:
        p = params.get(name)
        return p.from_raw(self.raw[p.signal])

    def set_raw(self, name: str, raw: int) -> None:
        self.update_raw({name: raw})

    def update_raw(self, values: dict[str, int]) -> None:
        """Several parameters at once (a configuration file, ``--set``), all or nothing: each checked, then the
        combination (the IDs against each other), so that the order they come in does not matter."""
        new = dict(self.raw)
        for name, raw in values.items():
            p = params.get(name)
            p.check_raw(int(raw))
            new[p.signal] = int(raw)
        params.check_ids(new["CanBaseId"], new["WheelSpeedId"])
        self.raw = new

    def set(self, name: str, value: float) -> None:
        p = params.get(name)
        self.raw[p.signal] = p.to_raw(value)

    # --- temperature compensation ------------------------------------------------------------------------------
    def tc_index(self, quantity: str, range_index: int, axis: int, coef: int) -> tuple[str, int, int, int]:
        if quantity not in TC_QUANTITIES:
            raise ParamError(f"tempcomp quantity {quantity!r} is not one of {TC_QUANTITIES}")
        if not 0 <= range_index < len(TC_RANGES[quantity]):
            raise ParamError(f"tempcomp range index {range_index} does not exist for {quantity}")
        if not 0 <= axis < len(TC_AXES) or not 0 <= coef < len(TC_COEFS):
            raise ParamError(f"tempcomp axis {axis} / coefficient {coef} does not exist")
        return quantity, range_index, axis, coef

    def tc_get(self, quantity: str, range_index: int, axis: int, coef: int) -> float:
        q, r, a, c = self.tc_index(quantity, range_index, axis, coef)
        return self.tempcomp[q][r][a][c]

    def tc_set(self, quantity: str, range_index: int, axis: int, coef: int, value: float) -> None:
        q, r, a, c = self.tc_index(quantity, range_index, axis, coef)
        if not math.isfinite(value) or abs(value) > 3.4e38:
            raise ParamError(f"tempcomp coefficient {value!r} is not a finite float32")
        self.tempcomp[q][r][a][c] = _f32(value)

    # --- zero offsets ---------------------------------------------------------------------------------------
    #: the largest zero offset a ZeroOffset write accepts: a quarter of the largest range (4 g, 500 deg/s)
    ZERO_LIMITS = {"accel": 4.0, "gyro": 500.0}

    def set_zero(self, quantity: str, axis: int, value: float) -> None:
        """One zero offset (g or deg/s), as the ZeroOffset command writes it (float32)."""
        if quantity not in self.ZERO_LIMITS or not 0 <= axis < len(TC_AXES):
            raise ParamError(f"zero offset {quantity!r} axis {axis} does not exist")
        limit = self.ZERO_LIMITS[quantity]
        if not math.isfinite(value) or abs(value) > limit:
            raise ParamError(f"zero offset {value!r} is outside +-{limit:g}")
        (self.zero_accel if quantity == "accel" else self.zero_gyro)[axis] = _f32(value)

    def tc_polynomials(self, quantity: str, range_value: int) -> np.ndarray:
        """(3, 4) array of [A, B, C, D] per axis for the active range."""
        import numpy as np  # the node's, not the command line's: `vimu config` reads a Config without numpy

        r = TC_RANGES[quantity].index(range_value)
        return np.array(self.tempcomp[quantity][r], dtype=float)

    # --- serialisation -----------------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {
            "params": {p.name: self.raw[p.signal] for p in PARAMS},
            "tempcomp": self.tempcomp,
            "zero_accel": list(self.zero_accel),
            "zero_gyro": list(self.zero_gyro),
            "unlock_key": self.unlock_key,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Config:
        """Validate every value; raises ConfigError on anything unexpected (never a partial config)."""
        cfg = cls()
        try:
            values: dict[str, int] = {}
            for name, raw in dict(data["params"]).items():
                if name not in params.BY_NAME:
                    continue  # a parameter of a newer firmware: ignore
                if not isinstance(raw, int) or isinstance(raw, bool):
                    raise ParamError(f"{name}: raw value {raw!r} is not an integer")
                values[name] = raw
            cfg.update_raw(values)  # as a whole: the IDs are checked against each other, in any order
            tc = data.get("tempcomp", {})
            for q in TC_QUANTITIES:
                for r in range(len(TC_RANGES[q])):
                    for a in range(len(TC_AXES)):
                        for c in range(len(TC_COEFS)):
                            cfg.tc_set(q, r, a, c, float(tc[q][r][a][c]) if q in tc else 0.0)
            for key in ("zero_accel", "zero_gyro"):
                vec = [float(v) for v in data.get(key, [0.0, 0.0, 0.0])]
                if len(vec) != 3 or not all(math.isfinite(v) for v in vec):
                    raise ConfigError(f"{key}: expected three finite numbers")
                setattr(cfg, key, vec)
            k = data.get("unlock_key", FACTORY_KEY)
            if not isinstance(k, int) or isinstance(k, bool) or not valid_key(k):
                raise ConfigError(f"unlock_key: {k!r} is not a key (1..0xFFFFFFFE)")
            cfg.unlock_key = k
        except ConfigError:
            raise
        except (KeyError, IndexError, TypeError, ValueError) as exc:
            raise ConfigError(f"malformed configuration: {exc!r}") from exc
        return cfg

    def persisted(self) -> Config:
        """What a Save keeps: this configuration with the parameters that are not saved (``mode``) at their
        defaults."""
        out = self.copy()
        for p in PARAMS:
            if not p.persist:
                out.raw[p.signal] = p.default_raw
        return out

    def canonical_bytes(self) -> bytes:
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":")).encode()

    def crc16(self) -> int:
        """CRC-16/CCITT-FALSE of the canonical configuration (the ConfigCrc status signal)."""
        # without the key: the CRC is on the bus every 100 ms, and 16 bits of a key are not to be given away
        body = self.to_dict()
        body.pop("unlock_key")
        return binascii.crc_hqx(json.dumps(body, sort_keys=True, separators=(",", ":")).encode(), 0xFFFF)

    def copy(self) -> Config:
        return Config.from_dict(json.loads(self.canonical_bytes()))
