"""``apetune tune``: the real CLI in-process (typer's CliRunner), its JSON and its errors."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from typer.testing import CliRunner

from service.cli import app

BUDGET = 3


def _tune(*args: str):
    return CliRunner().invoke(app, ["tune", *args])


@pytest.mark.parametrize("strategy", ["random", "gp-bo"])
def test_tune_writes_the_result_json(tmp_path: Path, strategy: str) -> None:
    out = tmp_path / "tune.json"
    result = _tune(
        "--system", "sim", "--model", "DNRC", "--objective", "ape", "--strategy", strategy,
        "--budget", str(BUDGET), "--executions", "2", "--seed", "1", "--validate", "5",
        "--json", str(out),
    )
    assert result.exit_code == 0, result.output
    payload = json.loads(out.read_text())
    best = payload["best"]
    assert len(best["theta"]) == 6 and all(-1.0 <= u <= 1.0 for u in best["theta"])
    assert set(best["params"]) == {f"theta_{i}" for i in range(1, 7)}
    assert best["objective"] == pytest.approx(best["metrics"]["ape"])
    history = payload["history"]
    assert len(history) == BUDGET
    assert [h["trial"] for h in history] == list(range(BUDGET))
    # best is the lowest APE of the trials that were not dropped
    kept = [h for h in history if not h["dropped"]]
    assert best["objective"] == min(h["objective"] for h in kept)
    v = payload["validation"]
    assert v["executions"] == 5
    low, high = v["sse_ci95"]
    assert low < v["sse_mean"] < high
    assert (payload["objective"], payload["strategy"], payload["budget"]) == (
        "ape", strategy, BUDGET)
    assert "validation SSE" in result.output


def test_acquisition_option_reaches_gp_bo(tmp_path: Path) -> None:
    out = tmp_path / "lcb.json"
    result = _tune(
        "--model", "DN", "--strategy", "gp-bo", "--acquisition", "LCB", "--budget", "3",
        "--executions", "1", "--validate", "0", "--json", str(out),
    )
    assert result.exit_code == 0, result.output
    assert len(json.loads(out.read_text())["history"]) == 3


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--budget", "0"], "--budget must be at least 1"),
        (["--objective", "xyz"], "unknown objective 'xyz'"),
        (["--strategy", "nope"], "unknown strategy 'nope'"),
        (["--model", "Q"], "unknown sim model 'Q'"),
        (["--executions", "0"], "--executions must be at least 1"),
        (["--acquisition", "XX"], "unknown acq_func 'XX'"),
        (["--json", "."], "is a directory"),
        (["--export-trajectories", "traj"], "needs an odometry system (vo, lo), not sim"),
        (["--executions-policy", "racing"], "--executions-policy must be fixed or adaptive"),
        (["--executions-policy", "adaptive", "--min-executions", "0"],
         "executions min must be an integer >= 1"),
        (["--executions-policy", "adaptive", "--min-executions", "6", "--max-executions", "3"],
         "1 <= min <= max"),
    ],
)
def test_bad_arguments_give_a_one_line_error(args: list[str], message: str) -> None:
    """The error is the only output: bad input is refused before the progress bar starts."""
    base = {"--model": "DN", "--budget": "2", "--executions": "1", "--validate": "0"}
    for flag, value in zip(args[::2], args[1::2], strict=True):
        base[flag] = value
    result = _tune(*[x for kv in base.items() for x in kv])
    assert result.exit_code not in (0, None)
    assert result.exit_code == 2
    lines = [line for line in result.output.splitlines() if line.strip()]
    errors = [line for line in lines if line.startswith("error:")]
    assert len(errors) == 1, result.output
    assert lines == errors, result.output
    assert message in errors[0]
    assert "Traceback" not in result.output
    assert isinstance(result.exception, SystemExit)


def test_errors_keep_square_brackets(tmp_path) -> None:
    """An error text with [..] is printed as written, not swallowed as console markup."""
    from service.cli import console, fail

    with console.capture() as captured:
        fail("missing table [system] in [0, 1]")
    assert "missing table [system] in [0, 1]" in captured.get()


def test_two_validation_executions_give_no_negative_sse_bound() -> None:
    """With two executions the t-interval of the mean SSE is wide; SSE cannot be negative,
    so a lower bound below 0 is shown as 0 and said so."""
    # Seed 1: the two SSE differ enough for the t-interval (df 1) to reach below 0.
    r = CliRunner().invoke(app, ["tune", "--model", "DN", "--budget", "2", "--executions", "1",
                                 "--validate", "2", "--strategy", "random", "--seed", "1"])
    assert r.exit_code == 0, r.output
    text = " ".join(r.output.split())
    line = text[text.index("validation SSE"):]
    assert line.startswith("validation SSE ") and "(m/s)² + (rad/s)²" in line
    assert re.search(r"95% CI 0 \.\. [\d.]+ \(lower bound -[\d.e-]+ clipped at 0\)", line), line


def test_adaptive_executions_policy_reaches_the_campaign(tmp_path: Path) -> None:
    out = tmp_path / "adaptive.json"
    result = _tune(
        "--model", "DN", "--strategy", "random", "--budget", "6", "--executions-policy",
        "adaptive", "--min-executions", "2", "--max-executions", "4", "--validate", "0",
        "--json", str(out),
    )
    assert result.exit_code == 0, result.output
    payload = json.loads(out.read_text())
    counts = [h["executions"] for h in payload["history"]]
    assert payload["executions_policy"] == {"policy": "adaptive", "min": 2, "max": 4, "z": 1.0}
    assert set(counts) <= {2, 4} and counts[0] == 4
    assert payload["executions_used"] == sum(counts)
    assert f"{sum(counts)} executions (adaptive)" in result.output


def test_baseline_is_run_first_and_the_improvement_stated(tmp_path: Path) -> None:
    out = tmp_path / "baseline.json"
    result = _tune(
        "--model", "DN", "--strategy", "random", "--budget", "3", "--executions", "2",
        "--validate", "4", "--baseline", "theta_1=0.9,theta_2=-0.9", "--json", str(out),
    )
    assert result.exit_code == 0, result.output
    payload = json.loads(out.read_text())
    history = payload["history"]
    assert len(history) == 4 and history[0]["role"] == "baseline"
    assert [h["role"] for h in history[1:]] == ["trial"] * 3
    base = payload["baseline"]
    assert base["params"]["theta_1"] == pytest.approx(0.9)
    assert base["params"]["theta_3"] == 0.0  # unnamed: the system's current value
    imp = base["improvement"]
    assert imp["ape"] == pytest.approx(base["metrics"]["ape"] / payload["best"]["metrics"]["ape"])
    assert base["validation"]["executions"] == 4
    assert "baseline APE" in result.output and "baseline validation SSE" in result.output


@pytest.mark.parametrize(("baseline", "message"), [
    ("theta_1", "name=value pairs"), ("theta_1=abc", "needs a number"),
    ("theta_9=0.1", "unknown parameters"), ("theta_1=5", "is outside"),
    ("theta_1=0.1,theta_1=0.2", "given twice"), ("", "name=value pairs"),
])
def test_bad_baselines_give_a_one_line_error(baseline: str, message: str) -> None:
    result = _tune("--model", "DN", "--budget", "2", "--executions", "1", "--validate", "0",
                   "--baseline", baseline)
    assert result.exit_code == 2, result.output
    assert result.output.startswith("error:") and message in result.output
    assert "Traceback" not in result.output


def test_warm_start_from_an_earlier_result(tmp_path: Path) -> None:
    first = tmp_path / "dn.json"
    assert _tune("--model", "DN", "--strategy", "random", "--budget", "4", "--executions", "1",
                 "--validate", "0", "--json", str(first)).exit_code == 0
    second = tmp_path / "dnr.json"
    result = _tune("--model", "DNR", "--strategy", "random", "--budget", "3", "--executions",
                   "1", "--validate", "0", "--warm-start", str(first), "--warm-size", "2",
                   "--json", str(second))
    assert result.exit_code == 0, result.output
    earlier = json.loads(first.read_text())["history"]
    best2 = sorted(earlier, key=lambda h: h["objective"])[:2]
    history = json.loads(second.read_text())["history"]
    assert [h["theta"] for h in history[:2]] == [h["theta"] for h in best2]
    assert len(history) == 3


@pytest.mark.parametrize(("content", "message"), [
    ("{not json", "is not valid JSON"), ('{"system": "vo", "history": []}', "of system 'sim'"),
    ('{"system": "sim", "history": []}', "non-empty 'history'"),
    ('{"system": "sim", "history": [{"theta": [9, 0, 0, 0, 0, 0], "metrics": {}}]}',
     "entry 0 is not a trial"),
    ('[1, 2]', "JSON object"),
])
def test_bad_warm_start_files_give_a_one_line_error(tmp_path: Path, content: str,
                                                     message: str) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text(content)
    result = _tune("--model", "DN", "--budget", "2", "--executions", "1", "--validate", "0",
                   "--warm-start", str(bad))
    assert result.exit_code == 2, result.output
    assert result.output.startswith("error:") and message in result.output


def test_stop_rule_reaches_the_campaign_and_the_output(tmp_path: Path) -> None:
    out = tmp_path / "stop.json"
    result = _tune("--model", "DN", "--budget", "30", "--executions", "1", "--validate", "0",
                   "--stop-ei-fraction", "0.9", "--stop-patience", "1", "--json", str(out))
    assert result.exit_code == 0, result.output
    payload = json.loads(out.read_text())
    assert payload["stopped"] and payload["trials_run"] < 30
    assert "stopped early: expected improvement stayed below 0.9" in result.output


@pytest.mark.parametrize(("args", "message"), [
    (["--stop-ei-fraction", "0"], "ei_fraction must be a number in (0, 1)"),
    (["--stop-ei-fraction", "nan"], "ei_fraction must be a number in (0, 1)"),
    (["--stop-ei-fraction", "0.1", "--stop-patience", "0"], "patience must be an integer"),
])
def test_bad_stop_rules_give_a_one_line_error(args: list[str], message: str) -> None:
    result = _tune("--model", "DN", "--budget", "2", "--executions", "1", "--validate", "0",
                   *args)
    assert result.exit_code == 2, result.output
    assert result.output.startswith("error:") and message in result.output


def test_tune_prints_the_trust_verdict_and_takes_the_preset_and_drop_rule(tmp_path: Path) -> None:
    """DNR+C's cut-outs make some trials' APE mostly the motion model's guess: the verdict
    says so, per trial in the JSON and for the campaign on the console; with
    --drop-untrusted none of those trials is the best; --akf paper changes the filter."""
    from tuner import trust

    runs = {}
    for name, extra in (("plain", []), ("drop", ["--drop-untrusted"]),
                        ("paper", ["--akf", "paper"])):
        out = tmp_path / f"{name}.json"
        result = _tune("--model", "DNRC", "--strategy", "random", "--budget", "6",
                       "--executions", "2", "--seed", "1", "--validate", "0",
                       "--json", str(out), *extra)
        assert result.exit_code == 0, result.output
        assert "trust (best trial): APE" in result.output
        assert "trust (campaign): APE" in result.output
        runs[name] = json.loads(out.read_text())
    plain, drop, paper = runs["plain"], runs["drop"], runs["paper"]
    verdicts = [h["trust"] for h in plain["history"]]
    assert all(v is not None for v in verdicts)
    assert 0 < sum(not v["sound"] for v in verdicts) < len(verdicts)  # seed 1: both kinds
    assert plain["trust"]["campaign"]["may_mislead"] == sum(not v["sound"] for v in verdicts)
    for h in plain["history"]:  # the JSON's verdict is the rule applied to its diagnostics
        assert h["trust"]["sound"] == trust.verdict(h["metrics"]).sound
    # the same trials (same seed); with the drop rule an unsound one is dropped, never best
    assert [h["theta"] for h in drop["history"]] == [h["theta"] for h in plain["history"]]
    for h in drop["history"]:
        assert h["dropped"] is (not h["trust"]["sound"] or h["metrics"]["n_obs"] == 0)
    assert drop["trust"]["best"]["sound"] is True
    assert (paper["akf"], plain["akf"]) == ("paper", "default")
    assert paper["history"][0]["metrics"]["ape"] != pytest.approx(
        plain["history"][0]["metrics"]["ape"], rel=1e-6)


def test_tune_says_why_when_the_drop_rule_leaves_nothing() -> None:
    # seed 4 on DNR+C: every one of the 6 trials is judged "may mislead" (cut-outs)
    result = _tune("--model", "DNRC", "--strategy", "random", "--budget", "6",
                   "--executions", "2", "--seed", "4", "--validate", "0", "--drop-untrusted")
    assert result.exit_code == 2
    assert "the trust verdict says APE may mislead" in result.output
    assert "Traceback" not in result.output


def test_tune_refuses_an_unknown_preset() -> None:
    result = _tune("--model", "DN", "--akf", "kalman", "--budget", "1", "--validate", "0")
    assert result.exit_code != 0 and "unknown AKF preset" in result.output
    assert "Traceback" not in result.output
