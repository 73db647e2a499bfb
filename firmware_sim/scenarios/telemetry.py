"""Replay of recorded board readings from a CSV file (a recorded scenario: ``recorded = True``).

Format: a CSV file, plain or gzip-compressed (``.csv.gz``, recognised by its magic bytes whatever its name): a
header row, then one row per 10 ms sample; columns in any order, names matched without surrounding
blanks and case, unknown columns ignored.

========================  ========================================================================  ==========
column                    meaning                                                                   presence
========================  ========================================================================  ==========
``t``                     time, s, strictly increasing                                              required
``ax, ay, az``            specific force in body axes FRD, g (level at rest: 0, 0, -1)              required
``gx, gy, gz``            body rates FRD, deg/s                                                     required
``mx, my, mz``            magnetic field in body axes, uT                                           optional
``vn, ve, vd``            NED velocity of a GPS fix, m/s: filled on the rows where a fix arrives,   optional
                          empty on the others
``temp``                  sensor temperature, degC (25.0 when the column is absent)                 optional
``roll_true, pitch_true,  reference Euler angles ZYX, deg (an empty cell: unknown, NaN)             optional
yaw_true``
========================  ========================================================================  ==========

The optional columns come in groups: all three or none. Every cell but the GPS and truth ones must be a finite
number; a GPS row has all three cells or none. Errors are ``TelemetryError`` naming the file line (1-based, the
header is line 1) and the column.

Replay: the node's time ``t`` starts at 0, the file's at its first row: ``readings(t)`` is the row whose
``t_file - t_file[0]`` is the latest <= ``t + 1e-6`` (zero-order hold; the first row before it, the last after the
end). A GPS fix is delivered exactly once: on the first call that reaches its row; when the calls skip rows, the
latest fix among the skipped rows comes with the row reached. ``rewind()`` starts the delivery over.

A recording ends: ``end`` is its duration, and ``vimu run`` stops there. With ``loop=True`` it starts again from its
first row after its last (``t`` modulo the duration; the GPS fixes are delivered again each time round) and has no
end.
"""
from __future__ import annotations

import bisect
import csv
import gzip
import io
import math
import os
import zlib
from collections.abc import Iterable, Iterator, Sequence
from typing import IO, Any

import numpy as np

from vimu.firmware_sim.errors import TelemetryError
from vimu.firmware_sim.samples import Readings, Truth
from vimu.firmware_sim.scenarios.base import Scenario
from vimu.firmware_sim.units import DEG

__all__ = ["Telemetry", "write_telemetry", "open_text", "open_for_writing", "number", "REQUIRED", "GROUPS"]

REQUIRED = ("t", "ax", "ay", "az", "gx", "gy", "gz")
#: optional column groups (all or none), in the order the writer puts them
GROUPS = {
    "mag": ("mx", "my", "mz"),
    "gps": ("vn", "ve", "vd"),
    "temp": ("temp",),
    "truth": ("roll_true", "pitch_true", "yaw_true"),
    "speed": ("speed",),
}
DEFAULT_TEMP_C = 25.0
TIME_TOLERANCE_S = 1e-6
_NAN3 = np.full(3, np.nan)
GZIP_MAGIC = b"\x1f\x8b"
#: what a damaged or cut gzip stream raises while it is read
GZIP_ERRORS = (gzip.BadGzipFile, EOFError, zlib.error)


def incomplete_group(groups: Iterable[tuple[str, ...]], columns: Iterable[str]) -> tuple[str, tuple[str, ...]] | None:
    """The first column missing from a group that is only partly among ``columns`` (a group's columns come
    together), with its group; None when every group is whole or absent."""
    have = set(columns)
    for group in groups:
        if have.intersection(group) and not have.issuperset(group):
            return next(c for c in group if c not in have), group
    return None


class Telemetry(Scenario):
    """A telemetry file, loaded whole. Attributes: ``n`` rows; ``t_file`` (n,) the file's times, ``t_rel`` the
    same from 0; ``accel_g``, ``gyro_dps`` (n, 3); ``mag_ut`` (n, 3) or None; ``gps_vel`` (n, 3, NaN rows without a
    fix) or None, ``fix_rows`` and ``n_fixes``; ``temp_c`` (n,) (25.0 without the column); ``truth_deg`` (n, 3) or
    None; ``has_mag``, ``has_gps``, ``has_temp``, ``has_truth``; ``duration`` = last t - first t + 0.01 s."""

    name = "telemetry"
    duration: float
    recorded = True

    def __init__(self, path: str | os.PathLike[str], seed: int = 0, loop: bool = False) -> None:
        super().__init__(seed)
        self.path = os.fspath(path)
        self.loop = bool(loop)
        cols = _read(self.path)
        t = cols["t"]
        self.t_file = t
        self.t_rel = t - t[0]
        self._t_list = self.t_rel.tolist()
        self.n = len(t)
        self.duration = float(self.t_rel[-1]) + 0.01
        self.accel_g = np.column_stack([cols[c] for c in ("ax", "ay", "az")])
        self.gyro_dps = np.column_stack([cols[c] for c in ("gx", "gy", "gz")])
        self.has_mag = "mx" in cols
        self.has_gps = "vn" in cols
        self.has_truth = "roll_true" in cols
        self.has_temp = "temp" in cols
        self.mag_ut = np.column_stack([cols[c] for c in GROUPS["mag"]]) if self.has_mag else None
        self.temp_c = cols["temp"] if self.has_temp else np.full(self.n, DEFAULT_TEMP_C)
        self._temp_list = self.temp_c.tolist()
        self.gps_vel: np.ndarray | None = None
        if self.has_gps:
            self.gps_vel = np.column_stack([cols[c] for c in GROUPS["gps"]])
            self.fix_rows = np.flatnonzero(~np.isnan(self.gps_vel[:, 0]))
        else:
            self.fix_rows = np.zeros(0, dtype=int)
        self._fix_list = self.fix_rows.tolist()
        self.n_fixes = len(self._fix_list)
        self.truth_deg = (np.column_stack([cols[c] for c in GROUPS["truth"]]) if self.has_truth else None)
        self._euler = None if self.truth_deg is None else self.truth_deg * DEG
        self.has_speed = "speed" in cols
        #: wheel speed, m/s (NaN on rows without a reading), or None without the column
        self.speed_ms: np.ndarray | None = cols["speed"] if self.has_speed else None
        self._delivered = -1  # the last row whose fix (if any) has been delivered

    # --- replay ---------------------------------------------------------------------------------------------
    @property
    def end(self) -> float | None:
        return None if self.loop else self.duration

    def joins(self, until: float) -> list[float]:
        if not self.loop:
            return []
        return [k * self.duration for k in range(1, int(until / self.duration) + 1)]

    def row_at(self, t: float) -> int:
        """The index of the row replayed at node time ``t``."""
        if self.loop and t >= self.duration - TIME_TOLERANCE_S:
            t = t % self.duration
            if self.duration - t < TIME_TOLERANCE_S:
                t = 0.0
        return max(0, bisect.bisect_right(self._t_list, t + TIME_TOLERANCE_S) - 1)

    def drop_gps(self) -> None:
        """Replay as if the board had no GPS (``--no-gps``): the file's fixes are not delivered."""
        self.gps_vel, self.has_gps = None, False
        self.fix_rows = np.zeros(0, dtype=int)
        self._fix_list, self.n_fixes = [], 0

    def rewind(self) -> None:
        """Deliver the GPS fixes again from the start."""
        self._delivered = -1

    def readings(self, t: float) -> Readings:
        i = self.row_at(t)
        gps = None
        if self.gps_vel is not None:
            if i < self._delivered:  # time went back: start the delivery over from this row
                self._delivered = i - 1
            if i > self._delivered:
                k = bisect.bisect_right(self._fix_list, i) - 1
                if k >= 0 and self._fix_list[k] > self._delivered:
                    gps = self.gps_vel[self._fix_list[k]].copy()
                self._delivered = i
        mag = None if self.mag_ut is None else self.mag_ut[i].copy()
        r = Readings(self.accel_g[i].copy(), self.gyro_dps[i].copy(), self._temp_list[i], mag, gps, False)
        if self.speed_ms is not None and math.isfinite(float(self.speed_ms[i])):
            r.speed_ms = float(self.speed_ms[i])
        return r

    def sample(self, t: float) -> Truth:
        """The recorded reference: Euler angles from the truth columns (NaN without them); the body rates,
        specific force, velocity and ambient temperature are not recorded as truth: NaN."""
        i = self.row_at(t)
        euler = _NAN3 if self._euler is None else self._euler[i].copy()
        return Truth(t, euler, _NAN3, _NAN3, _NAN3, math.nan)

    # --- writing --------------------------------------------------------------------------------------------
    @staticmethod
    def write(path: str | os.PathLike[str], t: Sequence[float] | np.ndarray, accel_g: Any, gyro_dps: Any,
              mag: Any = None, gps: Any = None, temp: Any = None, truth_deg: Any = None, speed: Any = None) -> None:
        """Write a telemetry file in the format above. ``t`` (N,); ``accel_g``, ``gyro_dps``, ``mag``,
        ``truth_deg`` (N, 3); ``temp`` (N,); ``gps`` (N, 3) with NaN rows where no fix arrives, or a length-N
        sequence of None / 3-vectors. Floats are written in their shortest round-trip form (exact replay)."""
        tt = np.asarray(t, dtype=float).reshape(-1)
        n = len(tt)
        columns: list[tuple[tuple[str, ...], np.ndarray]] = [(("t",), tt.reshape(n, 1)),
                                                               (("ax", "ay", "az"), _nx3(accel_g, n, "accel_g")),
                                                               (("gx", "gy", "gz"), _nx3(gyro_dps, n, "gyro_dps"))]
        if mag is not None:
            columns.append((GROUPS["mag"], _nx3(mag, n, "mag")))
        if gps is not None:
            columns.append((GROUPS["gps"], _gps_rows(gps, n)))
        if temp is not None:
            columns.append((GROUPS["temp"], np.asarray(temp, dtype=float).reshape(n, 1)))
        if truth_deg is not None:
            columns.append((GROUPS["truth"], _nx3(truth_deg, n, "truth_deg")))
        if speed is not None:
            columns.append((GROUPS["speed"], np.asarray(speed, dtype=float).reshape(n, 1)))
        header = [name for names, _ in columns for name in names]
        data = np.hstack([block for _, block in columns]).tolist()
        with open_for_writing(path) as fh:
            w = csv.writer(fh, lineterminator="\n")
            w.writerow(header)
            w.writerows([["" if v != v else repr(v) for v in row] for row in data])


def write_telemetry(path: str | os.PathLike[str], t: Sequence[float] | np.ndarray, accel_g: Any, gyro_dps: Any,
                    mag: Any = None, gps: Any = None, temp: Any = None, truth_deg: Any = None, speed: Any = None
                    ) -> None:
    """``Telemetry.write``."""
    Telemetry.write(path, t, accel_g, gyro_dps, mag=mag, gps=gps, temp=temp, truth_deg=truth_deg, speed=speed)


def _nx3(values: Any, n: int, what: str) -> np.ndarray:
    a = np.asarray(values, dtype=float)
    if a.shape != (n, 3):
        raise ValueError(f"{what} must be ({n}, 3), not {a.shape}")
    return a


def _gps_rows(gps: Any, n: int) -> np.ndarray:
    if isinstance(gps, np.ndarray):
        return _nx3(gps, n, "gps")
    rows = list(gps)
    if len(rows) != n:
        raise ValueError(f"gps must have {n} rows, not {len(rows)}")
    return np.array([_NAN3 if r is None else np.asarray(r, dtype=float).reshape(3) for r in rows])


def number(cell: str, empty_ok: bool = False, nonfinite_ok: bool = False) -> float:
    """A CSV cell as a number: NaN for an empty cell where that is allowed; raises ValueError saying what is
    wrong ("empty cell", "'x' is not a number", "'inf' is not a finite number")."""
    if not cell and empty_ok:
        return math.nan
    try:
        v = float(cell)
    except ValueError:
        raise ValueError("empty cell" if not cell else f"{cell!r} is not a number") from None
    if not nonfinite_ok and not math.isfinite(v):
        raise ValueError(f"{cell!r} is not a finite number")
    return v


def open_text(path: str | os.PathLike[str]) -> IO[str]:
    """A CSV file opened for reading as text (UTF-8, a BOM skipped), decompressed on the fly when it starts with
    gzip's magic bytes. Raises ``OSError`` when it cannot be opened; a damaged gzip stream raises one of
    ``GZIP_ERRORS`` while it is read."""
    with open(path, "rb") as probe:
        magic = probe.read(2)
    if magic == GZIP_MAGIC:
        return io.TextIOWrapper(gzip.open(path, "rb"), encoding="utf-8-sig", newline="")
    return open(path, newline="", encoding="utf-8-sig")


def open_for_writing(path: str | os.PathLike[str]) -> IO[str]:
    """A text file for CSV output: gzip-compressed when its name ends in ``.gz``."""
    if os.fspath(path).lower().endswith(".gz"):
        return io.TextIOWrapper(gzip.open(path, "wb"), encoding="utf-8", newline="")
    return open(path, "w", newline="", encoding="utf-8")


def _read(path: str) -> dict[str, np.ndarray]:
    """The known columns of a telemetry file as float arrays (NaN for the empty GPS and truth cells)."""
    try:
        fh = open_text(path)
    except OSError as exc:
        raise TelemetryError(f"{path}: cannot read telemetry: {exc.strerror or exc}") from exc
    with fh:
        reader = csv.reader(fh)
        try:
            header = next(_nonblank(reader), None)
            if header is None:
                raise TelemetryError(f"{path}: empty file (no header row)")
            names = [h.strip().lower() for h in header]
            index: dict[str, int] = {}
            known = set(REQUIRED).union(*GROUPS.values())
            for pos, name in enumerate(names):
                if name in index and name in known:
                    raise TelemetryError(f"{path}: line {reader.line_num}: column {name!r} appears twice")
                index.setdefault(name, pos)
            for name in REQUIRED:
                if name not in index:
                    raise TelemetryError(f"{path}: line {reader.line_num}: required column {name!r} missing "
                                         f"(header: {', '.join(names)})")
            if (gap := incomplete_group(GROUPS.values(), index)) is not None:
                raise TelemetryError(f"{path}: line {reader.line_num}: column {gap[0]!r} missing "
                                     f"(the {'/'.join(gap[1])} columns come together)")
            wanted = list(REQUIRED) + [c for group in GROUPS.values() for c in group if c in index]
            gps_cols = [c for c in GROUPS["gps"] if c in index]
            truth_cols = set(GROUPS["truth"])
            optional_cells = truth_cols | set(gps_cols) | set(GROUPS["speed"])
            width = len(names)
            values: dict[str, list[float]] = {c: [] for c in wanted}
            prev_t = -math.inf
            for row in _nonblank(reader):
                line = reader.line_num
                if len(row) != width:
                    short = next((names[k] for k in range(len(row), width)), None)
                    detail = f", column {short!r} missing" if short is not None else ""
                    raise TelemetryError(f"{path}: line {line}: {len(row)} cells, the header has {width}{detail}")
                for c in wanted:
                    cell = row[index[c]].strip()
                    try:
                        v = number(cell, empty_ok=c in optional_cells, nonfinite_ok=c in truth_cols)
                    except ValueError as exc:
                        raise TelemetryError(f"{path}: line {line}: column {c!r}: {exc}") from None
                    if c == "speed" and v < 0.0:
                        raise TelemetryError(f"{path}: line {line}: column 'speed': {cell!r} is negative (m/s)")
                    values[c].append(v)
                if gps_cols:
                    filled = [not math.isnan(values[c][-1]) for c in gps_cols]
                    if any(filled) and not all(filled):
                        empty = gps_cols[filled.index(False)]
                        raise TelemetryError(f"{path}: line {line}: column {empty!r} empty on a GPS fix row "
                                             f"(vn, ve, vd are all filled or all empty)")
                t = values["t"][-1]
                if not t > prev_t:
                    raise TelemetryError(f"{path}: line {line}: column 't': {t!r} does not increase "
                                         f"(previous row {prev_t!r})")
                prev_t = t
        except csv.Error as exc:
            raise TelemetryError(f"{path}: line {reader.line_num}: {exc}") from None
        except UnicodeDecodeError as exc:
            raise TelemetryError(f"{path}: not a text file ({exc.reason})") from None
        except GZIP_ERRORS as exc:
            raise TelemetryError(f"{path}: line {reader.line_num + 1}: corrupt gzip stream "
                                 f"({_gzip_problem(exc)})") from None
    if not values["t"]:
        raise TelemetryError(f"{path}: no data rows after the header")
    return {c: np.array(v, dtype=float) for c, v in values.items()}


def _gzip_problem(exc: BaseException) -> str:
    """A gzip read error in a few words."""
    if isinstance(exc, EOFError):
        return "the file ends before the end of the compressed stream: cut short?"
    return str(exc) or type(exc).__name__


def _nonblank(reader: Iterable[list[str]]) -> Iterator[list[str]]:
    """The rows that are not empty lines (csv yields [] for those)."""
    for row in reader:
        if row:
            yield row
