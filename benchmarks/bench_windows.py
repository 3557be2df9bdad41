"""Filter windows and acceleration bounds chosen from the data against the fixed filter.

    python benchmarks/bench_windows.py [--models DN,DNR,DNRC] [--lo clear,clutter]
                                       [--vo carpet,concrete] [--vo-trials 24]
                                       [--alpha 0.01] [--pilot-only]

Per study: ``tuner.windows.choose_filter`` picks W_Q = W_R from (10, 20, 40), then the scale
of the declared acceleration bound from (0.5, 1, 2, 4), each by the pooled AOL of 5 pilot
trials × 4 executions drawn with their own seed (100, not the study's; no ground truth
used), behind the evidence gate (``--alpha``, default 0.01: a candidate replaces the default
only when its per-execution AOL gain is significant in a paired one-sided t-test, Bonferroni;
``--alpha none`` takes the raw maximum). Then the study runs with the chosen and with the
fixed filter on the same executions: sim models the full protocol (seed 0), LO contexts 40
trials × 3 executions, VO contexts ``--vo-trials`` trials × 2 executions (seed 0). The VO/LO
pipelines run once per (execution, θ) for all filter variants (``MemoBackend``), so only the
filter is repeated. Prints the candidates' AOL (nats), p-values, the choice, and τ_APE
(against the exact-velocity SSE) and the exact-SSE rank of APE's first trial with both.
``--pilot-only``: the choice and its evidence only, no study.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np

from perception.odometry import MemoBackend
from tuner import analysis
from tuner.registry import make_system
from tuner.study import run_study
from tuner.systems import SimSystem
from tuner.windows import choose_filter


def ranking(system, **protocol) -> tuple[float, int]:
    """τ_APE against SSE over the kept trials, and the SSE rank (1 = best) of APE's first."""
    tm = run_study(system, seed=0, **protocol).trials
    keep = ~tm.dropped
    sse, ape = tm.sse[keep], tm.ape[keep]
    return analysis.kendall_tau(sse, ape), int((sse < sse[np.argmin(ape)]).sum()) + 1


def _fmt(d: dict, spec: str = ".3f") -> str:
    """The values of ``d`` in key order, as a table cell: AOL with ``.3f``, p-values ``.2g``."""
    return " / ".join(format(d[c], spec) for c in sorted(d))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default="DN,DNR,DNRC")
    ap.add_argument("--lo", default="clear,clutter")
    ap.add_argument("--vo", default="carpet,concrete")
    ap.add_argument("--vo-trials", type=int, default=24)
    ap.add_argument("--alpha", default="0.01", help="the evidence gate's level, or 'none'")
    ap.add_argument("--pilot-only", action="store_true")
    args = ap.parse_args()
    alpha = None if args.alpha == "none" else float(args.alpha)
    start = time.perf_counter()
    pilot = np.random.default_rng(100).uniform(-1, 1, (5, 6))
    studies = [(f"sim/{m}", SimSystem(model=m), {}) for m in args.models.split(",") if m]
    studies += [(f"lo/{c}", make_system("lo", c),
                 {"trials": 40, "local_trials": 0, "executions": 3})
                for c in args.lo.split(",") if c]
    studies += [(f"vo/{c}", make_system("vo", c),
                 {"trials": args.vo_trials, "local_trials": 0, "executions": 2})
                for c in args.vo.split(",") if c]
    print("| study | AOL at W = 10 / 20 / 40 (nats) | p (10 / 40) | W | AOL at bound ×0.5 / 1"
          " / 2 / 4 (nats) | p (×0.5 / 2 / 4) | bound | τ APE fixed | τ APE chosen"
          " | APE's first, SSE rank, fixed / chosen |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name, system, protocol in studies:
        t0 = time.perf_counter()
        if hasattr(system, "backend"):
            system = replace(system, backend=MemoBackend(system.backend))
        choice = choose_filter(system, pilot, 4, seed=100, alpha=alpha)
        row = (f"| {name} | {_fmt(choice.window_aol)} | {_fmt(choice.window_p, '.2g') or '–'} | "
               f"{choice.window} | {_fmt(choice.accel_aol)} | {_fmt(choice.accel_p, '.2g') or '–'}"
               f" | ×{choice.accel_scale:g}")
        if args.pilot_only:
            print(f"{row} | – | – | – |", flush=True)
            continue
        fixed, fixed_rank = ranking(system, **protocol)
        chosen, chosen_rank = (fixed, fixed_rank) if choice.akf == system.akf else ranking(
            replace(system, akf=choice.akf), **protocol)
        print(f"{row} | {fixed:.3f} | {chosen:.3f} | {fixed_rank} / {chosen_rank} |"
              f" ({time.perf_counter() - t0:.0f} s)", flush=True)
    print(f"({time.perf_counter() - start:.0f} s)")


if __name__ == "__main__":
    main()
