"""Optimisation strategies behind one ask/tell contract (``tuner.strategies.base.Strategy``).

The registry: :data:`STRATEGIES` maps each strategy's name to its class, as ``"module:Class"``
imported on first use (``gp-bo`` pulls in scikit-optimize, ~2 s, which ``random`` and
``paper`` users don't need). A new strategy is one module with a ``Strategy`` subclass plus
one line here. Use ``make_strategy(name, seed)`` for a fresh strategy and ``rebuild(name,
seed, history)`` to reconstruct one after a restart (``tuner.strategies.base`` explains the
determinism that makes rebuilds exact).
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from tuner.strategies.base import DEFAULT_DIM, History, Strategy

#: name -> "module:Class" of every strategy (the only list of them).
STRATEGIES: dict[str, str] = {
    "gp-bo": "tuner.strategies.gp_bo:GPBOStrategy",
    "random": "tuner.strategies.random_search:RandomStrategy",
    "paper": "tuner.strategies.paper:PaperStrategy",
}
STRATEGY_NAMES: tuple[str, ...] = tuple(STRATEGIES)

__all__ = ["STRATEGIES", "STRATEGY_NAMES", "Strategy", "make_strategy", "rebuild",
           "strategy_class"]


def strategy_class(name: str) -> type[Strategy]:
    """The class registered as ``name``; ValueError listing the choices otherwise."""
    path = STRATEGIES.get(name) if isinstance(name, str) else None
    if path is None:
        raise ValueError(f"unknown strategy {name!r}; choose one of {', '.join(STRATEGIES)}")
    module, _, attr = path.partition(":")
    cls = getattr(importlib.import_module(module), attr)
    if cls.name != name:
        raise AssertionError(f"{path} is registered as {name!r} but calls itself {cls.name!r}")
    return cls


def _check_options(cls: type[Strategy], options: dict[str, Any]) -> None:
    params = inspect.signature(cls.__init__).parameters
    accepted = [p for p in params if p not in ("self", "seed", "dim")]
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        raise ValueError(
            f"unknown option(s) for strategy {cls.name!r}: {', '.join(unknown)}; "
            f"accepted: {', '.join(accepted) or 'none'}"
        )


def make_strategy(name: str, seed: int, dim: int = DEFAULT_DIM, **options: Any) -> Strategy:
    """A fresh strategy ``name`` (one of :data:`STRATEGIES`) seeded with ``seed``."""
    cls = strategy_class(name)
    _check_options(cls, options)
    return cls(seed=seed, dim=dim, **options)


def rebuild(
    name: str,
    seed: int,
    history: History,
    *,
    pending: Iterable[Sequence[float] | np.ndarray] = (),
    dim: int = DEFAULT_DIM,
    **options: Any,
) -> Strategy:
    """Reconstruct strategy ``name`` from its seed, told history and (optional) pending points.

    Its next ``ask()`` equals that of the live strategy that was told the same pairs and has
    the same points pending (``tuner.strategies.base``).
    """
    cls = strategy_class(name)
    _check_options(cls, options)
    return cls.rebuild(seed, history, pending=pending, dim=dim, **options)


def takes_noise(name: str) -> bool:
    """Whether strategy ``name`` accepts per-point noise (``set_noise``: adaptive executions'
    trial noise, a campaign's prior points)."""
    return hasattr(strategy_class(name), "set_noise")
