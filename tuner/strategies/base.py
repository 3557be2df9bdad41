"""The strategy contract (ask/tell, like optuna's ``BaseSampler``) and the factory.

A strategy proposes perception parameters ``theta`` in the normalised box ``[-1, 1]^dim`` and
learns from model-space values (see ``tuner.objectives``: lower is better, always finite).

Determinism and rebuild
-----------------------
A live strategy experiences tells *and* asks, and a restarted service only has the told history
(plus, if it stored them, the trials still running). So no strategy keeps hidden state such as
an RNG advanced by each ask. Instead every proposal is a pure function of

    (seed, options, multiset of told (theta, value) pairs, set of pending thetas)

where *pending* means asked but not told yet. The base class hands the told pairs and the
pending points to ``_propose`` in a canonical (lexicographic) order, so not even the order of
tells matters. Randomness comes from counter-based streams: draw ``k`` of stream ``s`` depends
only on ``(seed, s, k)``, and a strategy takes "the first draw of stream s that is not already a
told or pending point". Consequences:

- ``rebuild(name, seed, history, pending=...)`` is exact: its next ``ask()`` equals the live
  object's next ``ask()`` whenever both know the same told pairs and pending points. With every
  asked point told (the usual case after a restart) ``pending`` is empty.
- Rebuilding is O(len(history)) bookkeeping; the work happens in ``ask``. A stateless service
  may rebuild from its database before every ask and hold no strategy objects at all.
- A batch ``ask(n)`` is n successive single asks, each seeing the previous ones as pending.
- A point that was asked and then lost (the service crashed before storing it) is simply not
  pending after a rebuild, so it is proposed again; nothing is skipped.

Points count as the same when they differ by at most ``SAME_POINT_TOL`` in every coordinate,
so thetas that went through a database and back still match.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Iterable, Sequence
from typing import Any, ClassVar

import numpy as np

DEFAULT_DIM: int = 6
LOWER: float = -1.0
UPPER: float = 1.0
SAME_POINT_TOL: float = 1e-9
"""Max per-coordinate difference for two thetas to count as the same point."""

_BLOCK: int = 64
"""Draws per block of a counter-based stream."""

_DEDUP_STREAM: int = 1_000_003
"""Stream used by the base class to replace a proposal that collides with a used point."""

History = Sequence[tuple[Sequence[float] | np.ndarray, float]]


def child_seed(seed: int, *key: int) -> int:
    """A 32-bit seed derived from ``seed`` and a key path, e.g. ``(stream, block)``."""
    ss = np.random.SeedSequence(seed, spawn_key=tuple(int(k) for k in key))
    return int(ss.generate_state(1, np.uint32)[0])


def stream_block(seed: int, stream: int, block: int, dim: int) -> np.ndarray:
    """Block ``block`` of uniform stream ``stream``: shape (_BLOCK, dim), values in [0, 1)."""
    ss = np.random.SeedSequence(seed, spawn_key=(int(stream), int(block)))
    return np.random.Generator(np.random.PCG64(ss)).random((_BLOCK, dim))


def stream_draw(seed: int, stream: int, k: int, dim: int) -> np.ndarray:
    """Draw ``k`` of a uniform stream, shape (dim,), values in [0, 1)."""
    return stream_block(seed, stream, k // _BLOCK, dim)[k % _BLOCK]


def stream_draws(seed: int, stream: int, n: int, dim: int) -> np.ndarray:
    """The first ``n`` draws of a uniform stream, shape (n, dim), values in [0, 1)."""
    n_blocks = max(1, math.ceil(n / _BLOCK))
    blocks = [stream_block(seed, stream, b, dim) for b in range(n_blocks)]
    return np.concatenate(blocks)[:n]


def _is_value_type(value: Any) -> bool:
    """Whether ``tell`` takes ``value``'s type: an int, float or numpy number, not a bool."""
    return not isinstance(value, bool) and isinstance(value, int | float | np.number)


def _outside_box(x: np.ndarray) -> bool:
    """Whether any coordinate of ``x`` (any shape) lies outside [LOWER, UPPER] by more than
    ``SAME_POINT_TOL`` (closer ones are clipped in: a θ read back from a database)."""
    return bool(np.any(x < LOWER - SAME_POINT_TOL) or np.any(x > UPPER + SAME_POINT_TOL))


def used_mask(candidates: np.ndarray, used: np.ndarray) -> np.ndarray:
    """For candidates (k, dim) and used points (m, dim): bool (k,), True if within tolerance."""
    if used.shape[0] == 0 or candidates.shape[0] == 0:
        return np.zeros(candidates.shape[0], dtype=bool)
    diff = np.abs(candidates[:, None, :] - used[None, :, :]).max(axis=2)
    return (diff <= SAME_POINT_TOL).any(axis=1)


def first_unused_draw(seed: int, stream: int, dim: int, used: np.ndarray) -> np.ndarray:
    """First draw of uniform stream ``stream``, scaled to [-1, 1)^dim, not in ``used``."""
    block = 0
    while True:
        cand = LOWER + (UPPER - LOWER) * stream_block(seed, stream, block, dim)
        free = np.flatnonzero(~used_mask(cand, used))
        if free.size:
            return cand[free[0]]
        block += 1


def canonical_order(x: np.ndarray, y: np.ndarray | None = None) -> np.ndarray:
    """Indices sorting rows of ``x`` (n, dim) lexicographically, ties broken by ``y``."""
    if x.shape[0] == 0:
        return np.zeros(0, dtype=np.intp)
    keys: list[np.ndarray] = [] if y is None else [y]
    # np.lexsort sorts by the last key first, so column 0 goes last.
    keys += [x[:, j] for j in range(x.shape[1] - 1, -1, -1)]
    return np.lexsort(keys)


def _check_seed(seed: int) -> int:
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    return int(seed)


def _check_dim(dim: int) -> int:
    if isinstance(dim, bool) or not isinstance(dim, int | np.integer) or dim < 1:
        raise ValueError(f"dim must be a positive integer, got {dim!r}")
    return int(dim)


class Strategy(ABC):
    """Ask/tell optimiser over the box ``[-1, 1]^dim`` (module docstring: determinism).

    Contract:

    - ``ask(n)`` returns ``n`` points, each an ``np.ndarray`` float64 of shape ``(dim,)`` inside
      the bounds, distinct from each other, from every told point and from every pending point.
      The points become pending. Asking again before telling is allowed.
    - ``tell(theta, value)`` records a finished trial. ``value`` is in model space (lower is
      better) and must be finite: penalise failed trials first
      (``tuner.objectives.penalised_values``). ``theta`` need not have come from ``ask``; if it
      matches a pending point, that point stops being pending.
    - ``discard(theta)`` forgets a pending point that will never be told (a cancelled trial).
    - ``history`` is the list of told ``(theta, value)`` pairs in tell order; ``pending`` the
      pending points in ask order.
    - Proposals depend only on (seed, options, told pairs, pending points), so
      ``type(s).rebuild(seed, s.history, pending=s.pending, **options)`` behaves exactly like
      ``s`` from then on.

    Subclasses implement ``_propose``.
    """

    name: ClassVar[str] = ""

    def __init__(self, seed: int, dim: int = DEFAULT_DIM) -> None:
        self._seed = _check_seed(seed)
        self._dim = _check_dim(dim)
        self._told_x: list[np.ndarray] = []
        self._told_y: list[float] = []
        self._pending: list[np.ndarray] = []

    # -- public API -------------------------------------------------------------------------

    @property
    def seed(self) -> int:
        return self._seed

    @property
    def dim(self) -> int:
        return self._dim

    @property
    def bounds(self) -> np.ndarray:
        """Shape (dim, 2): ``[[-1, 1], ...]``."""
        return np.tile([LOWER, UPPER], (self._dim, 1)).astype(np.float64)

    @property
    def history(self) -> list[tuple[np.ndarray, float]]:
        """Told (theta (dim,), model value) pairs, in tell order (copies)."""
        return [(x.copy(), y) for x, y in zip(self._told_x, self._told_y, strict=True)]

    @property
    def pending(self) -> list[np.ndarray]:
        """Asked but not yet told points, in ask order (copies)."""
        return [p.copy() for p in self._pending]

    def ask(self, n: int = 1) -> list[np.ndarray]:
        """Propose ``n`` new points, each float64 of shape (dim,) in [-1, 1]^dim."""
        if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
            raise ValueError(f"ask(n) needs an integer n >= 1, got {n!r}")
        out: list[np.ndarray] = []
        for _ in range(int(n)):
            told_x, told_y, pend = self._canonical_state()
            theta = np.asarray(self._propose(told_x, told_y, pend), dtype=np.float64)
            theta = np.clip(theta.reshape(self._dim), LOWER, UPPER)
            used = np.concatenate([told_x, pend])
            if not np.all(np.isfinite(theta)) or used_mask(theta[None, :], used)[0]:
                # A model can re-propose a known point (e.g. the acquisition optimum sits on an
                # observation); replace it by a fresh uniform draw so batch points stay distinct.
                theta = first_unused_draw(self._seed, _DEDUP_STREAM, self._dim, used)
            self._pending.append(theta)
            out.append(theta.copy())
        return out

    def tell(self, theta: Sequence[float] | np.ndarray, value: float) -> None:
        """Record model-space ``value`` (finite, lower is better) for ``theta`` (dim,)."""
        x = self._check_theta(theta)
        if not _is_value_type(value):
            raise ValueError(f"value must be a finite float, got {value!r}")
        v = float(value)
        if not math.isfinite(v):
            raise ValueError(
                f"value must be finite, got {v!r}; give failed trials a penalty first "
                "(tuner.objectives.penalised_values)"
            )
        self._remove_pending(x)
        self._told_x.append(x)
        self._told_y.append(v)

    def discard(self, theta: Sequence[float] | np.ndarray) -> bool:
        """Forget pending point ``theta``; returns whether it was pending."""
        return self._remove_pending(self._check_theta(theta))

    @classmethod
    def rebuild(
        cls,
        seed: int,
        history: History,
        *,
        pending: Iterable[Sequence[float] | np.ndarray] = (),
        dim: int = DEFAULT_DIM,
        **options: Any,
    ) -> Strategy:
        """A strategy that has been told ``history`` and has ``pending`` outstanding."""
        strategy = cls(seed=seed, dim=dim, **options)
        pairs = list(history)
        told = strategy._checked_history(pairs)
        if told is None:
            # Something in it is invalid: tell pair by pair, so the error names it as tell does.
            for theta, value in pairs:
                strategy.tell(theta, value)
        else:
            strategy._told_x.extend(told[0])
            strategy._told_y.extend(told[1])
        for theta in pending:
            strategy._pending.append(strategy._check_theta(theta))
        return strategy

    # -- for subclasses ---------------------------------------------------------------------

    @abstractmethod
    def _propose(self, told_x: np.ndarray, told_y: np.ndarray, pending: np.ndarray) -> np.ndarray:
        """Next point, shape (dim,), from told_x (n, dim), told_y (n,), pending (m, dim).

        Rows arrive in canonical order; the result must depend on nothing but these arrays,
        the seed and the options. The base class clips it into the bounds and replaces it if
        it collides with a told or pending point.
        """

    # -- internals --------------------------------------------------------------------------

    def _canonical_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        d = self._dim
        tx = np.array(self._told_x, dtype=np.float64).reshape(-1, d)
        ty = np.array(self._told_y, dtype=np.float64)
        px = np.array(self._pending, dtype=np.float64).reshape(-1, d)
        ti = canonical_order(tx, ty)
        return tx[ti], ty[ti], px[canonical_order(px)]

    def _check_theta(self, theta: Sequence[float] | np.ndarray) -> np.ndarray:
        try:
            x = np.array(theta, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"theta must be a sequence of {self._dim} floats") from None
        if x.shape != (self._dim,):
            raise ValueError(f"theta must have shape ({self._dim},), got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError(f"theta must be finite, got {x.tolist()}")
        if _outside_box(x):
            raise ValueError(f"theta must lie in [{LOWER}, {UPPER}]^{self._dim}, got {x.tolist()}")
        return np.clip(x, LOWER, UPPER)

    def _checked_history(self, pairs: list[tuple[Sequence[float] | np.ndarray, float]]
                         ) -> tuple[list[np.ndarray], list[float]] | None:
        """``pairs`` checked as :meth:`tell` checks one, all at once: the thetas (dim,) clipped
        into the box and the values as floats, or None if any pair is invalid. The engine
        rebuilds a campaign's strategy from every trial before each refill, and one tell per
        trial was a tenth of its time under load (bench_load)."""
        if type(self).tell is not Strategy.tell:
            return None  # a subclass that tells differently is told one pair at a time
        if not pairs:
            return [], []
        values = [v for _, v in pairs]
        # a numpy complex passes tell's type check; one pair at a time, tell decides on it
        if any(not _is_value_type(v) or isinstance(v, np.complexfloating) for v in values):
            return None
        try:
            y = np.array(values, dtype=np.float64)
            x = np.array([theta for theta, _ in pairs], dtype=np.float64)
        except (TypeError, ValueError, OverflowError):
            return None  # ragged, not numbers, or too large
        if (x.shape != (len(pairs), self._dim) or not np.isfinite(x).all()
                or not np.isfinite(y).all() or _outside_box(x)):
            return None
        return list(np.clip(x, LOWER, UPPER)), y.tolist()

    def _remove_pending(self, x: np.ndarray) -> bool:
        for i, p in enumerate(self._pending):
            if np.abs(p - x).max() <= SAME_POINT_TOL:
                del self._pending[i]
                return True
        return False
