"""The filters' scalar arithmetic in one precision: float64 (the host's Python floats and ``math``) or float32 (the
MCU's single precision: numpy ``float32`` scalars and ufuncs, so that every operation rounds to single precision).

A filter holds one :class:`Arith` (``self._o``) and writes its scalar code once against it: the inputs are converted
at the filter's entry (:meth:`Arith.vec`, :meth:`Arith.array`), the transcendental functions come from it, and the
constants that become state (zeros, ones, the identity quaternion) are its scalars. Under numpy's promotion rules
(NEP 50) a Python float combined with a ``float32`` scalar or array stays ``float32``, so literals and the module
constants (``DEG``, ``G0``) need no conversion; what would upcast is a Python-float *result* (``math.sin`` of a
``float32``, ``float(x)``, a literal 0.0 stored as state), hence the functions here. In float64 they are the plain
``math`` functions and ``float``: the host's filters run as fast as without this layer.
"""
from __future__ import annotations

import math
from array import array
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

TWO_PI = 2.0 * math.pi


def _vec64(a: Any) -> list[Any]:
    if isinstance(a, np.ndarray) and a.ndim == 1 and a.dtype.kind == "f":
        return a.tolist()  # type: ignore[no-any-return]
    return np.asarray(a, dtype=np.float64).ravel().tolist()  # type: ignore[no-any-return]


def _vec32(a: Any) -> list[Any]:
    if isinstance(a, np.ndarray):
        return list((a if a.dtype.type is np.float32 else a.astype(np.float32)).flat)
    return list(np.asarray(a, dtype=np.float32).flat)


def _pack64(values: list[Any]) -> np.ndarray:
    return np.frombuffer(array("d", values))  # faster than np.array of Python floats (writable: array's buffer)


def _pack32(values: list[Any]) -> np.ndarray:
    return np.array(values, dtype=np.float32)


def _remainder32(x: Any, y: Any) -> Any:
    """``math.remainder`` (IEEE remainder: to [-y/2, y/2]) in float32."""
    return x - y * np.rint(x / y)


class Arith:
    """Scalar functions and constants of one floating-point precision (``float64`` or ``float32``)."""

    def __init__(self, dtype: Any) -> None:
        self.dtype: type[np.floating[Any]] = np.dtype(dtype).type
        self.name = np.dtype(dtype).name
        self.single = self.dtype is np.float32
        # the functions typed loosely: math's and numpy's overloads differ, the filters pass both kinds of scalar
        self.f: Callable[[Any], Any]
        self.sin: Callable[[Any], Any]
        self.cos: Callable[[Any], Any]
        self.tan: Callable[[Any], Any]
        self.sqrt: Callable[[Any], Any]
        self.asin: Callable[[Any], Any]
        self.atan2: Callable[[Any, Any], Any]
        self.hypot: Callable[[Any, Any], Any]
        self.copysign: Callable[[Any, Any], Any]
        self.remainder: Callable[[Any, Any], Any]
        #: the elements of an array (flattened) as scalars of this precision, in a list
        self.vec: Callable[[Any], list[Any]]
        #: a list of scalars as a new 1-D array of this precision
        self.pack: Callable[[list[Any]], np.ndarray]
        if self.dtype is np.float64:
            self.f = float
            self.sin, self.cos, self.tan = math.sin, math.cos, math.tan
            self.sqrt, self.atan2, self.asin, self.hypot = math.sqrt, math.atan2, math.asin, math.hypot
            self.copysign = math.copysign
            self.remainder = math.remainder
            self.vec = _vec64
            self.pack = _pack64
        elif self.dtype is np.float32:
            self.f = np.float32
            self.sin, self.cos, self.tan = np.sin, np.cos, np.tan
            self.sqrt, self.atan2, self.asin, self.hypot = np.sqrt, np.arctan2, np.arcsin, np.hypot
            self.copysign = np.copysign
            self.remainder = _remainder32
            self.vec = _vec32
            self.pack = _pack32
        else:
            raise ValueError(f"precision {np.dtype(dtype).name}: float64 or float32")
        self.zero = self.f(0.0)
        self.one = self.f(1.0)

    def array(self, a: Any) -> np.ndarray:
        """``a`` as an array of this precision (no copy when it is one)."""
        return np.asarray(a, dtype=self.dtype)

    def scalars(self, values: Iterable[float]) -> tuple[Any, ...]:
        return tuple(self.f(v) for v in values)


F64 = Arith(np.float64)
F32 = Arith(np.float32)


def arith(dtype: Any) -> Arith:
    """The shared :class:`Arith` of ``dtype`` (``np.float64``, ``np.float32``, their names, ``float``)."""
    t = np.dtype(dtype).type
    if t is np.float64:
        return F64
    if t is np.float32:
        return F32
    raise ValueError(f"precision {np.dtype(dtype).name}: float64 or float32")
