"""White noise for the sensor models, drawn in blocks: a numpy call per cycle for a few draws costs more than the
draws themselves, so a model takes its cycle's row from a block of ``rows`` cycles drawn at once from its
generator (row-major: a model that is the generator's only user gets the very values of per-cycle draws; one that
shares it with others gets other values of the same distribution)."""
from __future__ import annotations

import numpy as np

ROWS = 256


class NormalRows:
    """Rows of ``width`` standard normal draws from ``rng``, ``rows`` rows drawn at a time."""

    def __init__(self, rng: np.random.Generator, width: int, rows: int = ROWS) -> None:
        self.rng = rng
        self.width = int(width)
        self.rows = int(rows)
        self._block: list[list[float]] = []
        self._k = 0

    def next(self) -> list[float]:
        k = self._k
        block = self._block
        if k >= len(block):
            block = self._block = self.rng.standard_normal((self.rows, self.width)).tolist()
            k = 0
        self._k = k + 1
        return block[k]
