"""The AKF on one execution (B = 1, as an agent runs it) against an earlier revision, same run.

    python benchmarks/bench_akf.py [--baseline-rev 0a72612] [--steps 1229] [--repeats 10]

Loads ``perception/akf.py`` of ``--baseline-rev`` (``git show``) as a second module, runs both
on the same observations (B = 1 with every step observed, as the sim's agent; B = 50 with 10 %
of the steps missing, as a study's batch), checks that every output (posterior means, the
covariance trace, log-likelihoods, innovations and their covariances) is bit for bit the same,
and prints the CPU seconds per run of each and their ratio. Prints JSON.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import ModuleType

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from perception import akf as current  # noqa: E402


def load_revision(rev: str) -> ModuleType:
    """``perception/akf.py`` as it was at ``rev``, imported under another name."""
    try:
        text = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:perception/akf.py"],
                              check=True, capture_output=True, text=True).stdout
    except subprocess.CalledProcessError as e:
        raise SystemExit(f"bench_akf: cannot read perception/akf.py at {rev}: "
                         f"{e.stderr.strip()}") from None
    path = Path(tempfile.mkdtemp(prefix="akf-baseline-")) / "akf_baseline.py"
    path.write_text(text)
    spec = importlib.util.spec_from_file_location("akf_baseline", path)
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    sys.modules["akf_baseline"] = module
    spec.loader.exec_module(module)
    return module


def cpu_per_run(module: ModuleType, obs: np.ndarray, mask: np.ndarray, repeats: int
                ) -> tuple[float, tuple[np.ndarray, ...]]:
    config = module.AKFConfig()
    trace = module.run_akf(obs, mask, config, innovations=True)
    began = time.process_time()
    for _ in range(repeats):
        module.run_akf(obs, mask, config, innovations=True)
    seconds = (time.process_time() - began) / repeats
    return seconds, (trace.x, trace.p_trace, trace.loglik, trace.innovation,
                     trace.innovation_cov)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline-rev", default="0a72612")
    ap.add_argument("--steps", type=int, default=1229, help="filter steps (10 Hz: 123 s)")
    ap.add_argument("--repeats", type=int, default=10)
    args = ap.parse_args()
    if args.steps < 1 or args.repeats < 1:
        raise SystemExit("bench_akf: --steps and --repeats must be at least 1")
    baseline = load_revision(args.baseline_rev)
    rng = np.random.default_rng(0)
    cases = {
        "B=1, every step observed": (rng.normal(size=(1, args.steps, 3)),
                                     np.ones((1, args.steps), bool)),
        "B=50, 10 % of steps missing": (rng.normal(size=(50, args.steps, 3)),
                                        rng.random((50, args.steps)) > 0.1),
    }
    rows = {}
    for name, (obs, mask) in cases.items():
        repeats = args.repeats if obs.shape[0] == 1 else max(1, args.repeats // 5)
        before, out_before = cpu_per_run(baseline, obs, mask, repeats)
        after, out_after = cpu_per_run(current, obs, mask, repeats)
        same = all(np.array_equal(a, b, equal_nan=True)
                   for a, b in zip(out_before, out_after, strict=True))
        rows[name] = {"baseline_cpu_s": round(before, 4), "current_cpu_s": round(after, 4),
                      "speedup": round(before / after, 2), "bit_for_bit": same}
    print(json.dumps({"baseline_rev": args.baseline_rev, "steps": args.steps, "cases": rows,
                      "machine": f"{platform.machine()}, {os.cpu_count()} cores",
                      "load": round(os.getloadavg()[0], 1), "date": time.strftime("%Y-%m-%d")},
                     indent=2))


if __name__ == "__main__":
    main()
