"""Calibration of the board's sensors from recorded readings (thesis 3.7-3.8).

Temperature compensation (eqs. 3.14-3.15): at rest, every BMI160 axis reads its expected value plus an offset that
drifts with the die temperature. The firmware subtracts ``Comp(T) = A T^3 + B T^2 + C T + D`` (T in degC, accel in
g, gyro in deg/s), one cubic per quantity, axis and range. :func:`fit_temperature` fits that cubic by least squares
to ``reading - expected`` (expected: [0, 0, -1] g for a level board, [0, 0, 0] deg/s), per axis. The cubic in raw
degC is ill-conditioned (columns T^3 .. 1 over 0..80 degC span 6 orders of magnitude), so the fit runs in the
scaled variable ``u = (T - mid) / half_span`` (``numpy.polynomial.Polynomial.fit``) and is converted back to the
A, B, C, D of raw degC afterwards; the curve is what matters, the individual coefficients trade off against each
other. The coefficients travel as float32 in the TempComp command (0x0E5, command 0x20).

Magnetometer (3.8): rotated in all directions, the readings lie on a sphere of radius |B_earth| centred on the
hard-iron offset ``h`` (the thesis saw about [-60, -40, -60] uT), which the firmware subtracts through the
parameters mag-offset-x/y/z. :func:`fit_sphere` fits centre and radius (linear least squares, refined
geometrically); :func:`fit_ellipsoid` fits a general quadric and returns the centre, the symmetric matrix ``W``
that maps the ellipsoid onto a sphere (``W (m - c)`` has constant norm; soft iron), and the radius. There is no
configuration parameter for ``W``: it is reported, not uploaded.

Data come from the emulated board in virtual time (:func:`record_board`, :func:`record_node`) or from a telemetry
CSV (:func:`load_recording_csv`, through the telemetry scenario's reader); all fits take plain numpy arrays.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from vimu.firmware_sim.errors import TelemetryError
from vimu.firmware_sim.params import TC_AXES, TC_COEFS, TC_QUANTITIES, TC_RANGES

#: what a level board at rest reads when nothing drifts: specific force FRD [0, 0, -1] g, no rotation
EXPECTED_AT_REST = {"accel": np.array([0.0, 0.0, -1.0]), "gyro": np.zeros(3)}
UNITS = {"accel": "g", "gyro": "deg/s"}
MAG_OFFSET_NAMES = ("mag-offset-x", "mag-offset-y", "mag-offset-z")
#: the resolution of the mag-offset parameters, uT
MAG_OFFSET_STEP_UT = 0.001

Upload = tuple[str, int, str, str, float]  # (quantity, range value, axis, coef, float32 value): ConfigClient.tc_set


def f32(value: float) -> float:
    """The nearest float32, as a coefficient travels in the TcValue signal."""
    return float(np.float32(value))


def _powers(temp_c: np.ndarray) -> np.ndarray:
    t = np.asarray(temp_c, dtype=float)
    return np.stack((t ** 3, t ** 2, t, np.ones_like(t)), axis=-1)


def comp_curve(coefficients: np.ndarray, temp_c: np.ndarray | float) -> np.ndarray:
    """Comp(T) of eq. 3.15 for (3, 4) coefficients [A, B, C, D] per axis: shape (3,) for a scalar T, else (N, 3)."""
    return _powers(np.asarray(temp_c, dtype=float)) @ np.asarray(coefficients, dtype=float).T


# --- temperature compensation --------------------------------------------------------------------------------
@dataclass(frozen=True)
class TempCompFit:
    """Comp(T) per axis for one quantity; ``coefficients[axis] = [A, B, C, D]`` of raw T in degC."""

    coefficients: np.ndarray  # (3, 4)
    #: RMS and largest absolute residual of the fit per axis, in the quantity's unit (over the samples kept)
    residual_rms: np.ndarray  # (3,)
    residual_max: np.ndarray  # (3,)
    expected: np.ndarray  # (3,)
    temp_min: float
    temp_max: float
    n: int
    #: samples kept per axis after the outlier rejection
    n_used: np.ndarray  # (3,) int
    degree: int = 3
    quantity: str | None = None
    range_value: int | None = None

    def comp(self, temp_c: np.ndarray | float) -> np.ndarray:
        """The fitted Comp(T): (3,) for a scalar T, else (N, 3)."""
        return comp_curve(self.coefficients, temp_c)

    def float32_coefficients(self) -> np.ndarray:
        return self.coefficients.astype(np.float32).astype(float)

    def float32_error(self, points: int = 201) -> np.ndarray:
        """Largest |Comp_float32(T) - Comp(T)| per axis over the fitted temperature span: what the float32
        rounding of the coefficients costs."""
        t = np.linspace(self.temp_min, self.temp_max, points)
        return np.max(np.abs(comp_curve(self.float32_coefficients(), t) - self.comp(t)), axis=0)

    def uploads(self, quantity: str | None = None, range_value: int | None = None) -> list[Upload]:
        """The 12 TempComp writes ``(quantity, range value, axis, coef, float32 value)``, in the argument order of
        ``ConfigClient.tc_set``."""
        q = quantity if quantity is not None else self.quantity
        r = range_value if range_value is not None else self.range_value
        if q not in TC_QUANTITIES:
            raise ValueError(f"tempcomp quantity {q!r} is not one of {TC_QUANTITIES}")
        if r not in TC_RANGES[q]:
            raise ValueError(f"{q} has no range {r!r}; ranges: {TC_RANGES[q]}")
        return [(q, int(r), axis, coef, f32(self.coefficients[a, c]))
                for a, axis in enumerate(TC_AXES) for c, coef in enumerate(TC_COEFS)]

    def to_dict(self) -> dict[str, Any]:
        return {
            "quantity": self.quantity, "range": self.range_value, "unit": UNITS.get(self.quantity or "", ""),
            "degree": self.degree, "n": self.n, "n_used": [int(v) for v in self.n_used],
            "temp_min_c": self.temp_min, "temp_max_c": self.temp_max,
            "expected": self.expected.tolist(),
            "coefficients": {axis: dict(zip(TC_COEFS, (f32(v) for v in self.coefficients[a])))
                             for a, axis in enumerate(TC_AXES)},
            "residual_rms": dict(zip(TC_AXES, self.residual_rms.tolist())),
            "residual_max": dict(zip(TC_AXES, self.residual_max.tolist())),
            "float32_error_max": dict(zip(TC_AXES, self.float32_error().tolist())),
        }


def fit_temperature(temp_c: np.ndarray, values: np.ndarray, expected: np.ndarray | None = None, *,
                    quantity: str | None = None, range_value: int | None = None, degree: int = 3,
                    reject_sigma: float | None = 5.0, max_iter: int = 5) -> TempCompFit:
    """Least-squares Comp(T) per axis of ``values - expected`` against ``temp_c``.

    ``temp_c`` (N,) degC, ``values`` (N, 3) readings of a board at rest, ``expected`` (3,) what it should read
    (default: ``EXPECTED_AT_REST[quantity]``). Rows with a non-finite number are dropped. ``degree`` 0..3 (a lower
    degree for a narrow temperature span; the missing high coefficients are 0). ``reject_sigma``: refit without the
    samples whose residual exceeds that many RMS (a knock during the sweep), at most ``max_iter`` times; None keeps
    every sample. Raises ValueError on shapes that do not fit or too few distinct temperatures.
    """
    t = np.asarray(temp_c, dtype=float).reshape(-1)
    v = np.asarray(values, dtype=float)
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] != t.shape[0]:
        raise ValueError(f"values must be (N, 3) with N = len(temp_c) = {t.shape[0]}, got {v.shape}")
    if expected is None:
        if quantity not in EXPECTED_AT_REST:
            raise ValueError("give expected, or quantity 'accel' or 'gyro'")
        expected = EXPECTED_AT_REST[quantity]
    e = np.asarray(expected, dtype=float).reshape(-1)
    if e.shape != (3,):
        raise ValueError(f"expected must have 3 values, got {e.shape}")
    if not 0 <= degree <= 3:
        raise ValueError(f"degree {degree}: Comp(T) of eq. 3.15 is a polynomial of degree 0..3")
    ok = np.isfinite(t) & np.all(np.isfinite(v), axis=1)
    t, y = t[ok], v[ok] - e
    distinct = np.unique(t).size
    if distinct < degree + 1:
        raise ValueError(f"{distinct} distinct temperatures cannot determine a degree-{degree} polynomial")
    coefs = np.zeros((3, 4))
    rms, worst = np.zeros(3), np.zeros(3)
    used = np.zeros(3, dtype=int)
    for axis in range(3):
        keep = np.ones(t.shape[0], dtype=bool)
        for _ in range(max(1, max_iter)):
            poly = np.polynomial.Polynomial.fit(t[keep], y[keep, axis], degree)
            r = y[:, axis] - poly(t)
            s = float(np.sqrt(np.mean(r[keep] ** 2)))
            if reject_sigma is None or s == 0.0:
                break
            new_keep = np.abs(r) <= reject_sigma * s
            if np.unique(t[new_keep]).size < degree + 1 or np.array_equal(new_keep, keep):
                break
            keep = new_keep
        ascending = poly.convert().coef  # in raw degC, T^0 first
        padded = np.zeros(4)
        padded[:ascending.size] = ascending
        coefs[axis] = padded[::-1]
        r = y[keep, axis] - comp_curve(coefs[axis:axis + 1], t[keep])[:, 0]
        rms[axis] = float(np.sqrt(np.mean(r ** 2)))
        worst[axis] = float(np.max(np.abs(r)))
        used[axis] = int(keep.sum())
    return TempCompFit(coefs, rms, worst, e, float(t.min()), float(t.max()), int(t.size), used, degree, quantity,
                       range_value)


# --- magnetometer ----------------------------------------------------------------------------------------------
def _clean_mag(m: np.ndarray, minimum: int) -> np.ndarray:
    a = np.asarray(m, dtype=float)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"magnetometer readings must be (N, 3), got {a.shape}")
    a = a[np.all(np.isfinite(a), axis=1)]
    if a.shape[0] < minimum:
        raise ValueError(f"{a.shape[0]} magnetometer readings: at least {minimum} are needed")
    return a


def coverage(directions: np.ndarray) -> float:
    """How evenly unit vectors cover the sphere: 3 x the smallest eigenvalue of their scatter matrix; 1 for an
    even cover, near 0 when the board was turned about one axis only (a circle, not a sphere)."""
    u = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    return float(3.0 * np.linalg.eigvalsh(u.T @ u / u.shape[0])[0])


@dataclass(frozen=True)
class SphereFit:
    """``center, radius = fit_sphere(m)``; the residuals ``|m - center| - radius`` in uT."""

    center: np.ndarray
    radius: float
    residual_rms: float
    residual_max: float
    n: int
    coverage: float

    def __iter__(self) -> Iterator[Any]:
        return iter((self.center, self.radius))

    def offsets(self) -> list[tuple[str, float]]:
        """The hard-iron parameters to write: (name, value rounded to the 0.001 uT resolution)."""
        return mag_offsets(self.center)

    def to_dict(self) -> dict[str, Any]:
        return {"center": self.center.tolist(), "radius": self.radius, "residual_rms": self.residual_rms,
                "residual_max": self.residual_max, "n": self.n, "coverage": self.coverage}


def mag_offsets(center: np.ndarray) -> list[tuple[str, float]]:
    return [(name, round(round(float(v) / MAG_OFFSET_STEP_UT) * MAG_OFFSET_STEP_UT, 3))
            for name, v in zip(MAG_OFFSET_NAMES, center)]


def fit_sphere(m: np.ndarray, refine: int = 10) -> SphereFit:
    """Centre (hard iron) and radius of the sphere through the readings ``m`` (N, 3), uT.

    Linear least squares on ``|m|^2 = 2 c.m + (r^2 - |c|^2)`` (on data centred at their mean, for conditioning),
    then ``refine`` Gauss-Newton steps on the geometric residuals ``|m - c| - r`` (removes the small bias of the
    algebraic fit when the data cover only part of the sphere).
    """
    a = _clean_mag(m, 4)
    mean = a.mean(axis=0)
    x = a - mean
    design = np.column_stack((2.0 * x, np.ones(x.shape[0])))
    sol, *_ = np.linalg.lstsq(design, np.sum(x * x, axis=1), rcond=None)
    c = sol[:3]
    r2 = sol[3] + c @ c
    if not r2 > 0:
        raise ValueError("the readings do not determine a sphere")
    r = math.sqrt(r2)
    for _ in range(refine):
        d = x - c
        dist = np.linalg.norm(d, axis=1)
        if np.any(dist == 0):
            break
        res = dist - r
        jac = np.column_stack((-d / dist[:, None], -np.ones(x.shape[0])))
        step, *_ = np.linalg.lstsq(jac, -res, rcond=None)
        c, r = c + step[:3], r + step[3]
        if np.linalg.norm(step) < 1e-10 * max(1.0, r):
            break
    res = np.linalg.norm(x - c, axis=1) - r
    return SphereFit(c + mean, float(r), float(np.sqrt(np.mean(res ** 2))), float(np.max(np.abs(res))),
                     int(a.shape[0]), coverage(x - c))


@dataclass(frozen=True)
class EllipsoidFit:
    """``center, soft_iron, radius = fit_ellipsoid(m)``: ``soft_iron @ (m - center)`` lies on the sphere of
    ``radius``; ``soft_iron`` is symmetric positive definite. Residuals ``|soft_iron (m - c)| - radius`` in uT."""

    center: np.ndarray
    soft_iron: np.ndarray  # (3, 3)
    radius: float
    #: the ellipsoid's semi-axes (uT), largest first, and their directions (columns)
    semi_axes: np.ndarray
    axes: np.ndarray
    residual_rms: float
    residual_max: float
    n: int
    coverage: float

    def __iter__(self) -> Iterator[Any]:
        return iter((self.center, self.soft_iron, self.radius))

    def correct(self, m: np.ndarray) -> np.ndarray:
        """Readings (N, 3) with hard and soft iron removed."""
        return (np.asarray(m, dtype=float) - self.center) @ self.soft_iron.T

    def offsets(self) -> list[tuple[str, float]]:
        return mag_offsets(self.center)

    def to_dict(self) -> dict[str, Any]:
        return {"center": self.center.tolist(), "soft_iron": self.soft_iron.tolist(), "radius": self.radius,
                "semi_axes": self.semi_axes.tolist(), "residual_rms": self.residual_rms,
                "residual_max": self.residual_max, "n": self.n, "coverage": self.coverage}


def fit_ellipsoid(m: np.ndarray, field_ut: float | None = None) -> EllipsoidFit:
    """General quadric fit ``x^T M x + 2 b^T x = 1`` to the readings ``m`` (N, 3), uT (centred and scaled first:
    the origin then lies inside the cloud, so the normalisation of the constant term is safe).

    The soft-iron matrix ``W`` is the symmetric square root of the ellipsoid's shape matrix, scaled so that
    ``W (m - c)`` has norm ``radius``: ``radius = field_ut`` when the local field strength is given (then ``W`` is
    the inverse of a symmetric soft-iron distortion), else the geometric mean of the semi-axes (``det W = 1``).
    Raises ValueError when the quadric is not an ellipsoid (too little of the sphere covered).
    """
    a = _clean_mag(m, 9)
    mean = a.mean(axis=0)
    scale = float(np.sqrt(np.mean(np.sum((a - mean) ** 2, axis=1))))
    if not scale > 0:
        raise ValueError("the readings do not determine an ellipsoid")
    x, y, z = ((a - mean) / scale).T
    design = np.column_stack((x * x, y * y, z * z, 2 * x * y, 2 * x * z, 2 * y * z, 2 * x, 2 * y, 2 * z))
    v, *_ = np.linalg.lstsq(design, np.ones(x.size), rcond=None)
    quad = np.array([[v[0], v[3], v[4]], [v[3], v[1], v[5]], [v[4], v[5], v[2]]])
    lin = v[6:9]
    try:
        c = -np.linalg.solve(quad, lin)
    except np.linalg.LinAlgError as exc:
        raise ValueError("the readings do not determine an ellipsoid") from exc
    k = 1.0 + c @ quad @ c
    shape = quad / k  # (x - c)^T shape (x - c) = 1, in scaled units
    eig, vec = np.linalg.eigh(shape)
    if not np.all(eig > 0):
        raise ValueError("the fitted quadric is not an ellipsoid: rotate the board in all directions")
    semi = scale / np.sqrt(eig)  # uT
    radius = float(field_ut) if field_ut is not None else float(np.prod(semi) ** (1.0 / 3.0))
    soft = radius * (vec @ np.diag(1.0 / semi) @ vec.T)
    soft = 0.5 * (soft + soft.T)
    center = mean + scale * c
    corrected = (a - center) @ soft.T
    res = np.linalg.norm(corrected, axis=1) - radius
    order = np.argsort(semi)[::-1]
    return EllipsoidFit(center, soft, radius, semi[order], vec[:, order], float(np.sqrt(np.mean(res ** 2))),
                        float(np.max(np.abs(res))), int(a.shape[0]), coverage(corrected))


# --- recordings ------------------------------------------------------------------------------------------------
@dataclass
class Recording:
    """Readings in physical units before any compensation, one row per sample."""

    t: np.ndarray  # (N,) s
    accel_g: np.ndarray  # (N, 3)
    gyro_dps: np.ndarray  # (N, 3)
    temp_c: np.ndarray  # (N,)
    mag_ut: np.ndarray | None = None  # (N, 3)
    source: str = ""
    meta: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.t.shape[0])


def load_recording_csv(path: str | Path, need: tuple[str, ...] = ("temp",)) -> Recording:
    """A telemetry CSV, read by ``vimu.firmware_sim.scenarios.telemetry.Telemetry`` (its format: t, ax, ay, az, gx,
    gy, gz, and the optional groups temp, mx/my/mz, ...). ``need`` names the optional columns the calibration
    requires ("temp" for eq. 3.15, "mag" for the hard iron). Raises TelemetryError (a ValueError), one line."""
    from vimu.firmware_sim.scenarios.telemetry import Telemetry

    tel = Telemetry(path)
    if "temp" in need and not tel.has_temp:
        raise TelemetryError(f"{path}: no temp column: the temperature compensation needs the sensor temperature")
    if "mag" in need and tel.mag_ut is None:
        raise TelemetryError(f"{path}: no mx, my, mz columns: the hard-iron fit needs the magnetometer")
    return Recording(tel.t_file.copy(), tel.accel_g.copy(), tel.gyro_dps.copy(), np.asarray(tel.temp_c, float),
                     None if tel.mag_ut is None else tel.mag_ut.copy(), source=str(path),
                     meta={"path": "telemetry", "rows": tel.n})


# --- generating the data on the emulated board -----------------------------------------------------------------
Progress = Callable[[int], None]


def scenario_duration(scenario: Any, duration_s: float | None = None) -> float:
    """``duration_s``, else the scenario's own duration; ValueError for an endless scenario without one."""
    d = duration_s if duration_s is not None else getattr(scenario, "duration", None)
    if d is None or not d > 0:
        raise ValueError(f"scenario {getattr(scenario, 'name', '?')} is endless: give a duration")
    return float(d)


def record_board(scenario: Any, board: Any, duration_s: float | None = None, every: int = 10,
                 rate_hz: float = 100.0, accel_range: int | None = None, gyro_range: int | None = None,
                 progress: Progress | None = None) -> Recording:
    """Sample ``board.read(scenario.sample(t))`` (a ``SensorBoard``) every ``every``-th tick of the ``rate_hz``
    grid over the scenario's duration: the chips' registers in physical units, before the firmware's
    compensation, whatever a configuration holds. Fast (the filter and CAN tasks do not run).

    The BMI160 low-pass then runs at 1/``every`` of its design rate: harmless for the slow calibration
    scenarios (a board at rest in a temperature ramp; the magnetometer has no low-pass), not for fast motion.
    ``accel_range``/``gyro_range`` configure the BMI160 first (the coefficients belong to a range).
    """
    duration = scenario_duration(scenario, duration_s)
    imu = board.imu
    imu.configure(accel_range or imu.accel_range, gyro_range or imu.gyro_range, imu.accel_cutoff,
                  imu.gyro_cutoff, rate_hz)
    step = every / rate_hz
    times = np.arange(0.0, duration + 1e-9, step)
    n = times.size
    accel, gyro, mag = np.empty((n, 3)), np.empty((n, 3)), np.full((n, 3), np.nan)
    temp = np.empty(n)
    chunk = max(1, n // 100)
    for i, t in enumerate(times):
        r = board.read(scenario.sample(float(t)))
        accel[i], gyro[i], temp[i] = r.accel_g, r.gyro_dps, r.temp_c
        if r.mag_ut is not None:
            mag[i] = r.mag_ut
        if progress is not None and (i + 1) % chunk == 0:
            progress(chunk)
    if progress is not None and n % chunk:
        progress(n % chunk)
    has_mag = board.mag is not None
    return Recording(times, accel, gyro, temp, mag if has_mag else None,
                     source=f"scenario {getattr(scenario, 'name', '?')} (board read path)",
                     meta={"path": "board", "every": every, "rate_hz": rate_hz, "duration_s": duration,
                           "accel_range": imu.accel_range, "gyro_range": imu.gyro_range})


def record_node(scenario: Any, board: Any, duration_s: float | None = None, every: int = 10,
                accel_range: int = 8, gyro_range: int = 250, progress: Progress | None = None) -> Recording:
    """Run the whole firmware (``Node`` on a ``VirtualClock``, no bus) over the scenario and keep ``node.sample``
    of every ``every``-th cycle: the read-sensors task's output. The node has a fresh configuration (no store),
    so no temperature compensation, zero offset or hard-iron offset is subtracted; checked. Every cycle runs
    (about 15k cycles/s), so this is slower than :func:`record_board` by about ``2 * every``."""
    from vimu.firmware_sim import params
    from vimu.firmware_sim.clock import VirtualClock
    from vimu.firmware_sim.node import Node

    duration = scenario_duration(scenario, duration_s)
    node = Node(VirtualClock(), scenario=scenario, board=board)
    cfg = node.config
    cfg.set_raw("accel-range", params.get("accel-range").parse(f"{accel_range}g"))
    cfg.set_raw("gyro-range", params.get("gyro-range").parse(str(gyro_range)))
    node.apply_config()
    compensating = (any(v for q in cfg.tempcomp.values() for r in q for a in r for v in a)
                    or any(cfg.zero_accel) or any(cfg.zero_gyro) or any(cfg.value(p) for p in MAG_OFFSET_NAMES))
    if compensating:  # a fresh Config has none; a guard against a changed default
        raise RuntimeError("calibration data must be read without compensation")
    rate = float(cfg.value("rate"))
    n = int(duration * rate / every + 1e-9) + 1
    t, temp = np.empty(n), np.empty(n)
    accel, gyro, mag = np.empty((n, 3)), np.empty((n, 3)), np.full((n, 3), np.nan)
    chunk = max(1, n // 100)
    for i in range(n):
        node.run(cycles=1)
        s = node.sample
        assert s is not None
        t[i], temp[i], accel[i], gyro[i] = s.t, s.temp_c, s.accel_g, s.gyro_dps
        if s.mag_ut is not None:
            mag[i] = s.mag_ut
        if i + 1 < n and every > 1:
            node.run(cycles=every - 1)
        if progress is not None and (i + 1) % chunk == 0:
            progress(chunk)
    if progress is not None and n % chunk:
        progress(n % chunk)
    return Recording(t, accel, gyro, temp, mag if board.mag is not None else None,
                     source=f"scenario {getattr(scenario, 'name', '?')} (firmware read path)",
                     meta={"path": "node", "every": every, "rate_hz": rate, "duration_s": duration,
                           "accel_range": accel_range, "gyro_range": gyro_range})


def samples(duration_s: float, every: int, rate_hz: float = 100.0) -> int:
    """How many samples :func:`record_board` takes."""
    return int(np.arange(0.0, duration_s + 1e-9, every / rate_hz).size)
