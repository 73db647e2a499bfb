r"""The firmware's float64 hot paths compiled (numba): the filters' steps and the BMI160's signal chain, the same
equations as their own code, on arrays, in loops.

Why: on the host a filter step is a few hundred scalar operations and a few 12 x 12 products, and in Python and
numpy their cost is the interpreter's and numpy's per-call overhead, not the arithmetic (a 12-state EKF prediction
is 25 us there, 2 us compiled). ``vimu simulate``, the Monte Carlo runs and the PIL reference model wait on it.

What is compiled (each function's docstring names the equations; see :mod:`firmware_sim.filters.ekf` and
:mod:`firmware_sim.filters.ahrs` for their derivation):

* the EKF prediction, eqs. 3.4 and 3.7 (forward Euler, ``P = A P A^T + Q``, A's nonzero entries written into a
  preallocated identity, Q from the noise figures);
* the EKF's three-dimensional update (eqs. 3.8-3.12 with the chi-square gate and its de-weighting), with the GPS
  velocity's ``H = [I 0]`` and the magnetometer's ``h = R(Theta) m`` (eq. 2.3), and the GPS course update;
* the ahrs step (strapdown, the inclination low-passed in the gyro's frame, rest and gyro bias) and its heading
  correction;
* the BMI160's chain (:mod:`firmware_sim.sensors.bmi160`: offset and drift, saturation, low-pass, white noise,
  quantisation, the driver's conversion), bit-identical to the model's own code.

When: for float64 only, and only when numba can be imported and the environment variable ``VIMU_JIT`` is not
``0``. Otherwise, and always for float32, the filters run their own numpy and scalar code: compiled code would not
keep strict single precision (numba evaluates float literals in double), and the float32 path is the MCU's
emulation, whose cost is modelled (:mod:`firmware_sim.mcu`), not the host's. Both paths compute the same equations
in the same precision; they differ by the order of a few roundings (a test checks them against each other on the
ride, 1e-9 deg).

Compiled once per machine and source: numba caches the machine code in :func:`cache_dir` (the user's cache
directory, a subdirectory per hash of the sources); ``python -m firmware_sim.kernels`` compiles every kernel
(``make`` does it after installing: about 10 s), and :func:`load` loads and warms them (0.4 s with numba's import)
so that the first filter step runs compiled code.
"""
from __future__ import annotations

import contextlib
import logging
import math
import os
import threading
import time
from types import SimpleNamespace
from typing import Any, Iterator

import numpy as np

from firmware_sim.kernel_state import (  # noqa: F401 (re-exported: the callers use kernels.NAME)
    ACCEPTED, AHRS_STATE, AT_REST, BIAS, BMI_STATE, B_DRIFT, B_DRIFTING, B_FS, B_LPA, B_LPG, B_NOISY, B_OFF,
    B_PRIMED, B_SENS, B_SIGMA, B_Z, DELTA, DEWEIGHTED, DEWEIGHT_SKIPPED, HEADING_KNOWN, LP_A, LP_B, LP_DT,
    LP_PRIMED, LP_S, MAGNITUDE, Q_ACC, Q_GYR, REJECTED, REST_A, REST_G, REST_PRIMED, REST_T, SKIPPED, STARTED)
from firmware_sim.units import G0

log = logging.getLogger(__name__)

ENV = "VIMU_JIT"
_lock = threading.Lock()
_kernels: SimpleNamespace | None = None
_tried = False
_off = False



def workspace(n: int) -> np.ndarray:
    """The EKF kernels' scratch space for a state of ``n`` (products, gains, the update's small matrices): one
    array per filter, reused every step, so that a step allocates nothing."""
    return np.zeros(19 * n + 36)


def as_f64(v: Any) -> np.ndarray:
    """``v`` as a contiguous, writeable float64 array (no copy when it is one): what the kernels take. (numba
    compiles a read-only array as another type: a shared read-only zero vector, as the static scenario's, would
    compile a second version in the middle of a run, a stall of a second.)"""
    if type(v) is np.ndarray and v.dtype.type is np.float64 and v.flags.c_contiguous and v.flags.writeable:
        return v
    return np.array(v, dtype=np.float64, order="C")


def enabled() -> bool:
    """Whether the compiled kernels are wanted (``VIMU_JIT`` unset or not ``0``)."""
    return os.environ.get(ENV, "1").strip() not in ("0", "false", "no", "off")


@contextlib.contextmanager
def disabled() -> Iterator[None]:
    """Within the block :func:`load` answers None: what is built there runs its own (numpy) code, as without numba
    (the tests put both paths side by side)."""
    global _off
    before, _off = _off, True
    try:
        yield
    finally:
        _off = before


def load() -> SimpleNamespace | None:
    """The compiled kernels (compiled or loaded from the cache, and warmed, on the first call of a process), or None
    when they are disabled or numba is missing (the filters then run their own code)."""
    global _kernels, _tried
    if _off:
        return None
    if _tried:
        return _kernels
    with _lock:
        if _tried:
            return _kernels
        if enabled():
            try:
                t0 = time.perf_counter()
                _kernels = _compile()
                _warm(_kernels)
                log.debug("filter kernels ready in %.2f s", time.perf_counter() - t0)
            except ImportError:
                log.info("numba not installed: the filters run their numpy code")
                _kernels = None
        _tried = True
    return _kernels


#: the sources the compiled code depends on (the filters' and sensors' constants reach it as arguments): numba's cache
#: knows only the file of a function, not the constants it takes from others, so the cache lives in a directory
#: named after all of them
_SOURCES = ("kernels.py", "kernel_state.py", "_jit.py", "units.py")


def cache_dir() -> str:
    """Where the compiled kernels are cached: ``$NUMBA_CACHE_DIR`` or the user's cache directory (vimu/numba),
    in a subdirectory named after a hash of :data:`_SOURCES` (a change to any of them compiles afresh)."""
    import hashlib

    import platformdirs

    root = os.path.dirname(os.path.abspath(__file__))
    h = hashlib.sha256()
    for name in _SOURCES:
        with open(os.path.join(root, name), "rb") as f:
            h.update(f.read())
    base = os.environ.get("NUMBA_CACHE_DIR") or os.path.join(platformdirs.user_cache_dir("vimu"), "numba")
    return os.path.join(base, h.hexdigest()[:16])


def _compile() -> SimpleNamespace:
    import numba

    numba.config.CACHE_DIR = cache_dir()  # type: ignore[attr-defined]  # before the first decoration: the cache locator reads it there
    from firmware_sim import _jit

    return SimpleNamespace(**{name: getattr(_jit, name) for name in (
        "remainder", "canonical", "ekf_predict", "ekf_update_velocity", "ekf_update_mag", "ekf_update_course",
        "finite", "ahrs_advance", "ahrs_mag", "ahrs_euler", "bmi160_filter", "bmi160_read", "ekf_step",
        "bm1422_read", "ekf_batch_step")})


def _warm(k: SimpleNamespace) -> None:
    """Every kernel called once on the filters' types (compiles, or loads from the cache, each specialisation)."""
    for n, n_bg, n_ba in ((6, 0, 0), (12, 3, 3)):
        x = np.zeros(n)
        p = np.eye(n)
        a = np.eye(n)
        ws = workspace(n)
        k.finite(x, p)
        prm = np.zeros(12 + n - 6)
        prm[2], prm[3] = n_bg, n_ba
        io = np.zeros(13)
        io[0] = io[1] = 1.0
        io[6] = math.inf
        k.ekf_step(x, p, a, np.array([0.0, 0.0, -1.0]), np.zeros(3), 0.01, prm, np.zeros(3), np.ones(3), np.ones(3),
                   io, 16.27, 10.83, ws)
        k.ekf_batch_step(x[None, :].copy(), p[None, :, :].copy(), a, np.array([[0.0, 0.0, -1.0]]), np.zeros((1, 3)),
                         0.01, prm, np.zeros((1, 3)), np.ones((1, 3)), np.ones(3), io[None, :].copy(), 16.27, 10.83,
                         ws)
    st = np.zeros(AHRS_STATE)
    st[Q_GYR] = st[Q_ACC] = 1.0
    st[LP_DT] = -1.0
    for _ in range(2):
        k.ahrs_advance(st, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.01, math.nan, 0.0, np.array([1.5, 3.0, 0.05, 0.02, 0.5]))
    k.ahrs_mag(st, 23.8, 1.5, 40.5, 0.01, 46.0, 1.0, 0.06, 9.0)
    k.ahrs_euler(st)
    st = np.zeros(BMI_STATE)
    st[B_LPA:B_LPA + 5] = st[B_LPG:B_LPG + 5] = (0.03, 0.06, 0.03, -1.4, 0.5)
    st[B_SENS:B_SENS + 2] = (4096.0, 131.2)
    st[B_FS:B_FS + 2] = (8.0, 250.0)
    fs, om = np.array([0.0, 0.0, -G0]), np.zeros(3)
    k.bmi160_filter(st, fs, om)
    k.bmi160_read(st, fs, om, np.zeros((1, 6)), 0, np.empty(6, dtype=np.int16), np.empty(6))
    k.bm1422_read(np.zeros(3), np.array([23.8, 1.5, 40.5]), np.zeros(3), np.zeros((1, 3)), 0, 0.3, 1200.0, 0.042,
                  np.empty(3))


def main() -> int:
    """``python -m firmware_sim.kernels``: compile every kernel into numba's cache, say how long it took."""
    t0 = time.perf_counter()
    k = load()
    if k is None:
        print("kernels: not compiled (" + ("numba is not installed" if enabled() else f"{ENV}=0") + ")")
        return 0
    print(f"kernels: compiled and cached in {time.perf_counter() - t0:.1f} s ({cache_dir()})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
