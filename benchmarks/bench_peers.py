"""Fewer robot hours per good parameter set: the project's tuner against its peers (issue 16).

On simulated sensor models DN and DNRC (Sec. IV-A), 5 seeds, all methods tuning by APE (no
ground truth) on the same objective:

==============  ============================================  ======  ===========
method          optimiser                                     trials  executions
==============  ============================================  ======  ===========
gp-bo fixed     ``gp-bo`` (tuner.strategies.gp_bo)            30      10 each
gp-bo adaptive  ``gp-bo``, executions raced 2..10 (racing     60      2..10 each
                rule: ``tuner.executions``), noise to the GP
optuna-tpe      Optuna ``TPESampler(multivariate=True)``      30      10 each
optuna-cmaes    Optuna ``CmaEsSampler``                       30      10 each
random          ``random``                                    30      10 each
==============  ============================================  ======  ===========

Every campaign's choice (its best trial by APE) is validated by the mean SSE of 50 fresh
executions (``tuner.tuning.validate``, the same 50 for every θ of a seed) and reported as a
ratio to θ = 0 (the simulator's optimum) on the same executions. Trial i of every method of a
seed runs on the same executions (common random numbers, as in ``bench_tuning.py``): one
generator per (seed, trial), which an adaptive trial keeps drawing from when it is given more.

Figures:

1. validation SSE / SSE(θ = 0) at equal executions (300; adaptive: its best-so-far after at most
   300 executions);
2. executions the adaptive policy needs to reach the fixed policy's 30 × 10 median validation
   SSE (its best-so-far validated at execution checkpoints, median over seeds);
3. warm start across contexts: a DNRC ``gp-bo`` fixed campaign whose initial design opens with
   the 5 best θ of the same seed's DN campaign (``tuner.campaign.warm_thetas``) against the
   cold DNRC campaign, trials needed to reach the cold campaign's 30-trial median validation
   SSE. Both simulated models share their optimum θ = 0, which is the favourable case for a warm
   start (the real carpet → concrete VO case was too slow for 5 seeds on this machine).

Floors (issue 16): adaptive ≤ 40 % of the fixed policy's executions; gp-bo fixed ≤ 0.5 × Optuna
TPE's median validation SSE; warm start in fewer than 30 trials.

Outputs in ``--out`` (default ``out/bench_peers``): ``results.json`` and ``table.md`` (also
printed). Progress on stderr. Needs the ``bench`` extra (``pip install -e .[bench]``: optuna,
cmaes).

Run: ``.venv/bin/python benchmarks/bench_peers.py [--seeds 5] [--models DN,DNRC] [--out DIR]``
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from perception.sim import SensorModel
from tuner import objectives
from tuner.campaign import Campaign, warm_thetas
from tuner.systems import SimSystem
from tuner.tuning import best_so_far, executions_used, run_campaigns, trial_record, validate

EXECUTIONS = 10
TRIALS = 30
ADAPTIVE_TRIALS = 60
ADAPTIVE = {"policy": "adaptive", "min": 2, "max": 10}
VALIDATE_EXECUTIONS = 50
EXECUTION_CHECKPOINTS: tuple[int, ...] = (40, 60, 80, 100, 120, 150, 200, 250, 300)
TRIAL_CHECKPOINTS: tuple[int, ...] = (1, 2, 3, 5, 10, 15, 20, 25, 30)
#: warm-started variants (``--warm-only`` runs these with ``WARM_TRIALS`` trials): the 5 best θ
#: open the initial design; the DN campaign's trials as the GP's prior (``Campaign.prior``,
#: extra points with inflated noise); both
WARM_VARIANTS: tuple[str, ...] = ("gp-bo warm", "gp-bo warm prior", "gp-bo warm both")
WARM_TRIALS = 10
WARM_SIZE = 5
OPTUNA_METHODS: tuple[str, ...] = ("optuna-tpe", "optuna-cmaes")


def log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def _sampler(name: str, seed: int) -> Any:
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    if name == "optuna-tpe":
        return optuna.samplers.TPESampler(multivariate=True, seed=seed)
    return optuna.samplers.CmaEsSampler(seed=seed, warn_independent_sampling=False)


def run_optuna(system: SimSystem, names: list[str], seeds: list[int],
               trial_rng: Callable[[int, int], np.random.Generator]) -> list[Campaign]:
    """Optuna studies in lockstep (one ``system.run`` per round), recorded as campaigns.

    Each study minimises the same model value a campaign gives its strategy (log10 APE, a
    dropped trial at the campaign's penalty, ``tuner.objectives.penalised_values``).
    """
    import optuna

    studies, records = [], []
    for name in names:
        for s in seeds:
            studies.append((name, s, optuna.create_study(sampler=_sampler(name, s))))
            records.append(Campaign("ape", "random", s, TRIALS, system.space.dim))
    for i in range(TRIALS):
        trials = [st.ask() for _, _, st in studies]
        thetas = np.array([[t.suggest_float(n, -1.0, 1.0) for n in system.space.names]
                           for t in trials])
        streams = [trial_rng(s, i) for _, s, _ in studies]
        metrics = system.run(system.space.to_values(thetas), EXECUTIONS, streams)
        for k, ((_, _, st), c) in enumerate(zip(studies, records, strict=True)):
            c.tell(trial_record(thetas[k], metrics.trial(k)))
            st.tell(trials[k], c.model_values()[-1])
        if (i + 1) % 10 == 0:
            log(f"  optuna round {i + 1}/{TRIALS}")
    return records


def _best_at(c: Campaign, upto: int) -> np.ndarray | None:
    """θ of the best of the first ``upto`` records (None if all of them were bad)."""
    so_far = best_so_far(c)
    if upto < 1 or so_far[min(upto, len(so_far)) - 1] is None:
        return None
    return c.records[so_far[min(upto, len(so_far)) - 1]].theta


def _records_within(c: Campaign, executions: int) -> int:
    """How many leading records fit in ``executions``."""
    used = np.cumsum([r.executions for r in c.records])
    return int(np.searchsorted(used, executions, side="right"))


def bench_model(
    model: str, seeds: list[int], base_seed: int, warm_from: dict[int, Campaign] | None,
    warm_only: bool = False,
) -> tuple[dict[str, Any], dict[int, Campaign]]:
    """Every method × seed on one model; DN's fixed campaigns warm-start the later models.
    ``warm_only``: gp-bo fixed and the warm variants alone (``WARM_TRIALS`` trials each)."""
    system = SimSystem(model=SensorModel.parse(model))
    m_index = ("DN", "DNR", "DNRC").index(model)
    dim = system.space.dim
    runs: list[tuple[str, int, Campaign]] = []
    warm_trials = WARM_TRIALS if warm_only else TRIALS
    for s in seeds:
        runs.append(("gp-bo fixed", s, Campaign("ape", "gp-bo", s, TRIALS, dim)))
        if not warm_only:
            runs.append(("gp-bo adaptive", s, Campaign("ape", "gp-bo", s, ADAPTIVE_TRIALS, dim,
                                                       executions=ADAPTIVE)))
            runs.append(("random", s, Campaign("ape", "random", s, TRIALS, dim)))
        if warm_from is not None:
            warm = warm_thetas([warm_from[s]], WARM_SIZE)
            prior = list(warm_from[s].records)
            runs.append(("gp-bo warm", s, Campaign("ape", "gp-bo", s, warm_trials, dim,
                                                   warm_start=warm)))
            runs.append(("gp-bo warm prior", s, Campaign("ape", "gp-bo", s, warm_trials, dim,
                                                         prior=prior)))
            runs.append(("gp-bo warm both", s, Campaign("ape", "gp-bo", s, warm_trials, dim,
                                                        warm_start=warm, prior=prior)))

    def trial_rng(seed: int, i: int) -> np.random.Generator:
        # Common random numbers: trial i of every method of one seed runs the same executions.
        return np.random.default_rng(np.random.SeedSequence([base_seed, m_index, 1, seed, i]))

    t0 = time.perf_counter()
    rounds = 0

    def progress(done: int, total: int) -> None:
        nonlocal rounds
        rounds += 1
        if rounds % 10 == 0 or done == total:
            log(f"[{model}] round {rounds}: {done}/{total} trials, "
                f"{time.perf_counter() - t0:.0f} s")

    rng = np.random.default_rng(np.random.SeedSequence([base_seed, m_index, 9]))
    run_campaigns(system, [c for *_, c in runs], EXECUTIONS, rng,
                  batch=[TRIALS if name == "random" else 1 for name, *_ in runs],
                  progress=progress, trial_rng=lambda j, i: trial_rng(runs[j][1], i))
    ours_s = time.perf_counter() - t0
    t1 = time.perf_counter()
    if not warm_only:
        optuna_runs = run_optuna(system, list(OPTUNA_METHODS), seeds, trial_rng)
        runs += [(name, s, c) for (name, s), c in zip(
            [(n, s) for n in OPTUNA_METHODS for s in seeds], optuna_runs, strict=True)]
    optuna_s = time.perf_counter() - t1
    log(f"[{model}] tuned: ours {ours_s:.0f} s, optuna {optuna_s:.0f} s")

    # Every θ to validate: finals, execution checkpoints (adaptive), trial checkpoints.
    t2 = time.perf_counter()
    cache: dict[tuple[int, bytes], float] = {}

    def val(seed: int, theta: np.ndarray | None) -> float | None:
        if theta is None:
            return None
        key = (seed, np.asarray(theta).tobytes())
        if key not in cache:
            cache[key] = validate(system, theta, VALIDATE_EXECUTIONS, seed).sse_mean
        return cache[key]

    zero = {s: val(s, np.zeros(dim)) for s in seeds}
    results = []
    for name, s, c in runs:
        upto = _records_within(c, TRIALS * EXECUTIONS)
        entry: dict[str, Any] = {
            "method": name, "seed": s, "trials": len(c.trials),
            "executions": executions_used(c), "records_at_equal": upto,
            "executions_at_equal": executions_used(c, upto),
            "counts": [r.executions for r in c.records],
        }
        sse = val(s, _best_at(c, upto))
        entry["sse"] = sse
        entry["ratio"] = None if sse is None else sse / zero[s]
        if name == "gp-bo adaptive":
            entry["by_executions"] = {
                str(e): val(s, _best_at(c, _records_within(c, e))) for e in EXECUTION_CHECKPOINTS}
        if name == "gp-bo fixed" or name in WARM_VARIANTS:
            entry["by_trials"] = {str(k): val(s, _best_at(c, k)) for k in TRIAL_CHECKPOINTS
                                  if k <= c.budget}
        obj = objectives.Objective.APE
        best = c.best()
        entry["best_ape"] = None if best is None else best.raw(obj)
        results.append(entry)
    val_s = time.perf_counter() - t2
    log(f"[{model}] validated {len(cache)} θ in {val_s:.0f} s")
    fixed = {s: c for name, s, c in runs if name == "gp-bo fixed"}
    return {"model": model, "zero": {str(s): v for s, v in zero.items()}, "results": results,
            "seconds": {"ours": ours_s, "optuna": optuna_s, "validate": val_s}}, fixed


def _median(values: list[float | None]) -> float:
    v = [x for x in values if x is not None]
    return float(np.median(v)) if v else float("nan")


def summarise(models: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for m in models:
        rows = m["results"]
        methods = list(dict.fromkeys(r["method"] for r in rows))
        table = {}
        for name in methods:
            mine = [r for r in rows if r["method"] == name]
            table[name] = {
                "sse_median": _median([r["sse"] for r in mine]),
                "ratio_median": _median([r["ratio"] for r in mine]),
                "ratio_q25_q75": [float(np.percentile([r["ratio"] for r in mine], q))
                                  for q in (25, 75)],
                "executions_median": float(np.median([r["executions_at_equal"] for r in mine])),
                "trials_median": float(np.median([r["records_at_equal"] for r in mine])),
            }
        fixed_sse = table["gp-bo fixed"]["sse_median"]
        summary: dict[str, Any] = {"table": table, "fixed_sse_median": fixed_sse}
        adaptive = [r for r in rows if r["method"] == "gp-bo adaptive"]
        if adaptive:
            reach = None
            curve = {}
            for e in EXECUTION_CHECKPOINTS:
                curve[e] = _median([r["by_executions"][str(e)] for r in adaptive])
                if reach is None and curve[e] <= fixed_sse:
                    reach = e
            summary.update({
                "adaptive_curve": curve, "adaptive_reach_executions": reach,
                "gp_over_tpe": fixed_sse / table["optuna-tpe"]["sse_median"],
                "gp_over_cmaes": fixed_sse / table["optuna-cmaes"]["sse_median"],
                "adaptive_over_tpe": table["gp-bo adaptive"]["sse_median"]
                / table["optuna-tpe"]["sse_median"],
            })
        fixed = [r for r in rows if r["method"] == "gp-bo fixed"]
        cold30 = _median([r["by_trials"][str(TRIALS)] for r in fixed])
        for variant in WARM_VARIANTS:
            warm = [r for r in rows if r["method"] == variant]
            if not warm:
                continue
            ks = [k for k in TRIAL_CHECKPOINTS if str(k) in warm[0]["by_trials"]]
            wcurve = {k: _median([r["by_trials"][str(k)] for r in warm]) for k in ks}
            ccurve = {k: _median([r["by_trials"][str(k)] for r in fixed])
                      for k in TRIAL_CHECKPOINTS}
            summary.setdefault("warm", {})[variant] = {
                "curve": wcurve,
                "reach_trials": next((k for k in ks if wcurve[k] <= cold30), None)}
            summary.update(cold30=cold30, cold_curve=ccurve)
            if variant == "gp-bo warm":
                summary.update(warm_curve=wcurve,
                               warm_reach_trials=summary["warm"][variant]["reach_trials"])
        out[m["model"]] = summary
    return out


def markdown(summary: dict[str, Any], seeds: list[int], seconds: float) -> str:
    unit = "(m/s)² + (rad/s)²"
    lines = [f"All methods tune by APE; validation SSE ({VALIDATE_EXECUTIONS} fresh executions, "
             f"{unit}) of the choice after at most {TRIALS * EXECUTIONS} executions, median over "
             f"seeds {seeds}; ratio = SSE / SSE(θ = 0) on the same executions.", "",
             "| model | method | median trials | median executions | median SSE | "
             "ratio to θ=0 (median [IQR]) |", "|---|---|---|---|---|---|"]
    for model, s in summary.items():
        for name, row in s["table"].items():
            q25, q75 = row["ratio_q25_q75"]
            lines.append(f"| {model} | {name} | {row['trials_median']:.0f} | "
                         f"{row['executions_median']:.0f} | {row['sse_median']:.3g} | "
                         f"{row['ratio_median']:.3g} [{q25:.3g} – {q75:.3g}] |")
    lines += ["", "Adaptive executions: median best-so-far validation SSE by executions spent "
              f"({unit}); the fixed policy's 30 × 10 median is the target.", "",
              "| model | fixed 30×10 | " + " | ".join(f"{e}" for e in EXECUTION_CHECKPOINTS)
              + " | reached at |",
              "|---|---|" + "---|" * len(EXECUTION_CHECKPOINTS) + "---|"]
    for model, s in summary.items():
        if "adaptive_curve" not in s:
            continue
        reach = s["adaptive_reach_executions"]
        lines.append(f"| {model} | {s['fixed_sse_median']:.3g} | " + " | ".join(
            f"{s['adaptive_curve'][e]:.3g}" for e in EXECUTION_CHECKPOINTS) + " | "
            + ("not within 300" if reach is None else
               f"{reach} ({reach / (TRIALS * EXECUTIONS):.0%})") + " |")
    warm = {m: s for m, s in summary.items() if "warm" in s}
    if warm:
        lines += ["", "Warm start (DN → DNRC; design: the 5 best θ of the same seed's DN gp-bo "
                  "campaign open the initial design; prior: its 30 trials as GP points with "
                  "inflated noise): median best-so-far validation SSE by trials (– : not run).",
                  "", "| model | campaign | " + " | ".join(str(k) for k in TRIAL_CHECKPOINTS)
                  + " | reaches cold@30 at |", "|---|---|" + "---|" * len(TRIAL_CHECKPOINTS)
                  + "---|"]
        for model, s in warm.items():
            curves = [("cold", s["cold_curve"], TRIALS)] + [
                (name, w["curve"], w["reach_trials"]) for name, w in s["warm"].items()]
            for label, curve, reach in curves:
                lines.append(f"| {model} | {label} | " + " | ".join(
                    f"{curve[k]:.3g}" if k in curve else "–" for k in TRIAL_CHECKPOINTS)
                    + f" | {'not reached' if reach is None else reach} |")
    lines += ["", "Floors (medians over seeds):", "", "| model | check | value | limit | met |",
              "|---|---|---|---|---|"]
    for model, s in summary.items():
        for name, w in s.get("warm", {}).items():
            r = w["reach_trials"]
            lines.append(f"| {model} | {name}: trials to reach cold@30 | "
                         f"{'not reached' if r is None else r} | < 30 | "
                         f"{'yes' if r is not None and r < TRIALS else '**no**'} |")
        if "adaptive_curve" not in s:
            continue
        reach = s["adaptive_reach_executions"]
        frac = float("inf") if reach is None else reach / (TRIALS * EXECUTIONS)
        lines.append(f"| {model} | adaptive executions to reach fixed 30×10 / 300 | "
                     f"{'> 1' if reach is None else f'{frac:.2f}'} | 0.40 | "
                     f"{'yes' if frac <= 0.4 else '**no**'} |")
        lines.append(f"| {model} | gp-bo fixed / optuna-tpe (SSE) | {s['gp_over_tpe']:.3f} | 0.50 "
                     f"| {'yes' if s['gp_over_tpe'] <= 0.5 else '**no**'} |")
        lines.append(f"| {model} | gp-bo adaptive / optuna-tpe (SSE) | "
                     f"{s['adaptive_over_tpe']:.3f} | 0.50 | "
                     f"{'yes' if s['adaptive_over_tpe'] <= 0.5 else '**no**'} |")
        lines.append(f"| {model} | gp-bo fixed / optuna-cmaes (SSE) | {s['gp_over_cmaes']:.3f} "
                     f"| – | – |")
    lines += ["", f"Total run time {seconds:.0f} s."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("out/bench_peers"))
    parser.add_argument("--models", default="DN,DNRC", help="comma-separated; DN first warms "
                        "the others")
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--base-seed", type=int, default=0)
    parser.add_argument("--warm-only", action="store_true",
                        help="gp-bo fixed and the warm-start variants alone (no adaptive, "
                        "random or Optuna)")
    args = parser.parse_args(argv)
    seeds = list(range(args.seeds))
    models = [SensorModel.parse(m).value for m in args.models.split(",") if m.strip()]
    start = time.perf_counter()
    raw, source = [], None
    for m in models:
        res, fixed = bench_model(m, seeds, args.base_seed, source, args.warm_only)
        raw.append(res)
        source = source or fixed
    seconds = time.perf_counter() - start
    summary = summarise(raw)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(
        {"seeds": seeds, "models": models, "summary": summary, "raw": raw,
         "seconds": seconds}, indent=1, default=str) + "\n")
    table = markdown(summary, seeds, seconds)
    (args.out / "table.md").write_text(table)
    print(table)


if __name__ == "__main__":
    main()
