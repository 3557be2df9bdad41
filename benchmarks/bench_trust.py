"""Does the trust verdict find the trials where APE misleads? Evaluated against ground truth.

    python benchmarks/bench_trust.py [--vo-trials 12] [--vo-executions 2] [--lo-trials 40]
                                     [--studies sim,lo,vo] [--cache FILE] [--json FILE]
                                     [--variance-high X]

Studies (seed 0), each with both filter presets (``default``, ``paper``) on the same data:

* sim DN, DNR, DNR+C: the full protocol of ``apetune study`` (100 + 30 trials × 10
  executions; the same trials as ``apetune study --akf P``);
* VO carpet, concrete: ``--vo-trials`` uniform trials × ``--vo-executions`` executions;
* LO clear, clutter: ``--lo-trials`` uniform trials × 3 executions.

Each trial is filtered once per preset with the innovations kept, scored (APE, SOL, AOL; SSE
against the exact velocity the simulator followed, and for VO/LO also against the
motion-capture reference, ``perception.mocap``), and its diagnostics aggregated
(``perception.diagnostics``); ``tuner.trust.verdict`` then says "sound" or "may mislead".

**Label** (ground truth): a trial *misleads* when its APE/SSE ratio (exact SSE) is more than
2× away from 1: APE over- or under-states the trial's error by more than 2× (for a consistent
filter APE is the expected SSE, so the scale needs no calibration; the report also gives the
count with the ratios divided by the study's median). Reported: precision and recall of
"may mislead" against that label, pooled over all studies and per study; τ_APE (against exact
SSE) over the trials judged sound against all trials, beside two references: τ over the
trials left when as many trials are removed from the bottom by exact SSE (what removing bad
trials costs τ in itself), and τ over all trials of the ranking a ``drop_untrusted`` campaign
acts on (sound trials by APE, flagged ones below them); the rank by exact SSE of APE's first
trial, among all trials and among the sound ones; the motion-capture reference's floor and
how many VO/LO trials sit within 2× of it. Dropped trials (an execution without observations)
are left out, as in a study. ``--cache`` keeps the per-trial rows (JSON) so that the report
can be re-run without the pipelines.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from perception.akf import AKFConfig, run_akf
from perception.diagnostics import aggregate_diagnostics, diagnostics_batch
from perception.metrics import compute_metrics
from perception.mocap import at_reference_floor, reference_floor, reference_velocity
from perception.odometry import observations_on_clock
from perception.sim import SensorModel, SimRobot
from perception.trajectory import MotionProfile
from tuner import analysis
from tuner.registry import make_system
from tuner.trust import TrustRule, campaign_verdict, verdict

PRESETS: tuple[str, ...] = ("default", "paper")
MISLEAD_FACTOR = 2.0


def _trial_rows(metrics, diags, executions: int, extra: dict | None = None) -> list[dict]:
    """Per-trial means of flat (K·N,) metrics and aggregated diagnostics."""
    k = len(metrics.ape) // executions
    rows = []
    for i in range(k):
        sl = slice(i * executions, (i + 1) * executions)
        n_obs = metrics.n_obs[sl]
        row = {
            "sse": float(np.mean(metrics.sse[sl])),
            "ape": float(np.mean(metrics.ape[sl])),
            "sol": float(np.mean(metrics.sol[sl])),
            "aol": float(np.mean(metrics.aol[sl])) if np.all(n_obs > 0) else float("nan"),
            "dropped": bool(np.any(n_obs == 0)),
            "diag": aggregate_diagnostics(diags[sl]),
        }
        if extra:
            row.update({key: float(np.mean(v[sl])) for key, v in extra.items()})
        rows.append(row)
    return rows


def sim_study(model: str, preset: str, trials: int = 100, local: int = 30,
              executions: int = 10) -> list[dict]:
    """The study protocol of tuner.study.run_study with innovations kept (same draws)."""
    cfg = AKFConfig.preset(preset)
    robot = SimRobot(model=SensorModel.parse(model), dt=cfg.dt)
    theta_rng, exec_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(0).spawn(2))

    def run(thetas: np.ndarray) -> list[dict]:
        rows = []
        flat = np.repeat(thetas, executions, axis=0)
        for lo in range(0, len(flat), 1400):  # SimSystem's chunks: the same random stream
            data = robot.simulate(flat[lo:lo + 1400], exec_rng)
            trace = run_akf(data.obs, data.mask, cfg, innovations=True)
            m = compute_metrics(data.t, trace, data.truth, start=0.0)
            rows += _trial_rows(m, diagnostics_batch(trace, data.t), executions)
        return rows

    thetas = theta_rng.uniform(-1.0, 1.0, size=(trials, 6))
    rows = run(thetas)
    sse = np.array([np.inf if r["dropped"] else r["sse"] for r in rows])
    best = thetas[int(np.argmin(sse))]
    near = np.clip(best + theta_rng.uniform(-0.1, 0.1, size=(local, 6)), -1.0, 1.0)
    return rows + run(near)


def odometry_studies(ctx: str, trials: int, executions: int) -> dict[str, list[dict]]:
    """Uniform trials on recordings of seed 0 (the study's streams), both presets per trial."""
    backend = make_system("vo" if ctx in ("carpet", "concrete") else "lo", ctx).backend
    profile = MotionProfile()
    theta_rng, rng = (np.random.default_rng(s) for s in np.random.SeedSequence(0).spawn(2))
    recs = [backend.record_with_truth(rng, profile) for _ in range(executions)]
    dt = AKFConfig().dt
    clock = np.arange(int(np.floor(max(r.duration for r, _, _ in recs) / dt)) + 1) * dt
    exact = np.stack([np.stack([np.interp(clock, t, v[:, k]) for k in range(3)], -1)
                      for _, t, v in recs])
    refs = [reference_velocity(r.mocap_t, r.mocap_pose) for r, _, _ in recs]
    floor = float(np.mean([reference_floor(tr, vr, t, v)
                           for (tr, vr), (_, t, v) in zip(refs, recs, strict=True)]))
    out: dict[str, list[dict]] = {p: [] for p in PRESETS}
    for theta in theta_rng.uniform(-1.0, 1.0, (trials, backend.space.dim)):
        params = backend.space.to_physical(theta)
        dense = [observations_on_clock(*backend.observe(r, params), clock) for r, _, _ in recs]
        obs, mask = np.stack([d[0] for d in dense]), np.stack([d[1] for d in dense])
        for preset in PRESETS:
            trace = run_akf(obs, mask, AKFConfig.preset(preset), innovations=True)
            m = compute_metrics(clock, trace, exact, start=0.0)
            sse_ref = np.array([
                compute_metrics(clock, trace.rows(i), vr[None, tr <= clock[-1]],
                                tr[tr <= clock[-1]], start=0.0).sse[0]
                for i, (tr, vr) in enumerate(refs)])
            row = _trial_rows(m, diagnostics_batch(trace, clock), executions,
                              {"sse_ref": sse_ref})[0]
            row["ref_floor"] = floor
            out[preset].append(row)
    return out


def labels(rows: list[dict], calibrate: bool = False) -> np.ndarray:
    """True where APE misleads: APE/SSE (exact SSE) more than 2× away from 1.

    APE and SSE estimate the same quantity (Eq. 10 against Eq. 7: for a consistent filter
    ``E‖x - x̂‖² = tr P``), so no calibration is needed; ``calibrate=True`` divides the ratios
    by the study's median first (a filter that is off by one constant factor everywhere still
    ranks correctly)."""
    ratio = np.array([r["ape"] / r["sse"] for r in rows])
    if calibrate:
        ratio = ratio / np.median(ratio)
    return (ratio > MISLEAD_FACTOR) | (ratio < 1.0 / MISLEAD_FACTOR)


def _tau_without_worst(sse: np.ndarray, ape: np.ndarray, k: int) -> float:
    """τ_APE over the trials left when the ``k`` worst by exact SSE are removed."""
    if k == 0:
        return analysis.kendall_tau(sse, ape)
    keep = np.argsort(sse, kind="stable")[: len(sse) - k]
    return analysis.kendall_tau(sse[keep], ape[keep]) if len(keep) > 1 else float("nan")


def evaluate(studies: dict[str, list[dict]], rule: TrustRule) -> dict:
    pooled_tp = pooled_fp = pooled_fn = 0
    report = {}
    for name, all_rows in studies.items():
        rows = [r for r in all_rows if not r["dropped"]]
        y = labels(rows)
        verdicts = [verdict(r["diag"], rule) for r in rows]
        flag = np.array([not v.sound for v in verdicts])
        tp, fp, fn = int(np.sum(flag & y)), int(np.sum(flag & ~y)), int(np.sum(~flag & y))
        pooled_tp, pooled_fp, pooled_fn = pooled_tp + tp, pooled_fp + fp, pooled_fn + fn
        sse = np.array([r["sse"] for r in rows])
        ape = np.array([r["ape"] for r in rows])
        means = {"sse": sse, "ape": ape, "sol": np.array([r["sol"] for r in rows]),
                 "aol": np.array([r["aol"] for r in rows])}
        sound = ~flag
        q_all = analysis.chosen_trial_quality(means)
        q_sound = analysis.chosen_trial_quality(
            {k: np.where(sound, v, np.nan) for k, v in means.items() if k != "sse"} | {"sse": sse},
            exact_sse=sse) if sound.any() else None
        entry = {
            "trials": len(rows),
            "misleads": int(y.sum()),
            "misleads_calibrated": int(labels(rows, calibrate=True).sum()),
            "flagged": int(flag.sum()),
            "tp": tp, "fp": fp, "fn": fn,
            "tau_all": analysis.kendall_tau(sse, ape),
            "tau_sound": analysis.kendall_tau(sse[sound], ape[sound]) if sound.sum() > 1
            else float("nan"),
            # The ranking a campaign with drop_untrusted acts on: sound trials by APE, every
            # flagged trial below them (tied), over all trials.
            "tau_tuner": analysis.kendall_tau(sse, np.where(sound, ape, 2.0 * ape.max() + 1.0)),
            # The same number of trials removed from the bottom by exact SSE: how much τ falls
            # by removing bad trials at all (range restriction), against which τ_sound is read.
            "tau_without_worst": _tau_without_worst(sse, ape, int(flag.sum())),
            "ape_pick_rank": q_all["ape"]["rank"],
            "sol_pick_rank": q_all["sol"]["rank"],
            "aol_pick_rank": q_all["aol"]["rank"],
            "ape_pick_rank_sound": q_sound["ape"]["rank"] if q_sound else float("nan"),
            "campaign": campaign_verdict(verdicts),
        }
        if "sse_ref" in rows[0]:
            ref = np.array([r["sse_ref"] for r in rows])
            entry["ref_floor"] = rows[0]["ref_floor"]
            entry["at_floor"] = int(at_reference_floor(ref, rows[0]["ref_floor"]).sum())
            entry["tau_ref"] = analysis.kendall_tau(ref, ape)
        report[name] = entry
    prec = pooled_tp / (pooled_tp + pooled_fp) if pooled_tp + pooled_fp else float("nan")
    rec = pooled_tp / (pooled_tp + pooled_fn) if pooled_tp + pooled_fn else float("nan")
    return {"studies": report, "precision": prec, "recall": rec}


def collect(args: argparse.Namespace) -> dict[str, list[dict]]:
    studies: dict[str, list[dict]] = {}
    kinds = set(args.studies.split(","))
    for model in ("DN", "DNR", "DNRC") if "sim" in kinds else ():
        for preset in PRESETS:
            start = time.perf_counter()
            studies[f"sim/{model}/{preset}"] = sim_study(model, preset)
            print(f"sim/{model}/{preset}: {time.perf_counter() - start:.0f} s", flush=True)
    for ctx, trials, executions in (("clear", args.lo_trials, 3), ("clutter", args.lo_trials, 3),
                                    ("carpet", args.vo_trials, args.vo_executions),
                                    ("concrete", args.vo_trials, args.vo_executions)):
        kind = "lo" if ctx in ("clear", "clutter") else "vo"
        if kind not in kinds:
            continue
        start = time.perf_counter()
        for preset, rows in odometry_studies(ctx, trials, executions).items():
            studies[f"{kind}/{ctx}/{preset}"] = rows
        print(f"{kind}/{ctx}: {time.perf_counter() - start:.0f} s", flush=True)
    return studies


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vo-trials", type=int, default=12)
    ap.add_argument("--vo-executions", type=int, default=2)
    ap.add_argument("--lo-trials", type=int, default=40)
    ap.add_argument("--studies", default="sim,lo,vo", help="which kinds of study to run")
    ap.add_argument("--cache", type=Path, default=None, help="per-trial rows: read or write")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--variance-high", type=float, default=TrustRule().variance_high,
                    help="the persistent-error rule's factor (inf: the rule off)")
    args = ap.parse_args()
    start = time.perf_counter()
    if args.cache is not None and args.cache.exists():
        studies = json.loads(args.cache.read_text())
    else:
        studies = collect(args)
        if args.cache is not None:
            args.cache.write_text(json.dumps(studies))
    result = evaluate(studies, TrustRule(variance_high=args.variance_high))
    print("| study | trials | APE misleads | flagged | TP / FP / FN | τ APE all | τ APE sound"
          " | τ without as many worst | τ as drop_untrusted ranks | APE pick rank (sound) |"
          " SOL / AOL pick rank | ref floor, at floor |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, e in result["studies"].items():
        floor = (f"{e['ref_floor']:.1e}, {e['at_floor']}" if "ref_floor" in e else "–")
        print(f"| {name} | {e['trials']} | {e['misleads']} | {e['flagged']} | {e['tp']} / "
              f"{e['fp']} / {e['fn']} | {e['tau_all']:.3f} | {e['tau_sound']:.3f} | "
              f"{e['tau_without_worst']:.3f} | {e['tau_tuner']:.3f} | "
              f"{e['ape_pick_rank']:.0f} ({e['ape_pick_rank_sound']:.0f}) | "
              f"{e['sol_pick_rank']:.0f} / {e['aol_pick_rank']:.0f} | {floor} |")
    print(f"pooled: precision {result['precision']:.3f}, recall {result['recall']:.3f}")
    met = [n for n, e in result["studies"].items() if e["tau_sound"] >= e["tau_all"]]
    worse = [n for n, e in result["studies"].items() if e["tau_sound"] < e["tau_all"]]
    undefined = [n for n, e in result["studies"].items() if not np.isfinite(e["tau_sound"])]
    print(f"τ APE sound ≥ all: met on {len(met)} of {len(result['studies'])}; not met on "
          f"{', '.join(worse) or 'none'}; undefined (every trial flagged) on "
          f"{', '.join(undefined) or 'none'}")
    print(f"({time.perf_counter() - start:.0f} s)")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2, default=str))


if __name__ == "__main__":
    main()
