"""Speed of the paper's full protocol on the simulated robot, against a filterpy loop.

    python benchmarks/bench_study.py [--model DNRC] [--json]

Times ``run_study`` (100 + 30 trials × 10 executions of 6.14 s at 200 Hz = 1,300 executions,
1.6 M filter steps) and, on the same machine in the same run, the per-step cost of running
the same filter as a filterpy ``KalmanFilter`` loop (predict + update, adaptation off, which
only flatters filterpy), to quote the ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np
from filterpy.kalman import KalmanFilter

from perception.akf import AKFConfig
from perception.sim import SimRobot
from tuner.study import run_study
from tuner.systems import SimSystem


def filterpy_step_seconds(executions: int = 20, model: str = "DNRC") -> float:
    """Seconds per filter step of a plain filterpy loop over simulated executions."""
    robot = SimRobot(model=SimSystem(model=model).model)
    data = robot.simulate(np.random.default_rng(0).uniform(-1, 1, (executions, 6)),
                          np.random.default_rng(1))
    cfg = AKFConfig()
    steps = 0
    start = time.perf_counter()
    for b in range(executions):
        kf = KalmanFilter(dim_x=3, dim_z=3)
        kf.P *= cfg.p0
        kf.Q = np.diag(cfg.q_floor)
        kf.R *= cfg.r_init
        for k in range(data.t.size):
            kf.predict()
            if data.mask[b, k]:
                kf.update(data.obs[b, k])
            steps += 1
    return (time.perf_counter() - start) / steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="DNRC")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    times = []
    for i in range(args.repeats):
        result = run_study(SimSystem(model=args.model), seed=i)
        times.append(result.seconds)
    executions = result.per_execution.sse.size
    steps = executions * SimRobot().profile.time_grid().size
    ours = min(times) / steps
    theirs = filterpy_step_seconds(model=args.model)
    out = {
        "model": args.model,
        "study_seconds_min": round(min(times), 3),
        "study_seconds_all": [round(t, 3) for t in times],
        "executions": executions,
        "filter_steps": steps,
        "seconds_per_filter_step": ours,
        "filterpy_seconds_per_step": theirs,
        "speedup_vs_filterpy": round(theirs / ours, 1),
        "filterpy_projected_study_seconds": round(theirs * steps, 1),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "date": time.strftime("%Y-%m-%d"),
    }
    print(json.dumps(out, indent=None if args.json else 2))


if __name__ == "__main__":
    main()
