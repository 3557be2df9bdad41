"""Adaptive executions against the fixed policy: executions to reach its 30 × 10 quality.

The issue-16 floor: an adaptive policy reaches the median validation SSE of ``gp-bo`` fixed at
30 trials × 10 executions with at most 40 % of its executions (120), median of 5 seeds, on DN
and DNR+C. ``bench_peers.py`` measures the default adaptive policy among its peers; this
benchmark compares executions policies alone, all ``gp-bo`` by APE, on common random numbers
(trial i of every policy of a seed draws its executions from one generator, which a raced
trial keeps drawing from, as in ``bench_peers``), counting every execution, the first trial's
and every incumbent's included.

Each policy's best-so-far choice (the campaign's best trial by APE among the records that fit
in E executions) is validated on 50 fresh executions (``tuner.tuning.validate``, the same for
every θ of a seed) at each checkpoint E; "reach" is the first checkpoint whose median over
seeds is at or below the fixed policy's 30 × 10 median.

Run: ``.venv/bin/python benchmarks/bench_adaptive.py [--seeds 5] [--models DN,DNRC]
[--policies NAME,...] [--out DIR]`` (policies: ``POLICIES`` below). Outputs ``results.json``
and ``table.md`` in ``--out`` (default ``out/bench_adaptive``); progress on stderr.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from perception.sim import SensorModel
from tuner.campaign import Campaign
from tuner.systems import SimSystem
from tuner.tuning import best_so_far, executions_used, run_campaigns, validate

TARGET = "fixed 30×10"
#: name -> (trials, executions spec)
POLICIES: dict[str, tuple[int, Any]] = {
    TARGET: (30, 10),
    "fixed 60×2": (60, 2),
    "adaptive 2..10 worse": (60, {"policy": "adaptive", "min": 2, "max": 10}),
    "adaptive 1..10 worse": (80, {"policy": "adaptive", "min": 1, "max": 10}),
    "adaptive 1..10 decided": (60, {"policy": "adaptive", "min": 1, "max": 10,
                                    "race": "decided"}),
    "adaptive 2..10 decided": (60, {"policy": "adaptive", "min": 2, "max": 10,
                                    "race": "decided"}),
}
#: what the default run compares (the others were tried on seed 0, docs/BENCHMARKS.md)
DEFAULT: tuple[str, ...] = (TARGET, "adaptive 1..10 decided")
CHECKPOINTS: tuple[int, ...] = (40, 60, 80, 100, 120, 150, 200, 300)
VALIDATE_EXECUTIONS = 50
FIXED_EXECUTIONS = 300


def log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def _best_within(c: Campaign, executions: int) -> np.ndarray | None:
    """θ of the campaign's best record among those that fit in ``executions``."""
    used = np.cumsum([r.executions for r in c.records])
    k = int(np.searchsorted(used, executions, side="right"))
    if k < 1:
        return None
    i = best_so_far(c)[k - 1]
    return None if i is None else c.records[i].theta


def bench_model(model: str, seeds: list[int], names: list[str], base_seed: int
                ) -> dict[str, Any]:
    system = SimSystem(model=SensorModel.parse(model))
    m_index = ("DN", "DNR", "DNRC").index(model)
    runs: list[tuple[str, int, Campaign]] = []
    for s in seeds:
        for name in names:
            trials, spec = POLICIES[name]
            runs.append((name, s, Campaign("ape", "gp-bo", s, trials, system.space.dim,
                                           executions=spec)))

    def stream(seed: int, i: int) -> np.random.Generator:
        # bench_peers' streams: trial i of every policy of one seed runs the same executions.
        return np.random.default_rng(np.random.SeedSequence([base_seed, m_index, 1, seed, i]))

    t0 = time.perf_counter()
    rounds = 0

    def progress(done: int, total: int) -> None:
        nonlocal rounds
        rounds += 1
        if rounds % 10 == 0 or done == total:
            log(f"[{model}] round {rounds}: {done}/{total} trials, "
                f"{time.perf_counter() - t0:.0f} s")

    # run_campaigns gives a fixed-policy campaign its ``executions`` argument: one call per n
    # (adaptive campaigns race by their own policy and go with the first group).
    groups: dict[int, list[tuple[str, int, Campaign]]] = {}
    for r in runs:
        n = 0 if r[2].policy.adaptive else r[2].policy.max
        groups.setdefault(n, []).append(r)
    first = max(groups)
    groups[first] = groups[first] + groups.pop(0, [])
    for n, group in groups.items():
        run_campaigns(system, [c for *_, c in group], n, np.random.default_rng(0),
                      progress=progress,
                      trial_rng=lambda j, i, g=group: stream(g[j][1], i))
    tune_s = time.perf_counter() - t0
    cache: dict[tuple[int, bytes], float] = {}

    def val(seed: int, theta: np.ndarray | None) -> float | None:
        if theta is None:
            return None
        key = (seed, np.asarray(theta).tobytes())
        if key not in cache:
            cache[key] = validate(system, theta, VALIDATE_EXECUTIONS, seed).sse_mean
        return cache[key]

    results = []
    for name, s, c in runs:
        counts = [r.executions for r in c.records]
        results.append({
            "policy": name, "seed": s, "trials": len(c.records),
            "executions": executions_used(c), "counts": counts,
            # A campaign that ended within E executions chose with at most E: its final choice.
            "by_executions": {str(e): val(s, _best_within(c, e)) for e in CHECKPOINTS},
            "final": val(s, _best_within(c, executions_used(c))),
        })
    log(f"[{model}] tuned in {tune_s:.0f} s, validated {len(cache)} θ")
    return {"model": model, "results": results, "seconds": tune_s}


def _median(values: list[float | None]) -> float | None:
    v = [x for x in values if x is not None]
    return float(np.median(v)) if len(v) == len(values) and v else None


def _at(r: dict[str, Any], e: int) -> float | None:
    """Validation SSE of a campaign's choice after at most ``e`` executions (its final
    choice once it has ended within ``e``; None while it had not run ``e`` yet and its
    checkpoint is missing, as in results of an earlier version of this script)."""
    if str(e) in r["by_executions"]:
        return r["by_executions"][str(e)]
    return r["final"] if r["executions"] <= e else None


def summarise(model: dict[str, Any], names: list[str]) -> dict[str, Any]:
    rows = model["results"]
    fixed = [r for r in rows if r["policy"] == TARGET]
    target = _median([_at(r, FIXED_EXECUTIONS) for r in fixed])
    out: dict[str, Any] = {"target": target, "policies": {}}
    for name in names:
        mine = [r for r in rows if r["policy"] == name]
        curve = {e: _median([_at(r, e) for r in mine]) for e in CHECKPOINTS}
        reach = next((e for e in CHECKPOINTS if curve[e] is not None and target is not None
                      and curve[e] <= target), None)
        out["policies"][name] = {
            "curve": curve, "reach": reach,
            "executions_median": float(np.median([r["executions"] for r in mine])),
            "trials_median": float(np.median([r["trials"] for r in mine])),
            "final_median": _median([r["final"] for r in mine]),
        }
    return out


def markdown(summaries: dict[str, dict[str, Any]], seeds: list[int], seconds: float) -> str:
    unit = "(m/s)² + (rad/s)²"
    lines = [f"gp-bo by APE, median over seeds {seeds} of the best-so-far choice's validation "
             f"SSE ({VALIDATE_EXECUTIONS} fresh executions, {unit}) after E executions "
             "(every execution counted; a campaign that ended within E counts with its final "
             "choice, as in bench_peers).", "",
             "| model | policy | trials | executions | " + " | ".join(
                 f"E={e}" for e in CHECKPOINTS) + " | reaches fixed 30×10 at |",
             "|---|---|---|---|" + "---|" * len(CHECKPOINTS) + "---|"]
    for model, s in summaries.items():
        for name, p in s["policies"].items():
            reach = p["reach"]
            lines.append(
                f"| {model} | {name} | {p['trials_median']:.0f} | {p['executions_median']:.0f}"
                " | " + " | ".join("–" if p["curve"][e] is None else f"{p['curve'][e]:.3g}"
                                   for e in CHECKPOINTS) + " | "
                + ("not reached" if reach is None else
                   f"{reach} ({reach / FIXED_EXECUTIONS:.0%})") + " |")
    lines += ["", "Target (fixed 30×10 median): " + ", ".join(
        f"{m} {s['target']:.3g}" for m, s in summaries.items()), "",
        f"Total run time {seconds:.0f} s (tuning and validation)."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("out/bench_adaptive"))
    parser.add_argument("--models", default="DN,DNRC")
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--base-seed", type=int, default=0)
    parser.add_argument("--from-results", type=Path, nargs="+", metavar="JSON",
                        help="summarise earlier results.json files again instead of running")
    parser.add_argument("--policies", default=",".join(DEFAULT),
                        help=f"comma-separated, of {', '.join(POLICIES)}")
    args = parser.parse_args(argv)
    names = [n.strip() for n in args.policies.split(",") if n.strip()]
    unknown = [n for n in names if n not in POLICIES]
    if unknown:
        parser.error(f"unknown policies {unknown}; choose from {list(POLICIES)}")
    if TARGET not in names:
        names.insert(0, TARGET)
    seeds = list(range(args.seeds))
    models = [SensorModel.parse(m).value for m in args.models.split(",") if m.strip()]
    start = time.perf_counter()
    if args.from_results:
        done = [json.loads(p.read_text()) for p in args.from_results]
        raw = [m for d in done for m in d["raw"]]
        seeds, seconds = done[0]["seeds"], sum(d["seconds"] for d in done)
        names = list(dict.fromkeys(r["policy"] for m in raw for r in m["results"]))
    else:
        raw = [bench_model(m, seeds, names, args.base_seed) for m in models]
        seconds = time.perf_counter() - start
    summaries = {r["model"]: summarise(r, names) for r in raw}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(
        {"seeds": seeds, "models": models, "policies": {n: POLICIES[n] for n in names},
         "summary": summaries, "raw": raw, "seconds": seconds}, indent=1, default=str) + "\n")
    table = markdown(summaries, seeds, seconds)
    (args.out / "table.md").write_text(table)
    print(table)


if __name__ == "__main__":
    main()
