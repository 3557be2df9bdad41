"""Replay VO speed: frames/s of the built-in VO replaying an imported bag, against the built-in
simulated VO in the same run.

    python benchmarks/bench_replay.py [--repeats 3]

The bag is the one of ``bench_bag_import`` (the simulated downward camera over the paper's
6.14 s profile: 1,229 mono8 frames of 400×400 at 200 Hz, camera_info, 200 Hz mocap; rosbag2
sqlite3), imported with ``tuner.formats.recordings.import_bag`` as ``apetune record import``
does and saved and loaded as an npz (context ``warehouse``). Then per repeat, interleaved so a
shared machine's load drifts over both alike, one execution of each at the paper's carpet
parameters (Table III), each through its agent backend (pipeline, AKF, metrics):

* **replay** — ``ReplayBackend`` (``apetune agent --robot replay``) on the imported recording;
* **simulated** — ``SystemBackend('vo', 'carpet')`` (``apetune agent --robot vo``) with a new
  seed each time, so it renders a fresh execution as a simulated robot does;
* the pipeline alone (``VOBackend.observe``) on the replayed and on a simulated recording, to
  show where the difference is (the renderer).

Prints JSON: frames/s (medians) by the wall clock and per CPU second of this process, the
ratios replay / simulated, and the machine's load.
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
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_bag_import import image_bag

from perception.recording import Recording
from perception.trajectory import MotionProfile
from perception.vo.backend import VOBackend
from robot_agent.backends import ReplayBackend, SystemBackend
from tuner.formats.recordings import Calibration, import_bag

#: The paper's carpet column of Table III where it gives one (as bench_command, bench_vo).
PARAMS: dict[str, int | float] = {
    "grid_dim": 20, "lk_min_eps": 0.283, "lk_window": 21, "lk_pyramid": 3,
    "lk_max_error": 7.5, "ransac_max_error": 0.01,
}


def imported_recording(folder: Path) -> tuple[Recording, float]:
    """The bench's image bag, imported and saved/loaded as an npz; and the bag's size in MB."""
    bag = folder / "camera"
    image_bag(bag, "sqlite3")
    # image_bag writes fx = 0.25 m / (m per px): a camera 0.25 m above the floor
    rec = import_bag(bag, camera="/cam/image_raw", mocap="/mocap",
                     calibration=Calibration(camera_height_m=0.25), context="warehouse")
    path = rec.save(folder / "warehouse-000.npz")
    mb = sum(p.stat().st_size for p in bag.rglob("*") if p.is_file()) / 1e6
    return Recording.load(path), mb


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="bench-replay-") as tmp:
        rec, bag_mb = imported_recording(Path(tmp))
    frames = len(rec.sensor_t)
    replay = ReplayBackend([rec])
    simulated = SystemBackend("vo", "carpet")
    pipeline = VOBackend("carpet")
    sim_rec = pipeline.record(np.random.default_rng(0), MotionProfile())
    theta = [0.0] * 6
    runs = {
        "replay": lambda seed: replay.run_execution(PARAMS, theta, seed, system="vo",
                                                    context="warehouse"),
        # a new seed each time: a fresh simulated execution, rendered (not the cached one)
        "simulated": lambda seed: simulated.run_execution(PARAMS, theta, 1000 + seed,
                                                          system="vo", context="carpet"),
        "replay_pipeline": lambda seed: pipeline.observe(rec, PARAMS),
        "simulated_pipeline": lambda seed: pipeline.observe(sim_rec, PARAMS),
    }
    warm = args.repeats  # a seed of its own: the timed simulated executions render afresh
    metrics = {name: fn(warm) for name, fn in runs.items() if "pipeline" not in name}
    samples: dict[str, list[float]] = {name: [] for name in runs}
    cpu: dict[str, list[float]] = {name: [] for name in runs}
    for k in range(args.repeats):
        for name, fn in runs.items():
            began, c0 = time.perf_counter(), time.process_time()
            fn(k)
            samples[name].append(time.perf_counter() - began)
            cpu[name].append(time.process_time() - c0)
    rates = {name: round(frames / statistics.median(s), 1) for name, s in samples.items()}
    # CPU seconds of this process (OpenCV's threads included): on a machine shared by many
    # processes the wall clock mostly measures the others
    cpu_rates = {name: round(frames / statistics.median(s), 1) for name, s in cpu.items()}
    print(json.dumps({
        "frames": frames,
        "bag_mb": round(bag_mb, 1),
        "frames_per_s": rates,
        "ratio_replay_to_simulated": round(rates["replay"] / rates["simulated"], 2),
        "ratio_pipeline_replay_to_simulated": round(
            rates["replay_pipeline"] / rates["simulated_pipeline"], 2),
        "frames_per_cpu_s": cpu_rates,
        "cpu_ratio_replay_to_simulated": round(cpu_rates["replay"] / cpu_rates["simulated"], 2),
        "n_obs": {name: m["n_obs"] for name, m in metrics.items()},
        "repeats": args.repeats,
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, load "
                   f"{load_before:.1f} before, {os.getloadavg()[0]:.1f} after",
        "date": time.strftime("%Y-%m-%d"),
    }, indent=2))


if __name__ == "__main__":
    main()
