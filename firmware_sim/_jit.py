"""The compiled binding of :mod:`vimu.firmware_sim.equations` (imported by :func:`~vimu.firmware_sim.kernels.load`
only: importing this module imports numba): every function there through ``numba.njit``, cached on disk (numba's
cache follows the source file, equations.py; :func:`~vimu.firmware_sim.kernels.cache_dir` its hash). Written
nowhere else: the numpy paths run the same source uncompiled."""
from __future__ import annotations

import numba

from vimu.firmware_sim import equations

jit = numba.njit(cache=True, nogil=True)

globals().update(vars(equations.bind(jit)))
