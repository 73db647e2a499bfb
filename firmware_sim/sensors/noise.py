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
        self._array = np.zeros((0, self.width))
        self._block: list[list[float]] | None = []
        self._k = 0

    def take(self) -> tuple[np.ndarray, int]:
        """The next row as (the block, its index): what a compiled model reads without a view."""
        k = self._k
        if k >= len(self._array):
            self._array = self.rng.standard_normal((self.rows, self.width))
            self._block = None
            k = 0
        self._k = k + 1
        return self._array, k

    def next(self) -> list[float]:
        block, k = self.take()
        rows = self._block
        if rows is None:
            rows = self._block = block.tolist()
        return rows[k]
