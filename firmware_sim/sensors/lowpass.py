"""Second-order Butterworth low-pass, designed by the bilinear transform with the cut-off pre-warped so that the
gain is exactly -3 dB at ``fc`` for the sampling rate ``fs`` (needs ``fc < fs / 2``). One filter per axis, run on
vectors.

    H(z) = K^2 (1 + 2 z^-1 + z^-2) / ((1 + sqrt2 K + K^2) + 2 (K^2 - 1) z^-1 + (1 - sqrt2 K + K^2) z^-2),
    K = tan(pi fc / fs)
"""
from __future__ import annotations

import math

import numpy as np


class Butterworth2:
    def __init__(self, fc: float, fs: float, n: int = 3) -> None:
        self.n = n
        self.design(fc, fs)
        self._z1 = np.zeros(n)
        self._z2 = np.zeros(n)
        self._primed = False

    def design(self, fc: float, fs: float) -> None:
        if not 0 < fc < fs / 2:
            # the cut-off is above Nyquist at this rate: the filter would be transparent anyway
            self.b = (1.0, 0.0, 0.0)
            self.a = (0.0, 0.0)
            self.fc, self.fs = fc, fs
            self._primed = False
            return
        k = math.tan(math.pi * fc / fs)
        norm = 1.0 / (1.0 + math.sqrt(2.0) * k + k * k)
        b0 = k * k * norm
        self.b = (b0, 2 * b0, b0)
        self.a = (2 * (k * k - 1) * norm, (1 - math.sqrt(2.0) * k + k * k) * norm)
        self.fc, self.fs = fc, fs
        self._primed = False

    def reset(self, x0: np.ndarray) -> None:
        """Steady state at input ``x0`` (no start-up transient)."""
        b0, b1, b2 = self.b
        a1, a2 = self.a
        x0 = np.asarray(x0, dtype=float)
        # transposed direct form II: y = b0 x + z1; z1 = b1 x - a1 y + z2; z2 = b2 x - a2 y; at rest y = x
        self._z2 = (b2 - a2) * x0
        self._z1 = (b1 - a1) * x0 + self._z2
        self._primed = True

    def __call__(self, x: np.ndarray) -> np.ndarray:
        if not self._primed:
            self.reset(x)
        b0, b1, b2 = self.b
        a1, a2 = self.a
        y = b0 * x + self._z1
        self._z1 = b1 * x - a1 * y + self._z2
        self._z2 = b2 * x - a2 * y
        return y
