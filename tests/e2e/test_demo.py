"""``apetune demo --no-browser`` end to end: real agent subprocesses, the embedded server, two
campaigns at once, two validations, the report file; it must finish by itself (no display)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[2]


def test_demo_finishes_writes_the_report_and_prints_the_url(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items()
           if k not in ("DISPLAY", "WAYLAND_DISPLAY", "APETUNE_API_TOKEN")}
    env["PYTHONPATH"] = str(REPO)
    env["COLUMNS"] = "120"
    out = tmp_path / "demo-report.html"
    started = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-m", "service.cli", "demo", "--no-browser", "--out", str(out)],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900,
        stdin=subprocess.DEVNULL,
    )
    seconds = time.monotonic() - started
    log = proc.stdout + proc.stderr
    (tmp_path / "demo.log").write_text(log)
    assert proc.returncode == 0, log[-3000:]
    # Its speed (issue 16's floor: under 180 s) is benchmarks/bench_demo.py's to measure; a
    # wall-clock bound here failed on a machine that ran everything 3x slower.
    print(f"\napetune demo --no-browser: {seconds:.0f} s")

    # While it runs (stderr) the live page's URL; the results on stdout: the verdict, the
    # report's path and where the database is, but no URL of a server that has stopped.
    url = re.search(r"http://127\.0\.0\.1:\d+/compare\?a=(\d+)&b=(\d+)", proc.stderr)
    assert url, proc.stderr[-2000:]
    assert "http://" not in proc.stdout, proc.stdout
    flat = " ".join(proc.stdout.split())
    assert re.search(r"Verdict: .*(better than|as good as|worse than|No difference beyond "
                     r"tuning luck)", flat), proc.stdout
    # Three campaigns per side by default: the verdict says what it rests on.
    assert "(m/s)² + (rad/s)²" in flat and "rests on 3 campaigns per side" in flat, flat
    assert f"report written to {out}" in " ".join(proc.stdout.split())
    assert "stopped the agents and the server" in proc.stderr
    data = tmp_path / "demo-data"
    assert (data / "demo.db").is_file() and (data / "demo-agent-1.log").is_file()
    assert "kept in demo-data/" in proc.stdout

    html = out.read_text()
    assert "Verdict:" in html
    assert re.search(r'class="verdict v-(better|as_good|worse|inconclusive)"', html)
    assert not re.search(r"<script[^>]+src=", html), "the report loads a script from elsewhere"
    assert "24 / 24" in html  # the first pair used its whole budget
    assert 'data-testid="replicate-verdict"' in html and "one run per side" in html
    assert html.count('data-testid="a.val-mean"') == 1
