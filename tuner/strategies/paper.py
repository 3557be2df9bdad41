"""``paper``: the data-collection protocol of Sec. IV-D of the paper.

1. Global phase: ``n_global`` (100) points uniform on [-1, 1]^dim. These are the first draws of
   the same seeded stream as the ``random`` strategy, so ``paper`` and ``random`` with one seed
   share their first ``n_global`` points.
2. Local phase: ``n_local`` (30) points uniform in the box of half-width ``radius`` (0.1)
   around the best global-phase point, intersected with [-1, 1]^dim. Sampling inside the
   intersection (rather than clipping) keeps the points uniform and never piles them on a face.

Choices the paper leaves open:

- The centre is the best *global-phase* point told so far, as in the paper ("centered on the
  best parameters from the first 100"); better local points do not move it, so the local phase
  is one exploitation sample, not a hill climb. If a local point is asked before all global
  points are told, the best global point told so far is used; if none is told yet, the best told
  point of any kind; if nothing is told, the centre of the box. Ties go to the first point in
  canonical (lexicographic) order.
- After ``n_global + n_local`` points the protocol is over; further asks keep sampling the
  local box, and the caller's trial budget decides when to stop (``protocol_size``).

Determinism: global point k is draw k of stream 0; the j-th local point (j = number of told
or pending points that are not global points) uses draw j of stream 1, so proposals depend
only on (seed, told pairs, pending points).
"""

from __future__ import annotations

import numpy as np

from tuner.strategies.base import (
    DEFAULT_DIM,
    LOWER,
    UPPER,
    Strategy,
    stream_draw,
    stream_draws,
    used_mask,
)

_GLOBAL_STREAM: int = 0  # shared with RandomStrategy on purpose
_LOCAL_STREAM: int = 1


class PaperStrategy(Strategy):
    """100 global uniform points, then 30 uniform within +-0.1 of the best global one."""

    name = "paper"

    def __init__(
        self,
        seed: int,
        dim: int = DEFAULT_DIM,
        *,
        n_global: int = 100,
        n_local: int = 30,
        radius: float = 0.1,
    ) -> None:
        super().__init__(seed=seed, dim=dim)
        for label, v in (("n_global", n_global), ("n_local", n_local)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"{label} must be an integer >= 0, got {v!r}")
        if not isinstance(radius, int | float) or not 0.0 < float(radius) <= UPPER - LOWER:
            raise ValueError(f"radius must be in (0, {UPPER - LOWER}], got {radius!r}")
        self.n_global = n_global
        self.n_local = n_local
        self.radius = float(radius)
        self._global = LOWER + (UPPER - LOWER) * stream_draws(
            self.seed, _GLOBAL_STREAM, n_global, self.dim
        )

    @property
    def protocol_size(self) -> int:
        """Number of trials in the paper's protocol: ``n_global + n_local``."""
        return self.n_global + self.n_local

    @property
    def global_points(self) -> np.ndarray:
        """The global-phase design, shape (n_global, dim)."""
        return self._global.copy()

    def local_center(self, told_x: np.ndarray, told_y: np.ndarray) -> np.ndarray:
        """Centre of the local box for told_x (n, dim) / told_y (n,) in canonical order."""
        if told_x.shape[0] == 0:
            return np.zeros(self.dim)
        is_global = used_mask(told_x, self._global)
        xs, ys = (told_x[is_global], told_y[is_global]) if is_global.any() else (told_x, told_y)
        return xs[int(np.argmin(ys))]

    def _propose(self, told_x: np.ndarray, told_y: np.ndarray, pending: np.ndarray) -> np.ndarray:
        used = np.concatenate([told_x, pending])
        free = np.flatnonzero(~used_mask(self._global, used))
        if free.size:
            return self._global[free[0]]
        j = int((~used_mask(used, self._global)).sum())
        center = self.local_center(told_x, told_y)
        lo = np.maximum(LOWER, center - self.radius)
        hi = np.minimum(UPPER, center + self.radius)
        u = stream_draw(self.seed, _LOCAL_STREAM, j, self.dim)
        return lo + (hi - lo) * u
