"""Does ``gp-bo`` stay fast at 1,000 trials, and does its local model tune as well? (issue 18)

Two parts, each comparing the default ``gp-bo`` ("local": above ``LOCAL_THRESHOLD`` = 150 told
points it fits and searches a GP of the points nearest the incumbent) with the same strategy
forced to the exact model everywhere (``local_threshold=None``), in the same run:

1. **Latency**: seconds for one proposal as the service makes it (rebuild from the told history,
   then ``ask()``) at 30, 100, 300 and 1,000 told points of Hartmann-6 on uniform random points,
   median over ``--repeats`` histories; ratio = exact / local. At 30 and 100 the two must propose
   the same point (``same point``): at or below the threshold they run the same code.
2. **Quality**: per model and seed one default campaign runs to ``--branch`` trials (270), then
   branches into a local and an exact arm that each run on to ``--trials`` (300), so the arms
   differ only in how they propose at 270-300 told points (an exact campaign all the way to
   1,000 trials would take hours). Simulator (``SimSystem``, DN and DNRC, a short execution
   profile of 3.1 s instead of 6.1 s, 10 executions per trial, objective APE, common random
   numbers: trial i of both arms sees the same executions): the validation SSE ((m/s)² +
   (rad/s)², 50 fresh executions) of each arm's best trial by APE, and the median SSE of the
   arm's own 30 proposals (20 executions each, also common). Hartmann-6 (noise-free, so every
   improvement counts): best value, and median value of the proposals. Medians over
   ``--seeds`` seeds; ratio = median over seeds of local / exact. ``--branch 990 --trials 1000``
   asks the same question at 1,000 trials (slow: about 9 s per exact proposal).

Prints a markdown table (also ``--out``/table.md, raw figures in results.json); progress on
stderr. Run: ``.venv/bin/python benchmarks/bench_gp_scaling.py [--repeats 3] [--seeds 3]
[--branch 270] [--trials 300] [--models DN,DNRC,Hartmann-6] [--jobs 2] [--skip-latency]
[--skip-quality] [--out out/bench_gp_scaling]`` (a few minutes per part on a quiet machine).
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from perception.sim import SensorModel, SimRobot
from perception.trajectory import MotionProfile
from tuner.campaign import Campaign
from tuner.strategies import make_strategy, rebuild
from tuner.strategies.functions import hartmann6
from tuner.strategies.gp_bo import LOCAL_THRESHOLD
from tuner.systems import SimSystem
from tuner.tuning import run_campaigns, validate

LATENCY_POINTS: tuple[int, ...] = (30, 100, 300, 1000)
MODELS: tuple[str, ...] = ("DN", "DNRC")
EXECUTIONS = 10
VALIDATE_EXECUTIONS = 50
PROPOSAL_EXECUTIONS = 20
OBJECTIVE = "ape"
EXACT: dict[str, Any] = {"local_threshold": None}
#: "local" is the default strategy (its local model as configured today); "bounds" and
#: "neighbours" force one trust region each (``gp_bo.LOCAL_REGIONS``); "exact" never goes local.
ARMS: tuple[tuple[str, dict[str, Any]], ...] = (
    ("local", {}), ("bounds", {"local_region": "bounds"}),
    ("neighbours", {"local_region": "neighbours"}), ("exact", EXACT))
SHORT_PROFILE = MotionProfile(stationary_s=0.5, forward_distance=0.5, turn_angle=math.pi / 2)

def log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def proposal(n: int, seed: int, options: dict[str, Any]) -> tuple[float, float, np.ndarray]:
    """(wall s, CPU s, θ) of rebuild + ask() after n told uniform points of Hartmann-6.

    The CPU time is what the proposal would take alone on a quiet core (BLAS runs on one
    thread inside a proposal); the wall time includes waiting for a core on a shared machine.
    """
    xs = np.random.default_rng(seed).uniform(-1.0, 1.0, size=(n, 6))
    history = [(x, hartmann6(x)) for x in xs]
    t0, c0 = time.perf_counter(), time.process_time()
    theta = rebuild("gp-bo", seed, history, **options).ask()[0]
    return time.perf_counter() - t0, time.process_time() - c0, theta


def latency(repeats: int) -> list[dict[str, Any]]:
    rows = []
    for n in LATENCY_POINTS:
        local, exact, local_cpu, exact_cpu, same = [], [], [], [], True
        for seed in range(repeats):
            t_local, c_local, th_local = proposal(n, seed, {})
            t_exact, c_exact, th_exact = proposal(n, seed, EXACT)
            local.append(t_local)
            exact.append(t_exact)
            local_cpu.append(c_local)
            exact_cpu.append(c_exact)
            same = same and bool(np.array_equal(th_local, th_exact))
        row = {"told": n, "local_s": statistics.median(local), "exact_s": statistics.median(exact),
               "local_cpu_s": statistics.median(local_cpu),
               "exact_cpu_s": statistics.median(exact_cpu),
               "local_max_s": max(local), "same_point": same}
        row["ratio"] = row["exact_s"] / row["local_s"]
        row["cpu_ratio"] = row["exact_cpu_s"] / row["local_cpu_s"]
        log(f"latency at {n}: local {row['local_s']:.3f} s ({row['local_cpu_s']:.3f} CPU), "
            f"exact {row['exact_s']:.3f} s ({row['exact_cpu_s']:.3f} CPU)")
        rows.append(row)
    return rows


def hartmann_seed(seed: int, branch: int, trials: int) -> dict[str, Any]:
    """Best Hartmann-6 value of both arms after a shared default run to ``branch`` evaluations.

    Noise-free, so every improvement counts (on the simulator the best trial by APE is often a
    lucky draw that later trials, however good, do not beat).
    """
    t0 = time.perf_counter()
    shared = make_strategy("gp-bo", seed)
    for _ in range(branch):
        theta = shared.ask()[0]
        shared.tell(theta, hartmann6(theta))
    out: dict[str, Any] = {"model": "Hartmann-6", "seed": seed}
    for name, opts in ARMS:
        s = rebuild("gp-bo", seed, shared.history, **opts)
        values = [v for _, v in shared.history]
        while len(values) < trials:
            theta = s.ask()[0]
            values.append(hartmann6(theta))
            s.tell(theta, values[-1])
        out[f"best_{name}"] = min(values)
        out[f"proposals_{name}"] = float(np.median(values[branch:]))
    log(f"[Hartmann-6 seed {seed}] {trials} trials in {time.perf_counter() - t0:.0f} s")
    return out


def _system(model: str) -> SimSystem:
    m = SensorModel.parse(model)
    return SimSystem(model=m, robot=SimRobot(model=m, profile=SHORT_PROFILE))


def sim_seed(model: str, seed: int, branch: int, trials: int) -> dict[str, Any]:
    """Both arms of one (model, seed) after a shared default campaign of ``branch`` trials."""
    system = _system(model)
    m_index = MODELS.index(model)

    def trial_rng(_: int, i: int) -> np.random.Generator:
        # Common random numbers: trial i of both arms runs the same executions.
        return np.random.default_rng(np.random.SeedSequence([m_index, seed, 1, i]))

    def run(campaigns: list[Campaign]) -> None:
        run_campaigns(system, campaigns, EXECUTIONS, np.random.default_rng(0),
                      trial_rng=trial_rng)

    t0 = time.perf_counter()
    prefix = Campaign(OBJECTIVE, "gp-bo", seed, branch, 6)
    run([prefix])
    arms = {name: Campaign(OBJECTIVE, "gp-bo", seed, trials, 6, records=list(prefix.records),
                           strategy_options=opts) for name, opts in ARMS}
    run(list(arms.values()))
    out: dict[str, Any] = {"model": model, "seed": seed}
    for name, c in arms.items():
        best = c.best()
        out[f"best_{name}"] = validate(system, best.theta, VALIDATE_EXECUTIONS, seed).sse_mean
        # Where the arm sampled after the branch: every proposal validated on the same
        # PROPOSAL_EXECUTIONS (common random numbers across arms, by trial index).
        thetas = np.array([r.theta for r in c.records[branch:]])
        rngs = [np.random.default_rng(np.random.SeedSequence([m_index, seed, 4, i]))
                for i in range(branch, trials)]
        sse = np.asarray(system.run(thetas, PROPOSAL_EXECUTIONS, rngs).sse).mean(axis=1)
        out[f"proposals_{name}"] = float(np.median(sse))
    log(f"[{model} seed {seed}] {trials} trials in {time.perf_counter() - t0:.0f} s")
    return out


def _unit(job: tuple[str, int, int, int]) -> dict[str, Any]:
    model, seed, branch, trials = job
    if model == "Hartmann-6":
        return hartmann_seed(seed, branch, trials)
    return sim_seed(model, seed, branch, trials)


def summarise(runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per model: medians over seeds of each arm's best and proposals, and of arm / exact."""
    rows = []
    names = [n for n, _ in ARMS]
    for model in [*MODELS, "Hartmann-6"]:
        mine = [r for r in runs if r["model"] == model]
        for what in ("best", "proposals"):
            if not mine:
                continue
            ex = [r[f"{what}_exact"] for r in mine]
            row: dict[str, Any] = {"model": model, "what": what, "seeds": len(mine)}
            for name in names:
                vals = [r[f"{what}_{name}"] for r in mine]
                row[name] = statistics.median(vals)
                if name == "exact":
                    continue
                row[f"{name}_wins"] = sum(a <= b for a, b in zip(vals, ex, strict=True))
                if model != "Hartmann-6":  # SSE > 0: a ratio means something
                    row[f"{name}_ratio"] = statistics.median(
                        a / b for a, b in zip(vals, ex, strict=True))
            rows.append(row)
    return rows


def markdown(lat: list[dict[str, Any]], qual: list[dict[str, Any]], repeats: int,
             branch: int, trials: int) -> str:
    lines = []
    if lat:
        lines += [f"Proposal latency (rebuild + ask), median of {repeats} Hartmann-6 histories; "
                  f"wall and CPU seconds (load average {os.getloadavg()[0]:.1f} at the end):",
                  "", "| told | local wall (s) | exact wall (s) | exact / local | local CPU (s) "
                  "| exact CPU (s) | exact / local (CPU) | local max wall (s) | same point |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for r in lat:
            lines.append(f"| {r['told']} | {r['local_s']:.3f} | {r['exact_s']:.3f} | "
                         f"{r['ratio']:.1f} | {r['local_cpu_s']:.3f} | {r['exact_cpu_s']:.3f} | "
                         f"{r['cpu_ratio']:.1f} | {r['local_max_s']:.3f} | "
                         f"{'yes' if r['same_point'] else 'no'} |")
    if qual:
        lines += ["", f"Quality: shared default run to {branch} trials, then each arm to "
                  f"{trials}. Simulator: validation SSE ((m/s)² + (rad/s)²) of the best trial by "
                  f"APE ({VALIDATE_EXECUTIONS} executions) and median SSE of the arm's own "
                  f"proposals ({PROPOSAL_EXECUTIONS} executions each); Hartmann-6: best value "
                  "and median value of the proposals. Medians over seeds:", "",
                  "| model | what | seeds | " + " | ".join(n for n, _ in ARMS) + " | "
                  + " | ".join(f"{n} / exact, ≤ exact" for n, _ in ARMS if n != "exact") + " |",
                  "|---|---|---|" + "---|" * (2 * len(ARMS) - 1)]
        for r in qual:
            cells = [f"{r[n]:.4g}" for n, _ in ARMS]
            cells += [(f"{r[n + '_ratio']:.3f}" if n + "_ratio" in r else "–")
                      + f", {r[n + '_wins']}/{r['seeds']}" for n, _ in ARMS if n != "exact"]
            lines.append(f"| {r['model']} | {r['what']} | {r['seeds']} | " + " | ".join(cells)
                         + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="latency histories per size")
    parser.add_argument("--seeds", type=int, default=3, help="quality seeds per model")
    parser.add_argument("--branch", type=int, default=270, help="shared trials")
    parser.add_argument("--trials", type=int, default=300, help="trials per arm in all")
    parser.add_argument("--models", default=",".join([*MODELS, "Hartmann-6"]))
    parser.add_argument("--jobs", type=int, default=2, help="quality runs in parallel")
    parser.add_argument("--skip-quality", action="store_true")
    parser.add_argument("--skip-latency", action="store_true")
    parser.add_argument("--out", type=Path, default=Path("out/bench_gp_scaling"))
    args = parser.parse_args(argv)
    if not LOCAL_THRESHOLD <= args.branch < args.trials:
        parser.error(f"need {LOCAL_THRESHOLD} <= --branch < --trials")
    models = [m.strip() for m in args.models.split(",") if m.strip()]
    for m in models:
        if m not in (*MODELS, "Hartmann-6"):
            parser.error(f"unknown model {m!r}; choose from {', '.join(MODELS)}, Hartmann-6")
    start = time.perf_counter()
    make_strategy("gp-bo", 0).ask()  # import and warm up scikit-optimize outside the timing
    lat = [] if args.skip_latency else latency(args.repeats)
    runs: list[dict[str, Any]] = []
    if not args.skip_quality:
        jobs = [(m, s, args.branch, args.trials) for m in models for s in range(args.seeds)]
        with multiprocessing.get_context("spawn").Pool(args.jobs) as pool:
            # One line per finished run, so that an interrupted run still leaves its figures.
            for run in pool.imap_unordered(_unit, jobs):
                log(json.dumps(run))
                runs.append(run)
        runs.sort(key=lambda r: ([*MODELS, "Hartmann-6"].index(r["model"]), r["seed"]))
    qual = summarise(runs)
    table = markdown(lat, qual, args.repeats, args.branch, args.trials)
    seconds = time.perf_counter() - start
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(
        {"latency": lat, "quality": qual, "runs": runs, "branch": args.branch,
         "trials": args.trials, "seconds": seconds}, indent=1) + "\n")
    (args.out / "table.md").write_text(table)
    print(table)
    log(f"total {seconds:.0f} s")


if __name__ == "__main__":
    main()
