"""Filter windows chosen from the data against the fixed W_Q = W_R = 20.

    python benchmarks/bench_windows.py [--models DN,DNR,DNRC] [--lo clear,clutter]
                                       [--alpha 0.01] [--pilot-only]

Per study: ``tuner.windows.choose_windows`` picks W from (10, 20, 40) by the pooled AOL of
5 pilot trials × 4 executions drawn with their own seed (100, not the study's; no ground
truth used), then the study runs with the chosen and with the fixed windows on the same
executions: sim models the full protocol (seed 0), LO contexts 40 trials × 3 executions
(seed 0). Prints the candidates' AOL (nats), the choice, and τ_APE (against mean SSE) with
both. ``--alpha``: the choice falls back to W = 20 unless the pilot's per-execution AOL
gain is significant (``tuner.windows``, paired one-sided t-test, Bonferroni); the p-values
are printed. ``--pilot-only``: the choice and its evidence only, no study.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np

from perception.akf import AKFConfig
from tuner import analysis
from tuner.registry import make_system
from tuner.study import run_study
from tuner.systems import SimSystem
from tuner.windows import choose_windows


def tau_ape(system, **protocol) -> float:
    tm = run_study(system, seed=0, **protocol).trials
    keep = ~tm.dropped
    return analysis.kendall_tau(tm.sse[keep], tm.ape[keep])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default="DN,DNR,DNRC")
    ap.add_argument("--lo", default="clear,clutter")
    ap.add_argument("--alpha", type=float, default=None)
    ap.add_argument("--pilot-only", action="store_true")
    args = ap.parse_args()
    start = time.perf_counter()
    pilot = np.random.default_rng(100).uniform(-1, 1, (5, 6))
    studies = [(f"sim/{m}", SimSystem(model=m), {}) for m in args.models.split(",") if m]
    studies += [(f"lo/{c}", make_system("lo", c),
                 {"trials": 40, "local_trials": 0, "executions": 3})
                for c in args.lo.split(",") if c]
    print("| study | AOL at W = 10 / 20 / 40 (nats) | p of the gain over 20 (10 / 40) | chosen W"
          " | τ APE fixed 20 | τ APE chosen |")
    print("|---|---|---|---|---|---|")
    for name, system, protocol in studies:
        p_values: dict[int, float] = {}
        w, scores = choose_windows(system, pilot, 4, seed=100, alpha=args.alpha,
                                   p_values=p_values)
        ps = " / ".join(f"{p_values[c]:.2g}" for c in sorted(p_values)) or "–"
        if args.pilot_only:
            aol = " / ".join(f"{scores[c]:.3f}" for c in sorted(scores))
            print(f"| {name} | {aol} | {ps} | {w} | – | – |", flush=True)
            continue
        fixed = tau_ape(system, **protocol)
        chosen = fixed if w == 20 else tau_ape(
            replace(system, akf=AKFConfig(window_q=w, window_r=w)), **protocol)
        aol = " / ".join(f"{scores[c]:.3f}" for c in sorted(scores))
        print(f"| {name} | {aol} | {ps} | {w} | {fixed:.3f} | {chosen:.3f} |", flush=True)
    print(f"({time.perf_counter() - start:.0f} s)")


if __name__ == "__main__":
    main()
