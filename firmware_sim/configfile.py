"""The board's configuration file: the TOML that ``vimu config export`` writes and ``vimu config import`` sends
back over 0x0E5, and that ``vimu run --config`` and ``vimu simulate --config`` load into the node's RAM.

    format = 1
    [node]      firmware, hardware, build, exported  (informative)
    [params]    name = "value"                      every saved parameter, as `vimu config set` takes it (a
                                                    RAM-only one, ``mode``, is refused unless at its default,
                                                    which is left out: a file is a saved state)
    [zero]      accel = [x, y, z]  gyro = [x, y, z]  the Zero command's offsets (g, deg/s)
    [tempcomp]  accel."8".x = [A, B, C, D] ...      eq. 3.15's coefficients per quantity, range and axis

A file is checked completely before anything is applied: a bad one is a ConfigError naming the key.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

from vimu.firmware_sim import params
from vimu.firmware_sim.config import Config
from vimu.firmware_sim.errors import ConfigError
from vimu.firmware_sim.params import TC_AXES, TC_COEFS, TC_QUANTITIES, TC_RANGES

EXPORT_FORMAT = 1

TcRow = tuple[str, int, str, str, float]


def tc_row(quantity: str, rng: Any, axis: str, coef: str, value: Any, where: str) -> TcRow:
    try:
        q = str(quantity).strip()
        r = int(str(rng).strip().removesuffix("g").removesuffix("dps"))
        a, c, v = str(axis).strip(), str(coef).strip(), float(value)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None
    if q not in TC_QUANTITIES or r not in TC_RANGES[q] or a not in TC_AXES or c not in TC_COEFS:
        raise ConfigError(f"{where}: no coefficient {q} range {r} axis {a} coef {c}")
    if v != v or abs(v) > 3.4e38:
        raise ConfigError(f"{where}: {value!r} is not a float32 value")
    return q, r, a, c, v


def _table(value: Any, key: str, path: Path) -> dict[str, Any]:
    """``value``, the TOML table at ``key``; raises ConfigError naming the key when it is not a table
    (``params = 5``)."""
    if not isinstance(value, dict):
        raise ConfigError(f"{path}: {key} must be a table")
    return value


def _ram_only(path: Path, p: params.Param, raw: int) -> None:
    """A RAM-only parameter in a file (``mode``; exports before they were left out wrote it at its default): at
    its default it is left out, any other value is a ConfigError (imported, ``mode = "pil-lockstep"`` switched the
    node to PIL frames nobody sends)."""
    if raw != p.default_raw:
        raise ConfigError(f"{path}: {p.name} = {p.format_raw(raw)} is RAM-only (not saved, not exported; every boot "
                          f"starts {p.format_raw(p.default_raw)}): remove it from the file"
                          + (" (vimu run --pil and vimu pil set the mode)" if p.name == "mode" else ""))


def read_export(path: Path) -> tuple[dict[str, int], list[TcRow], dict[tuple[str, str], float]]:
    """An export file -> raw parameter values, coefficient rows and zero offsets; raises ConfigError naming what is
    wrong."""
    import tomllib  # only an import reads TOML: the other `vimu config` operations start without it

    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"cannot read {path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:  # TOML is UTF-8
        raise ConfigError(f"{path}: not TOML: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not TOML: {exc}") from None
    if doc.get("format") != EXPORT_FORMAT:
        raise ConfigError(f"{path}: unknown export format {doc.get('format')!r} (expected {EXPORT_FORMAT})")
    raw: dict[str, int] = {}
    for name, value in _table(doc.get("params", {}), "params", path).items():
        if name not in params.BY_NAME:
            raise ConfigError(f"{path}: unknown parameter {name!r}")
        p = params.get(name)
        try:
            value_raw = p.parse(str(value))
        except ConfigError as exc:
            raise ConfigError(f"{path}: {exc}") from None
        if not p.persist:
            _ram_only(path, p, value_raw)
            continue  # at its default: what every boot starts with, nothing to apply
        raw[name] = value_raw
    zero: dict[tuple[str, str], float] = {}
    for q, vec in _table(doc.get("zero", {}), "zero", path).items():
        if q not in TC_QUANTITIES or not isinstance(vec, list) or len(vec) != len(TC_AXES):
            raise ConfigError(f"{path}: zero.{q} must be accel or gyro = [x, y, z]")
        for a, v in zip(TC_AXES, vec):
            try:
                value = float(v)
            except (TypeError, ValueError):
                raise ConfigError(f"{path}: zero.{q}: {v!r} is not a number") from None
            limit = Config.ZERO_LIMITS[q]
            if value != value or abs(value) > limit:
                raise ConfigError(f"{path}: zero.{q}.{a} = {v!r} is outside +-{limit:g}")
            zero[(q, a)] = value
    rows: list[TcRow] = []
    for q, ranges in _table(doc.get("tempcomp", {}), "tempcomp", path).items():
        for rng, axes in _table(ranges, f"tempcomp.{q}", path).items():
            for axis, coefs in _table(axes, f"tempcomp.{q}.{rng}", path).items():
                if not isinstance(coefs, list) or len(coefs) != len(TC_COEFS):
                    raise ConfigError(f"{path}: tempcomp.{q}.{rng}.{axis} must be [A, B, C, D]")
                rows += [tc_row(q, rng, axis, c, v, f"{path} tempcomp.{q}.{rng}.{axis}")
                         for c, v in zip(TC_COEFS, coefs)]
    return raw, rows, zero


def apply_export(config: Config, path: Path) -> None:
    """Load an export file into ``config`` (RAM: nothing saved), all or nothing."""
    raw, rows, zero = read_export(path)
    new = config.copy()
    try:
        new.update_raw(raw)
        for q, rng, axis, coef, value in rows:
            new.tc_set(q, TC_RANGES[q].index(rng), TC_AXES.index(axis), TC_COEFS.index(coef), value)
        for (q, axis), value in zero.items():
            new.set_zero(q, TC_AXES.index(axis), value)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    config.raw, config.tempcomp = new.raw, new.tempcomp
    config.zero_accel, config.zero_gyro = new.zero_accel, new.zero_gyro
