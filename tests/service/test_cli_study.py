"""``apetune study`` and ``apetune sweep``: the real CLI in-process, its files and its errors."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from service.cli import app


def _run(*args: str):
    return CliRunner().invoke(app, list(args))


def _only_error(result) -> str:
    """The single non-blank output line, which must be an ``error:`` line (exit status 2)."""
    assert result.exit_code == 2, result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), result.output
    assert "Traceback" not in result.output
    return lines[0]


def test_study_writes_summary_trials_and_figures(tmp_path: Path) -> None:
    out = tmp_path / "study"
    result = _run("study", "--system", "sim", "--model", "DNRC", "--trials", "8",
                  "--local-trials", "3", "--executions", "2", "--resamples", "5",
                  "--out", str(out))
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["trials_run"] == 11
    assert set(summary["kendall_tau"]) == {"ape", "sol", "aol"}
    assert set(summary["bootstrap"]) == {"1", "2"}  # N up to the executions per trial
    assert summary["best_trial"]["n_obs"] > 0
    with (out / "trials.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 11
    assert [r["phase"] for r in rows].count("local") == 3
    # θ once, in physical units, and every column with its unit.
    assert list(rows[0])[2:8] == [f"theta_{i} [dimensionless]" for i in range(1, 7)]
    assert "sse [(m/s)² + (rad/s)²]" in rows[0] and "aol [nats]" in rows[0]
    text = " ".join(result.output.split())  # rich wraps at the terminal's width
    assert "RMS" in text and "m/s and rad/s mixed" in text
    assert "(m/s)² + (rad/s)²" in text
    for png in ("tau_vs_n.png", "partition.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_sweep_writes_the_issue_json_and_a_plot(tmp_path: Path) -> None:
    out = tmp_path / "sweep.json"
    result = _run("sweep", "--model", "DN", "--executions", "2", "--json", str(out))
    assert result.exit_code == 0, result.output
    data = json.loads(out.read_text())
    assert {"r", "sse", "ape", "sol", "aol"} <= set(data)
    assert data["r"][0] == 0.0 and len(data["sse"]) == len(data["r"]) == 10
    assert out.with_suffix(".png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--trials", "1"], "trials must be at least 2"),
        (["--local-trials", "-1"], "local_trials must be >= 0"),
        (["--executions", "0"], "executions >= 1"),
        (["--model", "XX"], "unknown sim model 'XX'"),
        (["--system", "vo", "--context", "mud"], "vo context 'mud' has no simulator"),
        (["--resamples", "0"], "--resamples must be at least 1"),
    ],
)
def test_study_bad_arguments_give_only_a_one_line_error(
    tmp_path: Path, args: list[str], message: str
) -> None:
    base = {"--system": "sim", "--model": "DN", "--trials": "3", "--local-trials": "0",
            "--executions": "1", "--out": str(tmp_path / "s")}
    for flag, value in zip(args[::2], args[1::2], strict=True):
        base[flag] = value
    assert message in _only_error(_run("study", *[x for kv in base.items() for x in kv]))
    assert not (tmp_path / "s" / "summary.json").exists()


def test_unusable_output_paths_fail_before_the_work(tmp_path: Path) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    line = _only_error(_run("study", "--model", "DN", "--trials", "3", "--local-trials", "0",
                            "--executions", "1", "--out", str(blocker / "study")))
    assert "cannot create" in line and "a-file/study: Not a directory" in line
    line = _only_error(_run("sweep", "--model", "DN", "--executions", "1",
                            "--json", str(blocker / "sweep.json")))
    assert "not a directory" in line
    assert "is a directory" in _only_error(
        _run("sweep", "--model", "DN", "--executions", "1", "--json", str(tmp_path)))
    assert blocker.read_text() == "not a directory"


def test_sweep_bad_arguments_give_only_a_one_line_error(tmp_path: Path) -> None:
    out = str(tmp_path / "s.json")
    assert "--executions must be at least 1" in _only_error(
        _run("sweep", "--model", "DN", "--executions", "0", "--json", out))
    assert "needs --system sim" in _only_error(
        _run("sweep", "--system", "lo", "--json", out))


def test_study_and_sweep_take_the_paper_filter(tmp_path: Path) -> None:
    common = ("--system", "sim", "--model", "DN", "--trials", "6", "--local-trials", "0",
              "--executions", "2", "--resamples", "2")
    summaries = {}
    for akf in ("default", "paper"):
        out = tmp_path / akf
        result = _run("study", *common, "--akf", akf, "--out", str(out))
        assert result.exit_code == 0, result.output
        assert "first trial, ranked by SSE" in result.output
        summaries[akf] = json.loads((out / "summary.json").read_text())
        assert summaries[akf]["akf"] == akf
        chosen = summaries[akf]["chosen_trial"]
        assert set(chosen) == {"sse", "ape", "sol", "aol"} and chosen["sse"]["rank"] == 1
    # the same executions through another filter: other errors
    sse = [summaries[a]["best_trial"]["sse"] for a in ("default", "paper")]
    assert sse[0] != sse[1]
    sweeps = {}
    for akf in ("default", "paper"):
        out = tmp_path / f"sweep-{akf}.json"
        result = _run("sweep", "--model", "DN", "--executions", "2", "--akf", akf,
                      "--json", str(out))
        assert result.exit_code == 0, result.output
        sweeps[akf] = json.loads(out.read_text())
    # the paper's filter lags at θ = 0 (its gain collapses): far worse than ours there
    assert sweeps["paper"]["sse"][0] > 10 * sweeps["default"]["sse"][0]


@pytest.mark.parametrize("command", ["study", "sweep"])
@pytest.mark.parametrize("value", ["Paper", "", "default;rm", "x" * 5000])
def test_an_unknown_filter_preset_is_one_line(tmp_path: Path, command: str, value: str) -> None:
    target = ("--out", str(tmp_path / "o")) if command == "study" else (
        "--json", str(tmp_path / "o.json"))
    line = _only_error(_run(command, "--model", "DN", "--akf", value, *target))
    assert "unknown AKF preset" in line
    assert not (tmp_path / "o").exists() and not (tmp_path / "o.json").exists()


def test_study_chooses_its_filter_from_a_pilot_and_says_so(tmp_path: Path) -> None:
    out = tmp_path / "chosen"
    result = _run("study", "--system", "sim", "--model", "DNR", "--trials", "6",
                  "--local-trials", "0", "--executions", "2", "--resamples", "2",
                  "--choose-filter", "--out", str(out))
    assert result.exit_code == 0, result.output
    text = " ".join(result.output.split())
    assert "filter chosen from the pilot's likelihood" in text and "×2" in text
    chosen = json.loads((out / "summary.json").read_text())["chosen_filter"]
    assert chosen["window"] == 20 and chosen["accel_scale"] == 2.0
    assert chosen["max_accel"] == [4.0, 4.0, 8.0] and chosen["accel_p"]["2.0"] < 0.01
    plain = tmp_path / "plain"
    assert _run("study", "--system", "sim", "--model", "DNR", "--trials", "6",
                "--local-trials", "0", "--executions", "2", "--resamples", "2",
                "--out", str(plain)).exit_code == 0
    assert json.loads((plain / "summary.json").read_text())["chosen_filter"] is None
