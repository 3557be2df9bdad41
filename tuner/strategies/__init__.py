"""Optimisation strategies: ``gp-bo``, ``random`` and ``paper`` behind one ask/tell contract.

Use ``make_strategy(name, seed)`` for a fresh strategy and ``rebuild(name, seed, history)`` to
reconstruct one after a restart (see ``tuner.strategies.base`` for the determinism design).
The concrete classes are imported lazily so that importing this package does not import
scikit-optimize.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from tuner.strategies.base import (
    DEFAULT_DIM,
    LOWER,
    SAME_POINT_TOL,
    STRATEGY_NAMES,
    UPPER,
    Strategy,
    make_strategy,
    rebuild,
    strategy_class,
)

if TYPE_CHECKING:
    from tuner.strategies.gp_bo import GPBOStrategy
    from tuner.strategies.paper import PaperStrategy
    from tuner.strategies.random_search import RandomStrategy

__all__ = [
    "DEFAULT_DIM",
    "LOWER",
    "SAME_POINT_TOL",
    "STRATEGY_NAMES",
    "UPPER",
    "GPBOStrategy",
    "PaperStrategy",
    "RandomStrategy",
    "Strategy",
    "make_strategy",
    "rebuild",
    "strategy_class",
]

_LAZY = {
    "GPBOStrategy": "tuner.strategies.gp_bo",
    "PaperStrategy": "tuner.strategies.paper",
    "RandomStrategy": "tuner.strategies.random_search",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
