"""``random``: uniform sampling on [-1, 1]^dim.

Point k is draw k of the seeded uniform stream, skipping draws that are already told or pending
(``base.first_unused_draw``). When every asked point has been told this is exactly "the k-th
draw", and a rebuild from the history continues the same sequence. No scikit-optimize: its
``dummy_minimize`` is broken with scikit-learn >= 1.8.
"""

from __future__ import annotations

import numpy as np

from tuner.strategies.base import DEFAULT_DIM, Strategy, first_unused_draw

_STREAM: int = 0


class RandomStrategy(Strategy):
    """Uniform random search; proposals depend on (seed, told points, pending points)."""

    name = "random"

    def __init__(self, seed: int, dim: int = DEFAULT_DIM) -> None:
        super().__init__(seed=seed, dim=dim)

    def _propose(self, told_x: np.ndarray, told_y: np.ndarray, pending: np.ndarray) -> np.ndarray:
        used = np.concatenate([told_x, pending])
        return first_unused_draw(self.seed, _STREAM, self.dim, used)
