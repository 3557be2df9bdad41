"""Does the simulated camera make LK errors grow with speed? Median LK error per phase.

    python benchmarks/bench_vo_lk_error.py [carpet|concrete ...] [--shake S ...]

Renders one execution of the paper's profile (seed 0) per context and camera shake setting
(``CameraModel.shake_px_per_mps``; default: 0 and the camera's default) and tracks a 10×10
grid between consecutive frames (21 px window, 3 pyramid levels). Prints the median and 90th
percentile of the per-frame median LK error (mean absolute grey-level difference) while
standing (t < 0.95 s), driving (1.3-2.9 s, 0.5 m/s) and turning (3.4-5.9 s, 1 rad/s), and the
renderer's frame rate. About 10 s per line.
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

from perception.trajectory import MotionProfile
from perception.vo.backend import VOBackend
from perception.vo.camera import CameraModel
from perception.vo.textures import CONTEXTS

PHASES: dict[str, tuple[float, float]] = {
    "standing": (0.0, 0.95), "driving": (1.3, 2.9), "turning": (3.4, 5.9)}


def lk_errors(context: str, shake: float) -> tuple[dict[str, tuple[float, float]], float]:
    """Per phase (median, p90) of the frames' median LK error, and the render rate (frames/s)."""
    backend = VOBackend(context, camera=CameraModel(shake_px_per_mps=shake))
    t0 = time.perf_counter()
    rec = backend.record(np.random.default_rng(0), MotionProfile())
    fps = len(rec.sensor_t) / (time.perf_counter() - t0)
    frames, t = rec.sensor["frames"], rec.sensor_t
    g = np.linspace(40, frames.shape[1] - 40, 10)
    pts = np.array([[x, y] for x in g for y in g], np.float32)[:, None]
    per: dict[str, list[float]] = {k: [] for k in PHASES}
    for k in range(1, len(frames)):
        _, status, err = cv2.calcOpticalFlowPyrLK(frames[k - 1], frames[k], pts, None,
                                                  winSize=(21, 21), maxLevel=3)
        for name, (lo, hi) in PHASES.items():
            if lo <= t[k] < hi:
                per[name].append(float(np.median(err[status.ravel() == 1])))
    stats = {k: (float(np.median(v)), float(np.percentile(v, 90))) for k, v in per.items()}
    return stats, fps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("contexts", nargs="*", default=list(CONTEXTS))
    parser.add_argument("--shake", type=float, nargs="*",
                        default=[0.0, CameraModel().shake_px_per_mps])
    args = parser.parse_args()
    for ctx in args.contexts:
        for shake in args.shake:
            stats, fps = lk_errors(ctx, shake)
            cells = "  ".join(f"{k} {m:.2f} (p90 {p:.2f})" for k, (m, p) in stats.items())
            print(f"{ctx:9s} shake {shake:4.1f} px/(m/s): {cells}  render {fps:.0f} frames/s",
                  flush=True)


if __name__ == "__main__":
    main()
