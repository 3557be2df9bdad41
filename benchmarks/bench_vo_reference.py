"""Is VO's ranking limited by the motion-capture reference? τ against mocap and exact truth.

    python benchmarks/bench_vo_reference.py carpet|concrete

Draws the 40 θ and records the 3 executions exactly as ``apetune study --system vo --context C
--trials 40 --local-trials 0 --executions 3`` does with seed 0 (so the motion-capture τ equals
the study's), keeps the exact true body velocity the renderer followed, and computes each
trial's mean SSE twice — against differentiated motion capture (as the product does) and
against the exact velocity on the filter clock — then Kendall τ-b of APE, SOL and AOL against
both. Trials with an execution without observations are left out. Prints one line per trial
and the two τ triples. About 6 minutes per context.
"""

from __future__ import annotations

import sys

import numpy as np
from scipy.stats import kendalltau

from perception.akf import AKFConfig, run_akf
from perception.metrics import compute_metrics
from perception.mocap import body_velocity_from_poses
from perception.params import VO_SPACE
from perception.trajectory import MotionProfile, true_velocity
from perception.vo.backend import VOBackend
from tuner.odometry import observations_on_clock


def main() -> None:
    if len(sys.argv) != 2 or sys.argv[1] not in ("carpet", "concrete"):
        sys.exit("usage: bench_vo_reference.py carpet|concrete")
    ctx = sys.argv[1]
    backend = VOBackend(ctx)
    profile = MotionProfile()
    # the study's streams (tuner.study.run_study, seed 0)
    theta_rng, rng = (np.random.default_rng(s) for s in np.random.SeedSequence(0).spawn(2))
    recs, truths = [], []
    for _ in range(3):
        t = profile.time_grid(1.0 / backend.camera.fps)
        state = rng.bit_generator.state
        recs.append(backend.record(rng, profile))
        # The velocity the recording followed: replay the generator from the same state.
        replay = np.random.default_rng()
        replay.bit_generator.state = state
        truths.append((t, true_velocity(profile, backend.dynamics, t, replay)[0]))
    akf = AKFConfig()
    clock = np.arange(int(np.floor(max(r.duration for r in recs) / akf.dt)) + 1) * akf.dt
    rows = []
    for theta in theta_rng.uniform(-1, 1, (40, 6)):
        params = VO_SPACE.to_physical(theta)
        dense = [observations_on_clock(*backend.observe(r, params), clock) for r in recs]
        trace = run_akf(np.stack([d[0] for d in dense]), np.stack([d[1] for d in dense]), akf)
        by_mocap, by_truth = [], []
        for i, rec in enumerate(recs):
            sub = type(trace)(trace.x[i : i + 1], trace.p_trace[i : i + 1],
                              trace.loglik[i : i + 1])
            tv, vm = body_velocity_from_poses(rec.mocap_t, rec.mocap_pose)
            keep = tv <= clock[-1]
            by_mocap.append(compute_metrics(clock, sub, vm[None, keep], tv[keep], start=0.0))
            t, v = truths[i]
            exact = np.stack([np.interp(clock, t, v[:, k]) for k in range(3)], axis=-1)
            by_truth.append(compute_metrics(clock, sub, exact[None], start=0.0))
        if any(m.n_obs[0] == 0 for m in by_mocap):
            continue
        scores = [np.mean([getattr(m, f)[0] for m in by_mocap]) for f in ("ape", "sol", "aol")]
        sse_mocap = np.mean([m.sse[0] for m in by_mocap])
        rows.append([sse_mocap, np.mean([m.sse[0] for m in by_truth]), *scores])
        print(len(rows), " ".join(f"{x:.3e}" for x in rows[-1]), flush=True)
    a = np.array(rows)
    for name, ref in (("mocap", a[:, 0]), ("exact", a[:, 1])):
        taus = [kendalltau(ref, sign * a[:, col])[0] for col, sign in ((2, 1), (3, -1), (4, -1))]
        print(f"{ctx} against {name}: tau APE {taus[0]:.3f} SOL {taus[1]:.3f} AOL {taus[2]:.3f}")


if __name__ == "__main__":
    main()
