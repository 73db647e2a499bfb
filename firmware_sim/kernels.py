r"""The firmware's float64 hot paths compiled (numba): the filters' steps and the BMI160's signal chain, the same
equations as their own code, on arrays, in loops.

Why: on the host a filter step is a few hundred scalar operations and a few 12 x 12 products, and in Python and
numpy their cost is the interpreter's and numpy's per-call overhead, not the arithmetic (a 12-state EKF prediction
is 25 us there, 2 us compiled). ``vimu simulate``, the Monte Carlo runs and the PIL reference model wait on it.

What is compiled (each function's docstring names the equations; see :mod:`vimu.firmware_sim.filters.ekf` and
:mod:`vimu.firmware_sim.filters.ahrs` for their derivation):

* the EKF prediction, eqs. 3.4 and 3.7 (forward Euler, ``P = A P A^T + Q``, A's nonzero entries written into a
  preallocated identity, Q from the noise figures);
* the EKF's three-dimensional update (eqs. 3.8-3.12 with the chi-square gate and its de-weighting), with the GPS
  velocity's ``H = [I 0]`` and the magnetometer's ``h = R(Theta) m`` (eq. 2.3), and the GPS course update;
* the ahrs step (strapdown, the inclination low-passed in the gyro's frame, rest and gyro bias) and its heading
  correction;
* the BMI160's chain (:mod:`vimu.firmware_sim.sensors.bmi160`: offset and drift, saturation, low-pass, white noise,
  quantisation, the driver's conversion), bit-identical to the model's own code.

When: for float64 only, and only when numba can be imported and the environment variable ``VIMU_JIT`` is not
``0``. Otherwise, and always for float32, the filters run their own numpy and scalar code: compiled code would not
keep strict single precision (numba evaluates float literals in double), and the float32 path is the MCU's
emulation, whose cost is modelled (:mod:`vimu.firmware_sim.mcu`), not the host's. Both paths compute the same equations
in the same precision; they differ by the order of a few roundings (a test checks them against each other on the
ride, 1e-9 deg).

Compiled once per machine and source: numba caches the machine code in :func:`cache_dir` (the user's cache
directory, a subdirectory per hash of the sources); ``python -m vimu.firmware_sim.kernels`` compiles every kernel
(``make`` does it after installing: about 10 s), and :func:`load` loads and warms them (0.4 s with numba's import)
so that the first filter step runs compiled code. One process compiles into a cache at a time (a lock file): the
others wait for it and load what it cached.

The first start with an empty cache (``pip install`` without ``make``, a new user, a CI image): a batch program
(``vimu simulate``) says so in one line and waits for the compile (its results do not depend on when a compile
finished); a real-time one (``vimu run``, a PIL session) calls :func:`background` first: the compile runs in
another process, which holds none of this one's GIL, :func:`load` answers None meanwhile, so what is built runs its
own numpy code from the first cycle, and once the cache is filled the kernels are loaded here (a thread) and a node
switches its filters and sensors to them at its next cycle (their ``use_kernels``, the state carried over).
"""
from __future__ import annotations

import atexit
import contextlib
import importlib.util
import logging
import math
import os
import subprocess
import sys
import tempfile
import threading
import time
from types import SimpleNamespace
from typing import IO, Any
from collections.abc import Iterator

import numpy as np

from vimu.firmware_sim.kernel_state import (  # noqa: F401 (re-exported: the callers use kernels.NAME)
    ACCEPTED, AHRS_STATE, AT_REST, BIAS, BMI_STATE, B_DRIFT, B_DRIFTING, B_FS, B_LPA, B_LPG, B_NOISY, B_OFF,
    B_PRIMED, B_SENS, B_SIGMA, B_Z, DELTA, DEWEIGHTED, DEWEIGHT_SKIPPED, HEADING_KNOWN, LP_A, LP_B, LP_DT,
    LP_PRIMED, LP_S, MAGNITUDE, Q_ACC, Q_GYR, REJECTED, REST_A, REST_G, REST_PRIMED, REST_T, SKIPPED, STARTED)
from vimu.firmware_sim.units import G0

log = logging.getLogger("vimu.kernels")

ENV = "VIMU_JIT"
_ROOT = os.path.dirname(os.path.abspath(__file__))
_lock = threading.Lock()
_kernels: SimpleNamespace | None = None
_tried = False
_off = False
#: a compile in the background is under way (:func:`background`): :func:`load` answers None at once
_deferred = False
_child: subprocess.Popen[bytes] | None = None
_ending = False
#: the environment variable that makes ``python -m vimu.firmware_sim.kernels`` the background compile of a process
_PARENT_ENV = "VIMU_KERNELS_FOR"
#: when the background compile started, and how long it took to the kernels loaded here (s)
_background_t0 = 0.0
_background_s: float | None = None


def workspace(n: int) -> np.ndarray:
    """The EKF kernels' scratch space for a state of ``n`` (products, gains, the update's small matrices, Q): one
    array per filter, reused every step, so that a step allocates nothing."""
    return np.zeros(19 * n + 36 + n * n)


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
    when they are disabled, numba is missing (the filters then run their own code) or they are being compiled in
    the background (:func:`deferred`). A compile, not a load from the cache, is said on stderr in one line."""
    global _kernels, _tried
    if _off:
        return None
    if _tried:
        return _kernels
    if _deferred:
        return None
    with _lock:
        if _tried or _deferred:
            return _kernels
        _kernels = _load_now(announce=True)
        _tried = True
    return _kernels


def deferred() -> bool:
    """Whether the kernels are being compiled in the background (:func:`background`): what is built now runs its
    numpy code; a node built meanwhile switches to the kernels at its first cycle after it."""
    return _deferred


def background_seconds() -> float | None:
    """How long the background compile took, to the kernels loaded in this process (None: there was none)."""
    return _background_s


def background() -> str | None:
    """At the start of a real-time program (``vimu run``, a PIL session), before anything is built: the kernels
    loaded now when the cache holds them (:func:`cached`: as :func:`load`); otherwise compiled in another process
    (``python -m vimu.firmware_sim.kernels``, ended with this one), and
    :func:`load` answers None until they are loaded here, by a thread, from the cache that process filled.
    Returns the line to print when it compiles in the background, else None."""
    global _deferred, _child, _background_t0
    if _off or _tried or _deferred or not enabled() or importlib.util.find_spec("numba") is None:
        return None  # nothing to do, or nothing to compile with (load() says so)
    if cached():
        load()
        return None
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (os.path.dirname(_ROOT), env.get("PYTHONPATH")) if p)
    env[_PARENT_ENV] = str(os.getpid())
    err = tempfile.TemporaryFile()
    with _lock:
        if _tried:
            return None
        try:
            _child = subprocess.Popen([sys.executable, "-m", "vimu.firmware_sim.kernels"], stdin=subprocess.DEVNULL,
                                      stdout=subprocess.DEVNULL, stderr=err, env=env)
        except OSError as exc:  # no process to spare: load() compiles here, at first use
            log.warning("could not start the kernels' compile in the background (%s)", exc)
            err.close()
            return None
        _deferred = True
        _background_t0 = time.monotonic()
    atexit.register(_end_child)
    threading.Thread(target=_finish_background, args=(_child, err), name="vimu-kernels", daemon=True).start()
    return (f"compiling the filter kernels in the background (the first start after an install or an update: "
            f"about 10 s on a quiet host; then cached in {cache_dir()}); the filters and sensors run their numpy "
            f"code until then")


def _finish_background(child: subprocess.Popen[bytes], err: IO[bytes]) -> None:
    """The background compile's thread: wait for the process, load what it cached, end the deferral."""
    global _kernels, _tried, _deferred, _background_s
    rc = child.wait()
    k = None
    if rc == 0:
        try:
            k = _load_now(announce=False)
        except Exception as exc:  # noqa: BLE001 deliberately broad: this thread's last resort (a broken cache, numba's
            # many errors); an escape would end the thread before the deferral below ends: the numpy code goes on
            log.error("the compiled filter kernels did not load (%s): the filters stay on their numpy code", exc)
    elif not _ending:  # (ended at this process' exit: nothing to say)
        err.seek(0)
        last = err.read().decode(errors="replace").strip().splitlines()[-1:]
        log.error("compiling the filter kernels failed (exit %d%s): the filters stay on their numpy code", rc,
                  f": {last[0]}" if last else "")
    err.close()
    with _lock:
        _kernels, _tried, _deferred = k, True, False
        _background_s = time.monotonic() - _background_t0


def _end_child() -> None:
    """At exit: a compile still under way ends with its program (numba keeps what it finished)."""
    global _ending
    _ending = True
    if _child is not None and _child.poll() is None:
        _child.terminate()


def _load_now(announce: bool) -> SimpleNamespace | None:
    """Compile (or load from the cache) and warm every kernel, one process per cache at a time; mark the cache
    complete. None when disabled or without numba."""
    if not enabled():
        return None
    try:
        import numba  # noqa: F401
    except ImportError:
        log.info("numba not installed: the filters run their numpy code")
        return None
    t0 = time.perf_counter()
    if announce and not cached():
        print(f"vimu: compiling the filter kernels (the first use after an install or an update: about 10 s on a "
              f"quiet host; then cached in {cache_dir()})", file=sys.stderr, flush=True)
    with _cache_lock():
        k = _compile()
        _warm(k)
        _mark_cached()
    log.debug("filter kernels ready in %.2f s", time.perf_counter() - t0)
    return k


@contextlib.contextmanager
def _cache_lock() -> Iterator[None]:
    """Held while a process compiles into (or loads from) the cache: nodes started together compile once, the
    others wait and load what it cached. No lock where there is no fcntl or the cache cannot be written."""
    try:
        import fcntl

        os.makedirs(cache_dir(), exist_ok=True)
        f = open(os.path.join(cache_dir(), "lock"), "a")
    except (ImportError, OSError):
        yield
        return
    with f:
        fcntl.flock(f, fcntl.LOCK_EX)
        yield


def _cache_key() -> str | None:
    """What numba's cache of the kernels is valid for: the Python, numba's files (an upgrade rewrites them) and
    equations.py's modification time and size (numba's own check). None without numba."""
    spec = importlib.util.find_spec("numba")
    if spec is None or spec.origin is None:
        return None
    parts = [sys.version]
    numba_dir = os.path.dirname(spec.origin)
    for path in (spec.origin, os.path.join(numba_dir, "_version.py"), os.path.join(_ROOT, "equations.py")):
        try:
            st = os.stat(path)
        except OSError:
            continue
        parts += [path, str(st.st_mtime_ns), str(st.st_size)]
    return "\n".join(parts)


#: the checkouts (their keys, :func:`_cache_key`) one cache's mark remembers, the newest last
MAX_MARKS = 64


def _marks() -> list[str]:
    """The keys the cache is complete for, one hash a line: every checkout of the same sources shares the cache
    directory, but numba keeps each one's machine code apart (by the source's path) and each has its own key."""
    try:
        with open(os.path.join(cache_dir(), "complete"), encoding="utf-8") as f:
            return f.read().split()
    except OSError:
        return []


def _key_hash() -> str:
    import hashlib

    return hashlib.sha256((_cache_key() or "").encode()).hexdigest()[:16]


def cached() -> bool:
    """Whether :func:`cache_dir` holds every kernel compiled for this Python, numba and checkout (the mark
    :func:`load` leaves once it compiled and warmed them all): then loading takes a second, not a compile."""
    return _key_hash() in _marks()


def _mark_cached() -> None:
    """This checkout's key added to the mark (under the cache's lock), the others' kept: two checkouts of the
    same sources (worktrees, a CI clone beside a developer's) no longer take turns to find the cache incomplete."""
    key = _key_hash()
    marks = [m for m in _marks() if m != key][-(MAX_MARKS - 1):] + [key]
    path = os.path.join(cache_dir(), "complete")
    try:
        with open(path + ".tmp", "w", encoding="utf-8") as f:
            f.write("\n".join(marks) + "\n")
        os.replace(path + ".tmp", path)
    except OSError:  # a cache that cannot be written: numba said so
        pass


#: the sources the compiled code depends on (the filters' and sensors' constants reach it as arguments): numba's cache
#: knows only the file of a function, not the constants it takes from others, so the cache lives in a directory
#: named after all of them
_SOURCES = ("kernels.py", "kernel_state.py", "_jit.py", "equations.py", "units.py")


def cache_dir() -> str:
    """Where the compiled kernels are cached: ``$NUMBA_CACHE_DIR`` or the user's cache directory (vimu/numba),
    in a subdirectory named after a hash of :data:`_SOURCES` (a change to any of them compiles afresh)."""
    import hashlib

    import platformdirs

    h = hashlib.sha256()
    for name in _SOURCES:
        with open(os.path.join(_ROOT, name), "rb") as f:
            h.update(f.read())
    base = os.environ.get("NUMBA_CACHE_DIR") or os.path.join(platformdirs.user_cache_dir("vimu"), "numba")
    return os.path.join(base, h.hexdigest()[:16])


def _compile() -> SimpleNamespace:
    import numba

    numba.config.CACHE_DIR = cache_dir()  # type: ignore[attr-defined]  # before the first decoration: the cache locator reads it there
    from vimu.firmware_sim import _jit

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


def _die_with(parent: int) -> None:
    """The background compile (``VIMU_KERNELS_FOR=PID``) ends when its program does, even one killed (Linux's
    parent-death signal). (Not niced: the node sleeps most of each cycle, and a woken sleeper gets the CPU first;
    a nice compile would wait for minutes on a loaded host.)"""
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        try:
            ctypes.CDLL(None).prctl(1, signal.SIGTERM, 0, 0, 0)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent:  # the program ended before the signal was armed
        raise SystemExit(1)


def main() -> int:
    """``python -m vimu.firmware_sim.kernels``: compile every kernel into numba's cache, say how long it took. (With
    ``VIMU_KERNELS_FOR=PID``, :func:`background`'s compile: it ends with process PID and says nothing.)"""
    parent = os.environ.get(_PARENT_ENV)
    if parent is not None:
        _die_with(int(parent))
    t0 = time.perf_counter()
    k = load()
    if parent is not None:
        return 0 if k is not None else 1
    if k is None:
        print("kernels: not compiled (" + ("numba is not installed" if enabled() else f"{ENV}=0") + ")")
        return 0
    print(f"kernels: compiled and cached in {time.perf_counter() - t0:.1f} s ({cache_dir()})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
