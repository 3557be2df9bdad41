"""What a larger ``parallel_trials`` costs gp-bo's tuning: batches of 1, 8 and 10 (issue 18).

A campaign's ``parallel_trials`` is BO's batch size: with P trials in flight, each θ is asked
knowing the results of all trials but the P - 1 still running. ``bench_load.py`` shows agents stop
waiting for refills once the campaigns' ``parallel_trials`` add up to twice the agents (README, "A
server and a fleet of agents"). This asks what that costs. Each run is a campaign of ``--trials``
trials on Hartmann-6 (noise-free, 6-D, minimum -3.32237), in lockstep as the benchmark's agents
run: ``ask(P)`` from everything told so far, then tell all P. Default ``gp-bo`` (its local model
above 150 points included), the same seeds for every P.

Reports per P, median over ``--seeds`` seeds: the best value found (the trial the campaign would
choose) after 100 trials and after all of them, as the gap to the minimum (lower is better;
Hartmann-6 is unitless), and how many trials the campaign needed to come within ``TARGET`` of
the minimum (the budget's worth, ``--trials``, if never). Prints a markdown table;
progress on stderr. Run: ``.venv/bin/python benchmarks/bench_batch_size.py [--trials 300]
[--seeds 3] [--batches 1,8,10] [--jobs 2]`` (about 10 minutes on 2 cores).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from datetime import UTC, datetime

import numpy as np

from tuner.strategies import make_strategy
from tuner.strategies.functions import HARTMANN6_MIN, hartmann6

EARLY = 100
#: A gap small enough to count as found: Hartmann-6's next local minimum is 0.12 above.
TARGET = 0.01


def run(batch: int, seed: int, trials: int) -> tuple[float, float, int]:
    """Gap of the best value to Hartmann-6's minimum after ``EARLY`` trials and at the end,
    and the trials it took to come within ``TARGET`` (``trials`` if it never did)."""
    s = make_strategy("gp-bo", seed)
    values: list[float] = []
    while len(values) < trials:
        thetas = s.ask(min(batch, trials - len(values)))
        for theta in thetas:
            value = float(hartmann6(theta))
            s.tell(theta, value)
            values.append(value)
    gaps = np.minimum.accumulate(np.array(values) - HARTMANN6_MIN)
    within = np.flatnonzero(gaps <= TARGET)
    return float(gaps[EARLY - 1]), float(gaps[-1]), int(within[0]) + 1 if len(within) else trials


def _job(args: tuple[int, int, int]) -> tuple[int, int, float, float, int, float]:
    batch, seed, trials = args
    t0 = time.perf_counter()
    early, final, reached = run(batch, seed, trials)
    return batch, seed, early, final, reached, time.perf_counter() - t0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=300)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--batches", default="1,8,10", help="comma-separated batch sizes")
    parser.add_argument("--jobs", type=int, default=2)
    args = parser.parse_args()
    try:
        batches = [int(b) for b in args.batches.split(",")]
    except ValueError:
        parser.error(f"--batches must be comma-separated integers, got {args.batches!r}")
    if min(batches) < 1 or args.trials <= EARLY or args.seeds < 1 or args.jobs < 1:
        parser.error(f"need batches >= 1, --trials > {EARLY}, --seeds >= 1, --jobs >= 1")
    jobs = [(b, seed, args.trials) for seed in range(args.seeds) for b in batches]
    results: dict[int, list[tuple[float, float, int]]] = {b: [] for b in batches}
    with ProcessPoolExecutor(args.jobs) as pool:
        for k, (b, seed, early, final, reached, took) in enumerate(pool.map(_job, jobs), 1):
            results[b].append((early, final, reached))
            print(f"[{k}/{len(jobs)}] batch {b}, seed {seed}: gap {early:.2e} after {EARLY}, "
                  f"{final:.2e} after {args.trials} trials, within {TARGET} after {reached} "
                  f"({took:.0f} s)", file=sys.stderr)
    print(f"date {datetime.now(UTC):%Y-%m-%d %H:%M} UTC, gp-bo on Hartmann-6, "
          f"{args.trials} trials, median over {args.seeds} seeds "
          "(gap = best value found - minimum, lower is better)\n")
    print(f"| batch (parallel_trials) | gap after {EARLY} | gap after {args.trials} "
          f"| trials to come within {TARGET}, median | per seed | ratio to batch {batches[0]} |")
    print("|---|---|---|---|---|---|")
    ref = statistics.median(r for *_, r in results[batches[0]])
    for b in batches:
        early = statistics.median(e for e, _, _ in results[b])
        final = statistics.median(f for _, f, _ in results[b])
        reached = statistics.median(r for *_, r in results[b])
        per_seed = ", ".join(str(r) for *_, r in results[b])
        print(f"| {b} | {early:.2e} | {final:.2e} | {reached:g} | {per_seed} "
              f"| ×{reached / ref:.2f} |")
    print(f"\n(a seed that never came within {TARGET} counts as {args.trials} trials)")


if __name__ == "__main__":
    np.seterr(all="ignore")
    main()
