"""What one refill's strategy rebuild and ask cost the engine (issue 18).

Before each refill the engine rebuilds the campaign's strategy from every stored trial and asks
it (``tuner.campaign.ask_from_rows``). Under ``bench_load`` the per-pair ``tell`` checks of the
rebuild were about a tenth of the engine process's CPU, and scoring the best trial after every
θ (for a stop rule the campaign did not have) more than half of a random campaign's refill at
1,000 trials. Timed at 200 and 1,000 told points:

- ``rebuild``: ``Strategy.rebuild`` alone, in ms, checking the history at once against the
  pair-by-pair fallback it keeps for invalid histories (the code before the change), same run.
  The two must hold the same history (``same``).
- ``refill``: a whole random-strategy refill of 5 θ as the engine asks it, in ms. With
  ``--baseline CHECKOUT`` (e.g. a ``git worktree`` of an older commit) the same refill is timed
  in a subprocess running that checkout's code, in the same run.

Medians over ``--repeats`` runs. Prints a markdown table. Run:
``.venv/bin/python benchmarks/bench_rebuild.py [--repeats 30] [--baseline /tmp/old]``
(under a minute).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
from bench_command import median_ms

from tuner.campaign import AskRequest, ask_from_rows
from tuner.strategies import rebuild
from tuner.strategies.base import Strategy

DIM = 6


@contextmanager
def pair_by_pair() -> Iterator[None]:
    """Rebuild as before the change: every pair through ``tell``."""
    checked = Strategy._checked_history
    Strategy._checked_history = lambda self, pairs: None  # type: ignore[method-assign]
    try:
        yield
    finally:
        Strategy._checked_history = checked  # type: ignore[method-assign]


def request(n: int, rng: np.random.Generator) -> AskRequest:
    x = rng.uniform(-1, 1, (n, DIM))
    rows = [(list(map(float, t)), {"ape": float(np.sum(t**2)), "sse": None, "sol": None,
                                    "aol": None, "n_obs": 100}, False) for t in x]
    return AskRequest("ape", "random", 0, n + 100, DIM, rows=rows, pending=[], n=5)


SIZES = (200, 1000)


def refill_ms(repeats: int) -> dict[int, float]:
    """Median ms of one 5-θ refill of a random campaign at each of ``SIZES`` told points."""
    return {n: median_ms(lambda r=request(n, np.random.default_rng(n)): ask_from_rows(r), repeats)
            for n in SIZES}


def baseline_refill_ms(checkout: Path, repeats: int) -> dict[int, float]:
    """:func:`refill_ms` with the code of another checkout (a subprocess on its path)."""
    env = {**os.environ, "PYTHONPATH": str(checkout)}
    out = subprocess.run([sys.executable, __file__, "--refill-only", "--repeats", str(repeats)],
                         env=env, check=True, capture_output=True, text=True).stdout
    return {int(k): v for k, v in json.loads(out).items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--baseline", type=Path, default=None, metavar="CHECKOUT",
                        help="time the refill with this checkout's code too")
    parser.add_argument("--refill-only", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.repeats < 1:
        parser.error("--repeats must be >= 1")
    if args.baseline is not None and not (args.baseline / "tuner" / "campaign.py").is_file():
        parser.error(f"--baseline {args.baseline}: not a checkout of this project")
    if args.refill_only:
        print(json.dumps(refill_ms(args.repeats)))
        return
    rng = np.random.default_rng(0)
    print(f"date {datetime.now(UTC):%Y-%m-%d %H:%M} UTC, median of {args.repeats} runs\n")
    print("| told points | rebuild, pair by pair (ms) | rebuild, at once (ms) | ratio | same |")
    print("|---|---|---|---|---|")
    for n in SIZES:
        history = [(rng.uniform(-1, 1, DIM).tolist(), float(v)) for v in rng.normal(size=n)]
        with pair_by_pair():
            old = median_ms(lambda h=history: rebuild("random", 0, h), args.repeats)
            before = rebuild("random", 0, history).history
        new = median_ms(lambda h=history: rebuild("random", 0, h), args.repeats)
        after = rebuild("random", 0, history).history
        same = [(x.tolist(), y) for x, y in before] == [(x.tolist(), y) for x, y in after]
        print(f"| {n} | {old:.2f} | {new:.2f} | ×{old / new:.1f} | {same} |")
    now = refill_ms(args.repeats)
    then = baseline_refill_ms(args.baseline, args.repeats) if args.baseline else None
    print("\n| told points | refill, this checkout (ms) |"
          + (f" refill, {args.baseline} (ms) | ratio |" if then else ""))
    print("|---|---|" + ("---|---|" if then else ""))
    for n in SIZES:
        print(f"| {n} | {now[n]:.2f} |" + (f" {then[n]:.2f} | ×{then[n] / now[n]:.2f} |"
                                           if then else ""))


if __name__ == "__main__":
    main()
