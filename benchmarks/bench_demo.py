"""`apetune demo` as a user runs it, N times: does its verdict hold, and how long does it take?

    python benchmarks/bench_demo.py [--runs 10] [--work out/bench-demo] [-- DEMO OPTIONS…]

Each run is `apetune demo --no-browser` (plus the options after ``--``) in a fresh folder
under ``--work``, one after another. Per run: the wall seconds, the headline verdict, both
sides' mean validation SSE, tuning luck over validation noise, and what every single pairing
of one campaign per side would have said. At the end: how many runs gave the commonest
verdict and the slowest run, against the floor of issue 16 (9 of 10 the same, each under
180 s). Prints one line per run, then JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FLOOR_SECONDS = 180.0


def parse(stdout: str) -> dict[str, object]:
    """The figures of one demo's stdout (the words the demo prints, joined on one line)."""
    t = " ".join(stdout.split())
    head = re.search(r"Verdict: (.*?)(?= Mean validation SSE over| APE-tuned #\d+: mean|$)", t)
    # The headline less the campaign numbers and counts that change from run to run
    # ("APE-tuned #1 is better than SSE-tuned #2", "(3 campaigns of …)").
    verdict = re.sub(r" #\d+| \(\d+ campaigns.*", "", head.group(1)).strip() if head else None
    means = re.search(r"APE-tuned ([\d.e-]+) \(m/s\)² \+ \(rad/s\)² \(campaigns [^)]*\), "
                      r"SSE-tuned ([\d.e-]+)", t)
    luck = re.search(r"Tuning luck is ([\d.]+)×", t)
    pairs = re.search(r"every pairing: (.*?) \(of (\d+)\)", t)
    return {
        "verdict": verdict,
        "ape_mean_sse": float(means.group(1)) if means else None,
        "sse_mean_sse": float(means.group(2)) if means else None,
        "luck_over_noise": float(luck.group(1)) if luck else None,
        "pairings": {k: int(v) for k, v in (p.rsplit(" ", 1) for p in
                                             pairs.group(1).split(", "))} if pairs else None,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--work", type=Path, default=Path("out/bench-demo"))
    ap.add_argument("demo_options", nargs="*", help="after --: options for apetune demo")
    args = ap.parse_args()
    if args.runs < 1:
        raise SystemExit("bench_demo: --runs must be at least 1")
    apetune = shutil.which("apetune") or str(Path(sys.executable).with_name("apetune"))
    runs = []
    for i in range(1, args.runs + 1):
        folder = args.work / f"run{i}"
        shutil.rmtree(folder, ignore_errors=True)
        folder.mkdir(parents=True)
        load = os.getloadavg()[0]
        began = time.perf_counter()
        proc = subprocess.run([apetune, "demo", "--no-browser", *args.demo_options], cwd=folder,
                              capture_output=True, text=True, stdin=subprocess.DEVNULL)
        seconds = time.perf_counter() - began
        (folder / "stdout.txt").write_text(proc.stdout)
        (folder / "stderr.txt").write_text(proc.stderr)
        run = {"run": i, "exit": proc.returncode, "seconds": round(seconds, 1),
               "load_before": round(load, 1), **parse(proc.stdout)}
        runs.append(run)
        print(f"run {i}: exit {proc.returncode}, {seconds:.0f} s, {run['verdict']}", flush=True)
    verdicts = Counter(r["verdict"] for r in runs)
    common, agree = verdicts.most_common(1)[0]
    slowest = max(r["seconds"] for r in runs)
    print(json.dumps({
        "runs": runs, "commonest_verdict": common, "agreeing_runs": agree,
        "slowest_seconds": slowest,
        "floor_met": agree >= 0.9 * len(runs) and slowest < FLOOR_SECONDS
        and all(r["exit"] == 0 for r in runs),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "date": time.strftime("%Y-%m-%d %H:%M"),
    }, indent=2))


if __name__ == "__main__":
    main()
