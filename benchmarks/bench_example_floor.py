"""The example's floor (issue 13): on ``examples/floor_vo/``, does a 30-trial APE campaign without
ground truth reach a validation SSE within 1.25x of a 30-trial SSE campaign (median of 3 seeds),
and do both beat the system file's current values?

    python benchmarks/bench_example_floor.py [--size 400] [--short] [--budget 30] [--seeds 3]
    python benchmarks/bench_example_floor.py --time-only [--size 400]   # s per execution
    # the two halves of each seed in two processes (--objectives ape / sse), same arguments

Bags: ``examples/floor_vo/make_bag.py`` records 3 tuning bags (seed 0, as the README's step 1)
and ``--validation-bags`` held-out bags (seed 100: other drives of the same floor, so the SSE
campaign's validation is not its training data). They are kept in ``--work`` and reused.

Each execution runs in-process the way the example's command backend does, minus the process
spawn and the bag reading (each bag's frames are read once with ``floor_vo.read_camera``):
``floor_vo.run`` writes ``odometry.tum`` to a fresh folder, and the command backend's own
functions read it (``tuner.formats``), differentiate the poses, put them on the filter clock,
run the AKF of ``floor_vo.toml`` and score (``CommandBackend._score``). Ground truth (the bag's
``run-XXX.tum``, read and differentiated at 10 Hz as ``--ground-truth-from`` would) is given to
the SSE campaign and the validations only: the APE campaign never sees it (its SSE is NaN). An
execution whose TUM holds the start pose only (the program never tracked) is scored as one
without observations, so its trial is dropped, as the paper and the in-process VO do.

Execution ``i`` of a trial replays tuning bag ``i mod 3`` (the README's ``seed mod 3``); a
program run on a bag is deterministic, so repeated (params, bag) pairs (integer parameters
collide) are computed once and counted. Campaigns: ``tuner.tuning.run_campaign``, gp-bo, 3
executions per trial, seeds 0..N-1 (APE and SSE campaigns share a seed). Validation: the
best trial's parameters on every held-out bag, mean SSE ((m/s)² + (rad/s)²). Prints JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples" / "floor_vo"))

import floor_vo  # the user's program, imported as a module
import make_bag

from perception.akf import run_akf
from perception.metrics import ExecutionMetrics, compute_metrics
from robot_agent import command as cmd
from tuner.formats import VelocityTrack
from tuner.system_file import load_system_file
from tuner.systems import Progress, System
from tuner.tuning import run_campaign

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "floor_vo"
SPEC = load_system_file(EXAMPLE / "floor_vo.toml")
FLOOR_RATIO = 1.25


@dataclass
class Bag:
    """One bag's frames in memory and its motion capture as body velocities (10 Hz)."""

    name: str
    stamps: list[int]
    frames: list[np.ndarray]
    m_per_px: float
    truth: VelocityTrack


def record_bags(folder: Path, runs: int, seed: int, size: int, short: bool) -> list[Path]:
    """The example's bags (made once, then reused)."""
    bags = sorted(p for p in folder.glob("run-*") if p.is_dir())
    if len(bags) < runs:
        args = ["--out", str(folder), "--runs", str(runs), "--seed", str(seed),
                "--size", str(size)] + (["--short"] if short else [])
        if folder.exists():
            raise SystemExit(f"{folder} holds {len(bags)} bags, not {runs}: remove it")
        if make_bag.main(args) != 0:
            raise SystemExit(f"make_bag.py {' '.join(args)} failed")
        bags = sorted(p for p in folder.glob("run-*") if p.is_dir())
    return bags[:runs]


def load_bag(path: Path) -> Bag:
    stamps, frames, k = floor_vo.read_camera(path, make_bag.CAMERA_TOPIC)
    poses = cmd._read_truth(path.with_name(path.name + ".tum"))
    return Bag(path.name, stamps, frames, 0.2 / float(k[0, 0]),  # floor_vo's --camera-height
               cmd._truth_velocity(poses, "planar"))


@dataclass
class Runner:
    """Executions of floor_vo scored by the command backend's path, memoised on (params, bag)."""

    backend: cmd.CommandBackend = field(
        default_factory=lambda: cmd.CommandBackend(SPEC, "true", contexts=["warehouse"]))
    memo: dict[tuple, dict[str, float]] = field(default_factory=dict)
    requested: int = 0
    seconds: float = 0.0
    cpu_seconds: float = 0.0

    def execute(self, bag: Bag, params: dict[str, int | float], truth: bool) -> dict[str, float]:
        self.requested += 1
        key = (bag.name, truth, tuple(sorted(params.items())))
        if key not in self.memo:
            began, cpu = time.perf_counter(), time.process_time()
            self.memo[key] = self._execute(bag, params, truth)
            self.seconds += time.perf_counter() - began
            self.cpu_seconds += time.process_time() - cpu
        return self.memo[key]

    def _execute(self, bag: Bag, params: dict[str, int | float], truth: bool) -> dict[str, float]:
        with tempfile.TemporaryDirectory(prefix="floor-vo-") as out:
            floor_vo.run(bag.stamps, bag.frames, bag.m_per_px, floor_vo.Params(**params),
                         Path(out))
            odometry = cmd._read_odometry(Path(out) / "odometry.tum", "planar")
        vel = cmd._checked(odometry, "planar", "odometry")
        if vel is None:  # the start pose only: an execution without observations
            return self._unobserved(bag)
        return self.backend._score(vel, bag.truth if truth else None, self.backend.akf)

    def _unobserved(self, bag: Bag) -> dict[str, float]:
        akf = self.backend.akf
        span = (bag.stamps[-1] - bag.stamps[0]) * 1e-9
        clock = np.arange(int(np.floor(span / akf.dt)) + 1) * akf.dt
        trace = run_akf(np.zeros((1, len(clock), 3)), np.zeros((1, len(clock)), bool), akf)
        return compute_metrics(clock, trace).row(0)

    @property
    def executed(self) -> int:
        return len(self.memo)


@dataclass
class FloorVO(System):
    """The example as an in-process system: execution ``i`` replays bag ``i mod len(bags)``."""

    bags: list[Bag]
    runner: Runner
    truth: bool

    def __post_init__(self) -> None:
        self.name, self.context, self.space = SPEC.name, "warehouse", SPEC.space
        self.has_ground_truth = self.truth

    def run(self, values: np.ndarray, executions: int, rng: np.random.Generator,
            progress: Progress | None = None) -> ExecutionMetrics:
        rows = [[self.runner.execute(self.bags[i % len(self.bags)], self.space.from_values(v),
                                     self.truth) for i in range(executions)]
                for v in np.atleast_2d(values)]
        return ExecutionMetrics(*(np.array([[r[f] for r in row] for row in rows])
                                  for f in ("sse", "ape", "sol", "aol", "n_obs")))


def validation_sse(runner: Runner, bags: list[Bag], params: dict[str, int | float]) -> float:
    return float(np.mean([runner.execute(b, params, truth=True)["sse"] for b in bags]))


def time_only(args: argparse.Namespace, work: Path) -> dict:
    """Seconds per execution at this size: the current values and uniform random θ."""
    bag = load_bag(record_bags(work / "tune", 1, 0, args.size, args.short)[0])
    runner = Runner()
    rng = np.random.default_rng(0)
    sets = [dict(SPEC.current)] + [SPEC.space.to_physical(t) for t in
                                   rng.uniform(-1, 1, (args.samples, SPEC.space.dim))]
    times, cpu = [], []
    for params in sets:
        began, c0 = time.perf_counter(), time.process_time()
        runner.execute(bag, params, truth=True)
        times.append(time.perf_counter() - began)
        cpu.append(time.process_time() - c0)
    return {"frames": len(bag.frames), "size": args.size,
            "seconds_per_execution": {"current": round(times[0], 2),
                                      "random_median": round(statistics.median(times[1:]), 2),
                                      "random_mean": round(float(np.mean(times[1:])), 2),
                                      "random_max": round(max(times[1:]), 2)},
            "cpu_seconds_per_execution": {"current": round(cpu[0], 2),
                                          "random_median": round(statistics.median(cpu[1:]), 2)}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, default=Path("out/bench-example-floor"),
                    help="bags are made here once and reused")
    ap.add_argument("--size", type=int, default=400, help="image side (make_bag --size)")
    ap.add_argument("--short", action="store_true", help="make_bag --short (1.7 s drives)")
    ap.add_argument("--budget", type=int, default=30)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--validation-bags", type=int, default=6)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--objectives", default="ape,sse",
                    help="ape,sse; one of them runs half of each seed (e.g. in two processes)")
    ap.add_argument("--time-only", action="store_true", help="only seconds per execution")
    ap.add_argument("--samples", type=int, default=6, help="--time-only: random θ timed")
    args = ap.parse_args()
    work = args.work / f"size{args.size}{'-short' if args.short else ''}"
    load = os.getloadavg()[0]
    machine = f"{platform.machine()}, {os.cpu_count()} cores"
    began = time.perf_counter()
    if args.time_only:
        result = time_only(args, work)
    else:
        result = campaigns(args, work)
    result.update(seconds=round(time.perf_counter() - began, 1), machine=machine,
                  load=f"{load:.1f} before, {os.getloadavg()[0]:.1f} after",
                  date=time.strftime("%Y-%m-%d"))
    print(json.dumps(result, indent=2))


def campaigns(args: argparse.Namespace, work: Path) -> dict:
    tune = [load_bag(p) for p in record_bags(work / "tune", 3, 0, args.size, args.short)]
    held = [load_bag(p) for p in record_bags(work / "validate", args.validation_bags, 100,
                                             args.size, args.short)]
    runner = Runner()
    current = validation_sse(runner, held, dict(SPEC.current))
    seeds = []
    objectives = [o for o in ("ape", "sse") if o in args.objectives.split(",")]
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        row: dict[str, object] = {"seed": seed}
        for objective in objectives:
            system = FloorVO(tune, runner, truth=objective == "sse")
            campaign = run_campaign(
                system, objective, "gp-bo", args.budget, 3, seed,
                progress=lambda done, total, best, o=objective, s=seed: print(
                    f"seed {s} {o}: trial {done}/{total}, best {best}, {runner.executed} "
                    f"runs, {time.strftime('%H:%M:%S')}", file=sys.stderr, flush=True))
            best = campaign.best()
            if best is None:
                raise SystemExit(f"seed {seed}: every {objective} trial was dropped")
            params = SPEC.space.to_physical(best.theta)
            row[objective] = {
                "validation_sse": validation_sse(runner, held, params),
                "params": params,
                "dropped": sum(r.dropped for r in campaign.records),
                "trial_value": best.metrics.get(objective),
            }
            print(json.dumps({"seed": seed, "objective": objective, **row[objective],  # type: ignore[dict-item]
                              "current_validation_sse": current}), file=sys.stderr, flush=True)
        if len(objectives) < 2:
            seeds.append(row)
            continue
        row["ratio"] = row["ape"]["validation_sse"] / row["sse"]["validation_sse"]  # type: ignore[index]
        seeds.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
    summary = {
        "bags": {"tune": len(tune), "validate": len(held), "frames": len(tune[0].frames),
                 "size": args.size, "short": args.short},
        "budget": args.budget, "executions_per_trial": 3, "current_validation_sse": current,
        "seeds": seeds,
        "executions": {"requested": runner.requested, "run": runner.executed,
                       "seconds_running": round(runner.seconds, 1),
                       "seconds_per_run": round(runner.seconds / max(1, runner.executed), 3),
                       "cpu_seconds_per_run": round(runner.cpu_seconds
                                                    / max(1, runner.executed), 3)},
    }
    if len(objectives) < 2:
        return summary
    ape = statistics.median(r["ape"]["validation_sse"] for r in seeds)  # type: ignore[index]
    sse = statistics.median(r["sse"]["validation_sse"] for r in seeds)  # type: ignore[index]
    return {
        **summary,
        "median_validation_sse": {"ape": ape, "sse": sse},
        "ratio_of_medians": ape / sse,
        "median_of_ratios": statistics.median(r["ratio"] for r in seeds),  # type: ignore[misc]
        "floor_1_25_met": ape <= FLOOR_RATIO * sse,
        "both_beat_current": ape < current and sse < current,
    }


if __name__ == "__main__":
    main()
