"""Any IMU log in CSV as vimu telemetry (``vimu telemetry import``; its options are :mod:`vimu.tools.telemetry`'s
docstring): the columns mapped (:func:`read_log`), turned into vimu's units and FRD axes (:func:`convert`: accel in
g as specific force, gyro deg/s, mag uT; ``v_frd = A v_in``, a reference quaternion as ZYX angles against NED,
``R_ned_frd = T R_world_in A^T``), put on the node's 100 Hz grid (:func:`resample`) and written
(:func:`write`), with the :func:`report` of what was read: rates, gaps, ranges, the start's tilt, warnings. Bad
input raises :class:`~vimu.firmware_sim.errors.TelemetryError` naming the line (an option's text:
:class:`SpecError`)."""
from __future__ import annotations

import csv
import math
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any
from collections.abc import Iterator

import numpy as np

from vimu.firmware_sim import params
from vimu.firmware_sim.errors import TelemetryError
from vimu.firmware_sim.scenarios.telemetry import GZIP_ERRORS, Telemetry, incomplete_group, number, open_text
from vimu.firmware_sim.sensors.bmi160 import range_advice
from vimu.firmware_sim.units import G0, RAD


SENSOR_KEYS = ("ax", "ay", "az", "gx", "gy", "gz")
#: optional groups (all keys or none), in output order
GROUPS: dict[str, tuple[str, ...]] = {
    "mag": ("mx", "my", "mz"),
    "gps": ("vn", "ve", "vd"),
    "temp": ("temp",),
    "speed": ("speed",),
    "euler": ("roll_true", "pitch_true", "yaw_true"),
    "quat": ("qw", "qx", "qy", "qz"),
}
KEYS = ("t",) + SENSOR_KEYS + tuple(k for g in GROUPS.values() for k in g)
KEY_ALIASES = {"time": "t", "roll": "roll_true", "pitch": "pitch_true", "yaw": "yaw_true"}
#: keys whose cells may be empty (NaN: no fix, no reading, reference unknown)
SPARSE_KEYS = frozenset(GROUPS["gps"] + GROUPS["speed"] + GROUPS["euler"] + GROUPS["quat"])

#: unit tables: factor to vimu's unit (s, g, deg/s, uT, m/s, deg)
UNITS: dict[str, dict[str, float]] = {
    "t": {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9},
    "accel": {"g": 1.0, "mg": 1e-3, "m/s2": 1.0 / G0, "m/s^2": 1.0 / G0},
    "gyro": {"deg/s": 1.0, "dps": 1.0, "rad/s": RAD, "mdps": 1e-3},
    "mag": {"uT": 1.0, "nT": 1e-3, "mT": 1e3, "G": 100.0, "mG": 0.1},
    "speed": {"m/s": 1.0, "km/h": 1.0 / 3.6, "mph": 0.44704, "kn": 1852.0 / 3600.0},
    "gps": {"m/s": 1.0, "km/h": 1.0 / 3.6, "mph": 0.44704, "kn": 1852.0 / 3600.0},
    "angles": {"deg": 1.0, "rad": RAD},
}
UNIT_ALIASES = {"time": "t", "acc": "accel", "gyr": "gyro", "euler": "angles", "truth": "angles"}

#: a body axis letter: (FRD axis, sign)
BODY_LETTERS = {"F": (0, 1), "B": (0, -1), "R": (1, 1), "L": (1, -1), "D": (2, 1), "U": (2, -1),
                "N": (0, 1), "S": (0, -1), "E": (1, 1), "W": (1, -1)}
#: a world axis letter: (NED axis, sign)
WORLD_LETTERS = {"N": (0, 1), "S": (0, -1), "E": (1, 1), "W": (1, -1), "D": (2, 1), "U": (2, -1)}
#: the named body conventions the docs list (any three letters work)
NAMED_AXES = ("FRD", "NED", "FLU", "NWU", "ENU", "RFU", "RDF")
DEFAULT_RATE_HZ = 100.0
DEFAULT_MAX_GAP_S = 0.1
LARGE_FILE_BYTES = 16 << 20
MAX_LISTED_GAPS = 10


# --- option values -------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Axes:
    """An axis mapping: ``v_frd = matrix @ v_in``; ``text`` as given."""
    matrix: np.ndarray
    text: str

    @property
    def det(self) -> int:
        return int(round(float(np.linalg.det(self.matrix))))

    def describe(self) -> str:
        parts = []
        for row, name in zip(self.matrix, "xyz"):
            k = int(np.flatnonzero(row)[0])
            parts.append(f"{name}={'-' if row[k] < 0 else ''}{'xyz'[k]}")
        return ",".join(parts)


def _letters_matrix(name: str, letters: dict[str, tuple[int, int]], what: str) -> np.ndarray:
    m = np.zeros((3, 3))
    for i, letter in enumerate(name):
        if letter not in letters:
            raise SpecError(f"{name!r}: {letter!r} is not a {what} direction "
                                             f"({'/'.join(letters)})")
        axis, sign = letters[letter]
        if m[axis].any():
            raise SpecError(f"{name!r}: two axes point along the same line ({letter!r})")
        m[axis, i] = sign
    return m


def axes(text: str) -> Axes:
    """``--axes``: ``x=-y,y=x,z=z`` (each FRD axis as a signed input axis) or three direction letters (FLU)."""
    spec = text.strip()
    if "=" not in spec:
        name = spec.upper()
        if len(name) != 3:
            raise SpecError(f"{text!r} is neither x=SIGNED_AXIS,y=...,z=... nor a convention of "
                                             f"three letters ({', '.join(NAMED_AXES)})")
        return Axes(_letters_matrix(name, BODY_LETTERS, "body"), name)
    m = np.zeros((3, 3))
    seen: set[str] = set()
    for part in spec.split(","):
        key, sep, value = (s.strip().lower() for s in part.partition("="))
        match = re.fullmatch(r"([+-]?)([xyz])", value)
        if not sep or key not in ("x", "y", "z") or match is None:
            raise SpecError(f"{part.strip()!r} in {text!r} is not AXIS=SIGNED_AXIS (e.g. x=-y)")
        if key in seen:
            raise SpecError(f"{text!r}: {key} is given twice")
        seen.add(key)
        src = "xyz".index(match.group(2))
        if m[:, src].any():
            raise SpecError(f"{text!r}: the input axis {match.group(2)} is used twice")
        m["xyz".index(key), src] = -1.0 if match.group(1) == "-" else 1.0
    if len(seen) != 3:
        missing = next(a for a in "xyz" if a not in seen)
        raise SpecError(f"{text!r}: no {missing}= (give x, y and z)")
    return Axes(m, spec)


def world(text: str) -> Axes:
    """``--world``: three world direction letters (NED, ENU, NWU ...): ``v_ned = matrix @ v_world``."""
    name = text.strip().upper()
    if len(name) != 3:
        raise SpecError(f"{text!r} is not a world frame of three letters (NED, ENU, NWU)")
    m = _letters_matrix(name, WORLD_LETTERS, "world")
    if round(float(np.linalg.det(m))) != 1:
        raise SpecError(f"{text!r} is a left-handed world frame")
    return Axes(m, name)


def columns(text: str) -> dict[str, str]:
    """``--columns KEY=NAME,...``: vimu key -> the input's column name (or number, from 1)."""
    out: dict[str, str] = {}
    for part in text.split(","):
        key, sep, value = part.partition("=")
        key = KEY_ALIASES.get(key.strip().lower(), key.strip().lower())
        if not sep or not value.strip():
            raise SpecError(f"{part.strip()!r} is not KEY=COLUMN (e.g. ax=acc_x)")
        if key not in KEYS:
            raise SpecError(f"no key {key!r} (keys: {', '.join(KEYS)})")
        if key in out:
            raise SpecError(f"{key} is mapped twice")
        out[key] = value.strip()
    return out


def units(text: str) -> dict[str, float]:
    """``--units KEY=UNIT,...``: quantity -> factor to vimu's unit."""
    out: dict[str, float] = {}
    for part in text.split(","):
        key, sep, value = (s.strip() for s in part.partition("="))
        key = UNIT_ALIASES.get(key.lower(), key.lower())
        if not sep or not value:
            raise SpecError(f"{part.strip()!r} is not QUANTITY=UNIT (e.g. accel=m/s2)")
        table = UNITS.get(key)
        if table is None:
            raise SpecError(f"no quantity {key!r} (quantities: {', '.join(UNITS)})")
        factor = next((f for u, f in table.items() if u.lower() == value.lower()), None)
        if factor is None:
            raise SpecError(f"{key}: unknown unit {value!r} (units: {'|'.join(table)})")
        out[key] = factor
    return out


def delimiter(text: str) -> str:
    value = {"tab": "\t", "\\t": "\t", "comma": ",", "semicolon": ";"}.get(text.lower(), text)
    if len(value) != 1:
        raise SpecError(f"{text!r} is not one character (or tab)")
    return value


class SpecError(TelemetryError):
    """An option's text that is no mapping, unit or frame (the command line shows it after the option's name)."""


@dataclass
class ImportOptions:
    """How an import reads and writes: ``units`` (quantity -> factor to vimu's unit), the body ``axes`` (and the
    magnetometer's, ``mag_axes``, when they differ), the output ``rate`` in Hz, the ``max_gap`` in s that is a gap,
    and the file to write (``out``; None: the report only)."""
    axes: Axes
    units: dict[str, float] = field(default_factory=dict)
    mag_axes: Axes | None = None
    rate: float = 100.0
    max_gap: float = 0.1
    out: Path | None = None


# --- reading -------------------------------------------------------------------------------------------------
@dataclass
class RawLog:
    """The mapped columns of the input, in its units and axes. ``t`` relative to the first row (input units),
    ``lines`` the file line of each row."""
    t: np.ndarray
    t_first: float
    lines: np.ndarray
    values: dict[str, np.ndarray]
    header: list[str]
    sources: dict[str, str] = field(default_factory=dict)  # key -> the input column it came from


class _Lines:
    """The file's lines for csv, blank and '#' lines skipped, counting the line number of the latest one."""

    def __init__(self, fh: IO[str]) -> None:
        self.fh = fh
        self.line = 0

    def __iter__(self) -> Iterator[str]:
        for line in self.fh:
            self.line += 1
            if line.strip() and not line.lstrip().startswith("#"):
                yield line


def _resolve(header: list[str] | None, mapping: dict[str, str], width: int) -> tuple[dict[str, int], bool]:
    """vimu key -> column index; and whether the quaternion was mapped by the user."""
    names = [h.strip().lower() for h in header] if header is not None else None
    found: dict[str, int] = {}
    for key in KEYS:
        wanted = mapping.get(key)
        if wanted is not None and re.fullmatch(r"\d+", wanted):
            col = int(wanted)
            if not 1 <= col <= width:
                raise TelemetryError(f"--columns {key}={wanted}: the file has columns 1 to {width}")
            found[key] = col - 1
            continue
        if names is None:
            if wanted is not None:
                raise TelemetryError(f"--columns {key}={wanted}: with --no-header, columns are numbers (from 1)")
            continue
        name = (wanted or key).strip().lower()
        hits = [i for i, n in enumerate(names) if n == name]
        if len(hits) > 1:
            raise TelemetryError(f"column {name!r} appears {len(hits)} times in the header")
        if hits:
            found[key] = hits[0]
        elif wanted is not None:
            raise TelemetryError(f"--columns {key}={wanted}: no column {wanted!r} in the header "
                           f"({', '.join(header or [])})")
    for key in ("t",) + SENSOR_KEYS:
        if key not in found:
            where = f"the header: {', '.join(header)}" if header is not None else "no header"
            raise TelemetryError(f"required column {key!r} missing ({where}); map it with --columns {key}=NAME")
    if (gap := incomplete_group(GROUPS.values(), found)) is not None:
        raise TelemetryError(f"column {gap[0]!r} missing: {', '.join(gap[1])} come together "
                             f"(map it with --columns {gap[0]}=NAME)")
    quat_mapped = any(k in mapping for k in GROUPS["quat"])
    if quat_mapped and any(k in mapping for k in GROUPS["euler"]):
        raise TelemetryError("--columns maps both Euler angles and a quaternion: give one reference")
    if "qw" in found and "roll_true" in found:
        drop = GROUPS["euler"] if quat_mapped else GROUPS["quat"]
        for k in drop:
            found.pop(k)
    return found, quat_mapped


def _detect_delimiter(line: str) -> str:
    counts = {d: line.count(d) for d in (",", ";", "\t")}
    best = max(counts, key=lambda d: counts[d])
    return best if counts[best] else ","


class _Progress:
    """Rows read, on stderr (tqdm), for a large file read at a terminal; else nothing."""

    STEP = 10_000

    def __init__(self, path: Path) -> None:
        self._bar: Any = None
        try:
            large = path.stat().st_size >= LARGE_FILE_BYTES
        except OSError:
            return
        if large and sys.stderr.isatty():
            try:
                from tqdm import tqdm
            except ImportError:
                return
            self._bar = tqdm(unit=" rows", desc="import", file=sys.stderr, leave=False)

    def __call__(self, rows: int) -> None:
        if self._bar is not None and rows % self.STEP == 0:
            self._bar.update(self.STEP)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


def read_log(path: Path, mapping: dict[str, str], delim: str | None = None, no_header: bool = False) -> RawLog:
    """The mapped columns of a CSV log. Raises TelemetryError naming the line on any problem."""
    try:
        fh = open_text(path)
    except OSError as exc:
        raise TelemetryError(f"{path}: cannot read: {exc.strerror or exc}") from None
    lines = _Lines(fh)
    try:
        with fh:
            it = iter(lines)
            first = next(it, None)
            if first is None:
                raise TelemetryError(f"{path}: empty file")
            d = delim or _detect_delimiter(first)

            def chain() -> Iterator[str]:
                yield first
                yield from it

            reader = csv.reader(chain(), delimiter=d)
            header: list[str] | None = None
            if not no_header:
                header = next(reader)
                width = len(header)
            else:
                width = len(next(csv.reader([first], delimiter=d)))
            index, _ = _resolve(header, mapping, width)
            keys = list(index)
            cols: dict[str, list[float]] = {k: [] for k in keys if k != "t"}
            t_list: list[float] = []
            line_list: list[int] = []
            t0: int | float | None = None
            prev = -math.inf
            need = max(index.values()) + 1
            progress = _Progress(path)
            for row in reader:
                line = lines.line
                if len(row) < need:
                    short = min((k for k in keys if index[k] >= len(row)), key=lambda k: index[k])
                    raise TelemetryError(
                        f"{path}: line {line}: {len(row)} cells, no column {_label(short, index, header)}")
                for k in keys:
                    cell = row[index[k]].strip()
                    if k == "t":
                        value = _time_cell(cell, line, path, index, header)
                        if t0 is None:
                            t0 = value
                        rel = float(value - t0)
                        if not rel > prev:
                            raise TelemetryError(f"{path}: line {line}: time {cell} does not increase (the previous "
                                           f"row's is {float(prev + t0):g})")
                        prev = rel
                        t_list.append(rel)
                        continue
                    sparse = k in SPARSE_KEYS
                    try:
                        cols[k].append(number(cell, empty_ok=sparse, nonfinite_ok=sparse))
                    except ValueError as exc:
                        raise TelemetryError(f"{path}: line {line}: column {_label(k, index, header)}: {exc}") from None
                line_list.append(line)
                progress(len(line_list))
            progress.close()
    except csv.Error as exc:
        raise TelemetryError(f"{path}: line {lines.line}: {exc}") from None
    except UnicodeDecodeError as exc:
        raise TelemetryError(f"{path}: not a text file ({exc.reason})") from None
    except GZIP_ERRORS as exc:
        raise TelemetryError(
            f"{path}: line {lines.line + 1}: corrupt gzip stream ({exc or type(exc).__name__})") from None
    if not t_list:
        raise TelemetryError(f"{path}: no data rows" + ("" if no_header else " after the header"))
    sources = {k: (header[i] if header is not None else f"#{i + 1}") for k, i in index.items()}
    return RawLog(np.array(t_list), float(t0 or 0.0), np.array(line_list), {k: np.array(v) for k, v in cols.items()},
                  header or [], sources)


def _label(key: str, index: dict[str, int], header: list[str] | None) -> str:
    col = index[key]
    if header is not None and header[col].strip().lower() != key:
        return f"{header[col].strip()!r} ({key})"
    return f"{key!r}" if header is not None else f"{col + 1} ({key})"


def _time_cell(cell: str, line: int, path: Path, index: dict[str, int], header: list[str] | None) -> int | float:
    """A time cell: an integer exactly (ns since 1970 keep their resolution relative to the first row), else a
    float."""
    try:
        return int(cell)
    except ValueError:
        pass
    try:
        return number(cell)
    except ValueError as exc:
        raise TelemetryError(f"{path}: line {line}: column {_label('t', index, header)}: {exc}") from None


# --- conversion ----------------------------------------------------------------------------------------------
@dataclass
class Channels:
    """The log's channels in vimu's units and axes, at the times ``t`` (s from its first row)."""
    t: np.ndarray
    accel: np.ndarray
    gyro: np.ndarray
    mag: np.ndarray | None
    gps: np.ndarray | None
    temp: np.ndarray | None
    speed: np.ndarray | None
    truth: np.ndarray | None


@dataclass
class Converted(Channels):
    """At the log's own times; where the reference came from (Euler columns or a quaternion)."""
    truth_source: str | None


def euler_from_rotation(r: np.ndarray) -> np.ndarray:
    """ZYX Euler angles (deg; roll, pitch, yaw) of body-to-NED rotation matrices (n, 3, 3)."""
    roll = np.arctan2(r[:, 2, 1], r[:, 2, 2])
    pitch = -np.arcsin(np.clip(r[:, 2, 0], -1.0, 1.0))
    yaw = np.arctan2(r[:, 1, 0], r[:, 0, 0])
    return np.degrees(np.column_stack((roll, pitch, yaw)))


def rotation_from_quat(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (n, 3, 3) of quaternions (n, 4) w, x, y, z (normalised here; v' = q v q*)."""
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        np.column_stack((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y))),
        np.column_stack((2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x))),
        np.column_stack((2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))),
    ], axis=1)


def convert(raw: RawLog, unit: dict[str, float], body: Axes, mag_axes: Axes, world_axes: Axes,
            gravity: bool) -> Converted:
    """Units to s, g, deg/s, uT, m/s, deg; body vectors into FRD; the quaternion into ZYX angles against NED."""
    v = raw.values

    def vec(keys: tuple[str, ...], factor: float, m: np.ndarray) -> np.ndarray:
        return (np.column_stack([v[k] for k in keys]) * factor) @ m.T

    accel = vec(SENSOR_KEYS[:3], unit.get("accel", 1.0), body.matrix) * (-1.0 if gravity else 1.0)
    gyro = vec(SENSOR_KEYS[3:], unit.get("gyro", 1.0), body.matrix)
    mag = vec(GROUPS["mag"], unit.get("mag", 1.0), mag_axes.matrix) if "mx" in v else None
    gps = vec(GROUPS["gps"], unit.get("gps", 1.0), world_axes.matrix) if "vn" in v else None
    temp = v["temp"] if "temp" in v else None
    speed = v["speed"] * unit.get("speed", 1.0) if "speed" in v else None
    truth: np.ndarray | None = None
    source: str | None = None
    if "roll_true" in v:
        truth = np.column_stack([v[k] for k in GROUPS["euler"]]) * unit.get("angles", 1.0)
        source = "euler"
    elif "qw" in v:
        q = np.column_stack([v[k] for k in GROUPS["quat"]])
        bad = ~np.all(np.isfinite(q), axis=1) | (np.linalg.norm(np.nan_to_num(q), axis=1) < 1e-9)
        r = rotation_from_quat(np.where(bad[:, None], [1.0, 0.0, 0.0, 0.0], q))
        r = world_axes.matrix @ r @ body.matrix.T
        truth = euler_from_rotation(r)
        truth[bad] = np.nan
        source = "quaternion"
    return Converted(raw.t * unit.get("t", 1.0), accel, gyro, mag, gps, temp, speed, truth, source)


# --- resampling ----------------------------------------------------------------------------------------------
@dataclass
class Resampled(Channels):
    """On the node's grid; GPS fixes that fell on one row (the later kept)."""
    merged_fixes: int


def _interp(grid: np.ndarray, t: np.ndarray, a: np.ndarray) -> np.ndarray:
    if a.ndim == 1:
        return np.interp(grid, t, a)
    return np.column_stack([np.interp(grid, t, a[:, k]) for k in range(a.shape[1])])


def _nearest(grid: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The index of the sample nearest each grid time, and its distance (s)."""
    hi = np.clip(np.searchsorted(t, grid), 0, len(t) - 1)
    lo = np.clip(hi - 1, 0, len(t) - 1)
    pick = np.where(np.abs(t[lo] - grid) <= np.abs(t[hi] - grid), lo, hi)
    return pick, np.abs(t[pick] - grid)


def resample(c: Converted, rate: float, max_gap: float) -> Resampled:
    """Onto ``k / rate`` from 0 to the last row: see the module's docstring."""
    n_out = int(math.floor(float(c.t[-1]) * rate + 1e-6)) + 1
    grid = np.arange(n_out) / rate
    pick, dist = _nearest(grid, c.t)
    far = dist > max_gap / 2
    truth = None
    if c.truth is not None:
        truth = c.truth[pick].copy()
        truth[far] = np.nan
    speed = None
    if c.speed is not None:
        ok = np.isfinite(c.speed)
        speed = np.full(n_out, np.nan)
        if ok.any():
            ts = c.t[ok]
            near, d = _nearest(grid, ts)
            speed = np.where(d <= max_gap / 2, np.interp(grid, ts, c.speed[ok]), np.nan)
    gps = None
    merged = 0
    if c.gps is not None:
        gps = np.full((n_out, 3), np.nan)
        rows = np.flatnonzero(np.all(np.isfinite(c.gps), axis=1))
        target = np.clip(np.rint(c.t[rows] * rate).astype(int), 0, n_out - 1)
        merged = int(len(target) - len(np.unique(target)))
        gps[target] = c.gps[rows]  # later rows overwrite earlier ones on the same target
    return Resampled(grid, _interp(grid, c.t, c.accel), _interp(grid, c.t, c.gyro),
                     None if c.mag is None else _interp(grid, c.t, c.mag), gps,
                     None if c.temp is None else _interp(grid, c.t, c.temp), speed, truth, merged)


def write(path: Path, r: Resampled) -> None:
    """vimu telemetry, figures rounded far below the sensors' resolution (a shorter file, the same replay)."""
    def rnd(a: np.ndarray | None, digits: int) -> np.ndarray | None:
        return None if a is None else np.round(a, digits)

    Telemetry.write(path, np.round(r.t, 9), rnd(r.accel, 7), rnd(r.gyro, 6), mag=rnd(r.mag, 5),
                    gps=rnd(r.gps, 5), temp=rnd(r.temp, 4), truth_deg=rnd(r.truth, 6), speed=rnd(r.speed, 5))


# --- the report ----------------------------------------------------------------------------------------------
CHANNEL_UNITS = {"a": "g", "g": "deg/s", "m": "uT", "v": "m/s", "temp": "degC", "speed": "m/s", "truth": "deg"}


def _range_advice(kind: str, peak: float) -> tuple[str | None, int | None]:
    """A warning and the range to set when ``peak`` is beyond the default range of the BMI160's ``kind``."""
    return range_advice(kind, peak, int(params.get(f"{kind}-range").default), "default")


def report(path: Path, raw: RawLog, c: Converted, opts: ImportOptions, r: Resampled | None) -> dict[str, Any]:
    """The figures of the import (JSON-ready)."""
    dt = np.diff(c.t)
    gap_idx = np.flatnonzero(dt > opts.max_gap)
    gaps = [{"t_s": round(float(c.t[i]), 6), "length_s": round(float(dt[i]), 6), "line": int(raw.lines[i + 1])}
            for i in gap_idx]
    channels: dict[str, dict[str, Any]] = {}

    def add(names: tuple[str, ...], a: np.ndarray | None, unit: str) -> None:
        if a is None:
            return
        a2 = a.reshape(len(a), -1)
        for k, name in enumerate(names):
            col = a2[:, k]
            col = col[np.isfinite(col)]
            channels[name] = {"min": round(float(col.min()), 6) if len(col) else None,
                              "max": round(float(col.max()), 6) if len(col) else None, "unit": unit}

    add(("ax", "ay", "az"), c.accel, "g")
    add(("gx", "gy", "gz"), c.gyro, "deg/s")
    add(GROUPS["mag"], c.mag, "uT")
    add(GROUPS["gps"], c.gps, "m/s")
    add(("temp",), c.temp, "degC")
    add(("speed",), c.speed, "m/s")
    add(GROUPS["euler"], c.truth, "deg")
    warnings: list[str] = []
    settings: dict[str, int] = {}
    for kind, a in (("accel", c.accel), ("gyro", c.gyro)):
        text, value = _range_advice(kind, float(np.max(np.abs(a))))
        if text is not None and value is not None:
            warnings.append(text)
            settings[f"{kind}-range"] = value
    norm = float(np.median(np.linalg.norm(c.accel, axis=1)))
    if not 0.7 <= norm <= 1.5:
        hint = (" (m/s2? --units accel=m/s2)" if 7.0 <= norm <= 15.0 else " (mg? --units accel=mg)"
                if 700 <= norm <= 1500 else "")
        warnings.append(f"the accelerometer's median norm is {norm:.4g} g, not about 1 g: a wrong unit?{hint}")
    start = c.t <= min(0.5, float(c.t[-1]))
    f = c.accel[start].mean(axis=0)
    roll = math.degrees(math.atan2(-f[1], -f[2]))
    pitch = math.degrees(math.atan2(f[0], math.hypot(f[1], f[2])))
    if f[2] > 0.7:
        warnings.append(f"az reads {f[2]:+.2f} g at the start (FRD at rest level: -1 g): upside down, or check "
                        f"--axes (a z-up logger is FLU or ENU) and --accel-sign")
    rate_in = 1.0 / float(np.median(dt)) if len(dt) else math.nan
    if r is not None and len(dt) and rate_in < opts.rate / 2:
        warnings.append(f"the input's {rate_in:.4g} Hz is upsampled to {opts.rate:g} Hz by interpolation")
    if r is not None and r.merged_fixes:
        warnings.append(f"{r.merged_fixes} GPS fixes fell on a row with a later fix and were dropped")
    out: dict[str, Any] = {
        "input": str(path), "rows": int(len(c.t)), "t_first_s": raw.t_first * opts.units.get("t", 1.0),
        "duration_s": round(float(c.t[-1]), 6),
        "median_dt_s": round(float(np.median(dt)), 9) if len(dt) else None,
        "rate_hz": round(rate_in, 4) if len(dt) else None,
        "p99_dt_s": round(float(np.percentile(dt, 99)), 9) if len(dt) else None,
        "max_dt_s": round(float(dt.max()), 9) if len(dt) else None,
        "gaps": {"threshold_s": opts.max_gap, "count": len(gaps),
                 "longest_s": max((g["length_s"] for g in gaps), default=0.0), "list": gaps},
        "columns": raw.sources, "axes": opts.axes.describe(), "axes_given": opts.axes.text,
        "mag_axes": (opts.mag_axes or opts.axes).describe() if c.mag is not None else None,
        "truth": c.truth_source, "channels": channels,
        "start_tilt_deg": {"roll": round(roll, 3), "pitch": round(pitch, 3)},
        "warnings": warnings, "suggested_settings": settings,
        "output": None if r is None or opts.out is None else str(opts.out),
        "out_rows": None if r is None else int(len(r.t)), "out_rate_hz": opts.rate,
    }
    return out


def format_report(rep: dict[str, Any]) -> str:
    lines = [f"vimu telemetry import: {rep['input']}" + (f" -> {rep['output']}" if rep["output"] else " (report only)")]
    if rep["rate_hz"] is not None:
        lines.append(f"  input    {rep['rows']:,} rows, {rep['duration_s']:.3f} s from t={rep['t_first_s']:.10g} s; "
                     f"{rep['rate_hz']:.4g} Hz (median interval {rep['median_dt_s'] * 1e3:.4g} ms, p99 "
                     f"{rep['p99_dt_s'] * 1e3:.4g} ms, max {rep['max_dt_s'] * 1e3:.4g} ms)")
    else:
        lines.append(f"  input    {rep['rows']} row")
    g = rep["gaps"]
    if g["count"]:
        where = ", ".join(f"{x['length_s']:.3g} s at t={x['t_s']:.3f} s (line {x['line']})"
                          for x in g["list"][:MAX_LISTED_GAPS])
        more = f" and {g['count'] - MAX_LISTED_GAPS} more" if g["count"] > MAX_LISTED_GAPS else ""
        lines.append(f"  gaps     {g['count']} longer than {g['threshold_s']:g} s, longest {g['longest_s']:.3g} s: "
                     f"{where}{more}")
    else:
        lines.append(f"  gaps     none longer than {g['threshold_s']:g} s")
    lines.append("  columns  " + ", ".join(k if v.strip().lower() == k else f"{k}={v}"
                                           for k, v in rep["columns"].items()))
    truth = {"euler": "; reference: the Euler angles (copied)",
             "quaternion": "; reference: the quaternion (turned into ZYX angles against NED)"}
    named = "" if "=" in rep["axes_given"] else f"{rep['axes_given']}: "
    lines.append(f"  axes     {named}FRD {rep['axes']}" + (f" (mag {rep['mag_axes']})" if rep["mag_axes"] and
                                                    rep["mag_axes"] != rep["axes"] else "")
                 + truth.get(rep["truth"] or "", ""))
    ch = rep["channels"]
    groups: dict[str, list[str]] = {}
    for name, v in ch.items():
        if v["min"] is None:
            continue
        groups.setdefault(v["unit"], []).append(f"{name} {v['min']:.4g}..{v['max']:.4g}")
    for unit, items in groups.items():
        lines.append(f"  range    {', '.join(items)} {unit}")
    tilt = rep["start_tilt_deg"]
    lines.append(f"  start    the accelerometer reads roll {tilt['roll']:.1f} deg, pitch {tilt['pitch']:.1f} deg "
                 f"(first 0.5 s)")
    if rep["out_rows"] is not None:
        lines.append(f"  output   {rep['out_rows']:,} rows at {rep['out_rate_hz']:g} Hz"
                     + (f" -> {rep['output']}" if rep["output"] else ""))
    lines += [f"  warning: {w}" for w in rep["warnings"]]
    return "\n".join(lines)
