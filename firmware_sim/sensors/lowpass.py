"""Second-order Butterworth low-pass, designed by the bilinear transform with the cut-off pre-warped so that the
gain is exactly -3 dB at ``fc`` for the sampling rate ``fs`` (needs ``fc < fs / 2``; a channel whose cut-off is
at or above Nyquist passes its input unchanged). One filter per channel, each with its own cut-off, run on vectors.

    H(z) = K^2 (1 + 2 z^-1 + z^-2) / ((1 + sqrt2 K + K^2) + 2 (K^2 - 1) z^-1 + (1 - sqrt2 K + K^2) z^-2),
    K = tan(pi fc / fs)
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


def design(fc: float, fs: float) -> tuple[float, float, float, float, float]:
    """(b0, b1, b2, a1, a2) of one channel."""
    if not 0 < fc < fs / 2:
        return 1.0, 0.0, 0.0, 0.0, 0.0
    k = math.tan(math.pi * fc / fs)
    norm = 1.0 / (1.0 + math.sqrt(2.0) * k + k * k)
    b0 = k * k * norm
    return b0, 2 * b0, b0, 2 * (k * k - 1) * norm, (1 - math.sqrt(2.0) * k + k * k) * norm


class Butterworth2:
    """The BMI160's second-order Butterworth low-pass on ``n`` channels (bilinear transform, one cut-off each)."""
    def __init__(self, fc: float | Sequence[float], fs: float, n: int = 3) -> None:
        self.n = n
        self.design(fc, fs)

    def design(self, fc: float | Sequence[float], fs: float) -> None:
        fcs = [float(fc)] * self.n if isinstance(fc, (int, float)) else [float(f) for f in fc]
        if len(fcs) != self.n:
            raise ValueError(f"{len(fcs)} cut-offs for {self.n} channels")
        coef = np.array([design(f, fs) for f in fcs]).T
        self.b0, self.b1, self.b2, self.a1, self.a2 = (np.ascontiguousarray(c) for c in coef)
        self.fc: float | list[float] = fcs[0] if len(set(fcs)) == 1 else fcs
        self.fs = fs
        self._primed = False

    def reset(self, x0: np.ndarray) -> None:
        """Steady state at input ``x0`` (no start-up transient)."""
        x0 = np.asarray(x0, dtype=float)
        # transposed direct form II: y = b0 x + z1; z1 = b1 x - a1 y + z2; z2 = b2 x - a2 y; at rest y = x
        self._z2 = (self.b2 - self.a2) * x0
        self._z1 = (self.b1 - self.a1) * x0 + self._z2
        self._primed = True

    def __call__(self, x: np.ndarray) -> np.ndarray:
        if not self._primed:
            self.reset(x)
        y = self.b0 * x + self._z1
        self._z1 = self.b1 * x - self.a1 * y + self._z2
        self._z2 = self.b2 * x - self.a2 * y
        return y


def group_delay_s(fc: float, fs: float) -> float:
    """Low-frequency group delay of the digital filter, seconds: for H = B/A, tau(0) = sum(k b_k)/sum(b_k) -
    sum(k a_k)/sum(a_k) samples (0 for a channel that passes its input unchanged)."""
    b0, b1, b2, a1, a2 = design(fc, fs)
    if (b1, b2, a1, a2) == (0.0, 0.0, 0.0, 0.0):
        return 0.0
    samples = (b1 + 2 * b2) / (b0 + b1 + b2) - (a1 + 2 * a2) / (1.0 + a1 + a2)
    return samples / fs
