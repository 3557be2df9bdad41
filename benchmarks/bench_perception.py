"""Perception speed in one run: VO pipeline, VO renderer and LO registrations per second.

    python benchmarks/bench_perception.py [--json] [--repeats 3]

VO: track + estimate + AKF step per frame at the paper's carpet parameters (Table III), without
the renderer a real robot does not have (:mod:`bench_vo`); the renderer's own rate beside it.
LO: scan registrations per second at the paper's clear parameters (:mod:`bench_lo`). Floors
(issue 5): VO ≥ 200 frames/s (the camera's rate), LO ≥ 100 registrations/s.
With ``--json`` prints ``{"vo_frames_per_s": …, "vo_render_frames_per_s": …,
"lo_scans_per_s": …}`` and nothing else; without, a short table with the machine's load.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_lo import measure_lo
from bench_vo import measure_vo

#: The floors of issue 5 (frames/s, frames/s, registrations/s); the renderer has none.
FLOORS = {"vo_frames_per_s": 200.0, "lo_scans_per_s": 100.0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print the three rates as JSON only")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    load_before = os.getloadavg()[0]
    vo = measure_vo(args.repeats)
    lo = measure_lo(repeats=args.repeats)
    result = {
        "vo_frames_per_s": vo["vo_frames_per_s"],
        "vo_render_frames_per_s": vo["vo_render_frames_per_s"],
        "lo_scans_per_s": lo["lo_scans_per_s"],
    }
    if args.json:
        print(json.dumps(result))
        return
    print(f"load average (1 min) {load_before:.2f} before, {os.getloadavg()[0]:.2f} after; "
          f"{os.cpu_count()} cpus")
    for key, value in result.items():
        floor = FLOORS.get(key)
        verdict = ""
        if floor is not None:
            verdict = f"  floor {floor:g}: {'met' if value >= floor else 'NOT met'}"
        print(f"{key:24s} {value:8.1f}{verdict}")


if __name__ == "__main__":
    main()
