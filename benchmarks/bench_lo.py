"""Throughput of the LO pipeline: scan registrations per second, end to end.

Replays recorded executions through :func:`perception.lo.pipeline.run_pipeline` (voxel filter,
Open3D ICP, sample-consensus rejector, velocity) and counts registrations — consecutive scan
pairs of one lidar, accepted or not — per wall-clock second. Parameters are the paper's clear
set from Table III clamped to Table I (``--params paper``, the default) or the mid-range point
θ = 0 (``--params mid``). Recording (ray casting) is not timed.
Prints JSON ``{"lo_scans_per_s": ..., ...}``.
Run: ``.venv/bin/python benchmarks/bench_lo.py [--context clear] [--params paper] [--repeats 3]``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

from perception.lo.backend import LOBackend
from perception.params import LO_SPACE
from perception.trajectory import MotionProfile

#: Table III 'clear', with 238 ICP iterations clamped to Table I's maximum of 100.
PAPER_CLEAR = {
    "voxel_width": 0.034,
    "icp_max_iterations": 100,
    "icp_max_corr_dist": 0.198,
    "icp_max_error": 0.076,
    "ransac_iterations": 93,
    "ransac_inlier_threshold": 0.71,
}


def measure_lo(
    context: str = "clear", params_name: str = "paper", executions: int = 3, repeats: int = 3
) -> dict[str, object]:
    """Record ``executions`` runs (untimed), then time their replay; median over repeats."""
    params = PAPER_CLEAR if params_name == "paper" else LO_SPACE.to_physical(np.zeros(6))
    backend = LOBackend(context)
    rng = np.random.default_rng(0)
    recordings = [backend.record(rng, MotionProfile()) for _ in range(executions)]
    # Each lidar's first scan has no predecessor; every later scan is one registration.
    registrations = sum(
        len(r.sensor_t) - len(np.unique(r.sensor["lidar"])) for r in recordings
    )
    backend.observe(recordings[0], params)  # warm-up (imports, Open3D thread pool)
    rates, accepted = [], 0
    for _ in range(repeats):
        start = time.perf_counter()
        accepted = sum(len(backend.observe(r, params)[0]) for r in recordings)
        rates.append(registrations / (time.perf_counter() - start))
    return {
        "lo_scans_per_s": round(statistics.median(rates), 1),
        "context": context,
        "params": params,
        "registrations": registrations,
        "accepted": accepted,
        "repeats": repeats,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--context", default="clear", choices=["clear", "clutter"])
    ap.add_argument("--params", default="paper", choices=["paper", "mid"])
    ap.add_argument("--executions", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    print(json.dumps(measure_lo(args.context, args.params, args.executions, args.repeats)))

if __name__ == "__main__":
    main()
