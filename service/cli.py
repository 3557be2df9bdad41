"""The ``apetune`` command line: thin wrappers over tuner/ and service/ (evo/cli style).

Every command turns a bad argument into a one-line ``error: ...`` on stderr and exit status 2.
"""

from __future__ import annotations

import csv
import json
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from service.commands import register as register_service_commands
from service.output_paths import prepare_output
from service.record_cli import record_app

app = typer.Typer(
    add_completion=False,
    pretty_exceptions_enable=False,
    no_args_is_help=True,
    help="APE Tuner: tune perception parameters by their approximate posterior error (APE), "
    "without ground truth.",
)
console = Console(stderr=True)
app.add_typer(record_app, name="record")


def fail(message: str) -> typer.Exit:
    """Print a one-line error and return the exit to raise."""
    # Escaped: an error about "[camera]" or "[0, 1]" must not be taken for rich markup.
    console.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)
    return typer.Exit(2)


@contextmanager
def user_errors() -> Iterator[None]:
    """Turn the library's ValueErrors (bad input) into one-line CLI errors."""
    try:
        yield
    except (ValueError, OSError) as exc:
        raise fail(str(exc)) from None


@contextmanager
def progress_bar(description: str, total: int) -> Iterator[Callable[..., None]]:
    """A rich progress bar; yields ``update(done, total=None, note='')``."""
    columns = (
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.fields[note]}"),
    )
    with Progress(*columns, console=console, transient=False) as bar:
        task = bar.add_task(description, total=total, note="")

        def update(done: int, total: int | None = None, note: str = "") -> None:
            bar.update(task, completed=done, total=total, note=note)

        yield update


def _system(system: str, model: str | None, context: str | None,
            recordings: Path | None = None, akf: str = "default"):
    """The in-process evaluator of ``--system`` in the context named by ``--model`` or
    ``--context``, whichever the system calls its contexts (``tuner.registry``); with
    ``recordings`` the built-in pipeline replays that folder's logs (any context); with the
    filter preset ``akf`` (``perception.akf.AKF_PRESETS``)."""
    from perception.akf import AKF_PRESETS, AKFConfig
    from tuner.odometry import load_recordings, replay_system
    from tuner.registry import SYSTEMS

    AKFConfig.preset(akf)  # raises the one-line error for an unknown name
    spec = SYSTEMS.get(system)
    # a preset's choices over the system's own filter settings (rate, bounds, windows)
    options = {} if akf == "default" else {"akf": spec.filter.akf_config(**AKF_PRESETS[akf])}
    if recordings is not None:
        sys_ = replay_system(load_recordings(recordings), **options)
        if sys_.name != system:
            raise ValueError(f"{recordings} holds {sys_.name} recordings, not {system}")
        if context and spec.normalise_context(context) != sys_.context:
            raise ValueError(f"{recordings} holds context {sys_.context!r}, not {context!r}")
        return sys_
    option = f"--{spec.context_label}"
    chosen = (model or context) if spec.context_label == "model" else context
    if not chosen:
        raise ValueError(f"{option} is required for --system {system} ({', '.join(spec.contexts)})")
    return spec.make(chosen, **options)


PILOT_SEED_OFFSET = 100
"""The filter pilot's seed is the run's + this: its executions are not the study's."""


def _chosen_filter(sys_: Any, choose: bool, seed: int) -> tuple[Any, dict[str, Any] | None]:
    """``--choose-filter``: ``sys_`` with the windows and acceleration bound that a pilot's
    likelihood chose (``tuner.windows.choose_filter``; no ground truth), said in one line."""
    if not choose:
        return sys_, None
    from dataclasses import replace

    from tuner.windows import PILOT_EXECUTIONS, PILOT_TRIALS, choose_filter

    if not hasattr(sys_, "akf"):
        raise ValueError(f"--choose-filter: {sys_.name} runs no filter of this product's")
    console = Console()
    with console.status(f"choosing the filter from a pilot of {PILOT_TRIALS} θ × "
                        f"{PILOT_EXECUTIONS} executions"):
        choice = choose_filter(sys_, seed=seed + PILOT_SEED_OFFSET)
    console.print(choice.describe())
    return replace(sys_, akf=choice.akf), choice.as_dict()


def _write_json(path: Path, payload: Any) -> None:
    path.write_text(json.dumps(payload, indent=2, default=_json_default) + "\n")


def _read_json(path: Path) -> Any:
    """A JSON file, or a one-line ValueError naming it."""
    try:
        return json.loads(Path(path).read_text())
    except UnicodeDecodeError:
        raise ValueError(f"{path} is not a JSON text file") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path} is not valid JSON: {exc.msg} (line {exc.lineno})") from None


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"cannot serialise {type(value).__name__}")


SystemOpt = Annotated[str, typer.Option(help="a system of the registry: sim, vo, lo")]
ModelOpt = Annotated[str | None, typer.Option(help="sim sensor model: DN, DNR or DNRC")]
ContextOpt = Annotated[
    str | None, typer.Option(help="vo: carpet|concrete; lo: clear|clutter")
]
RecordingsOpt = Annotated[
    Path | None,
    typer.Option(metavar="DIR", help="vo/lo: replay these recordings (apetune record import) "
                 "instead of simulating"),
]
AkfOpt = Annotated[str, typer.Option(help="filter preset: default (this product's) or paper "
                                         "(Eqs. 11-12 as printed)")]
ChooseFilterOpt = Annotated[bool, typer.Option(
    help="first choose the filter's windows and acceleration bound from a pilot of 5 θ × 4 "
    "executions by their likelihood (no ground truth; kept unless the evidence is clear)")]
TrajectoriesOpt = Annotated[
    Path | None,
    typer.Option(metavar="DIR", help="vo/lo: write the best trial's trajectories here as TUM "
                 "(the filter's estimate, the odometry, the ground truth; for evo_ape)"),
]


def _trajectories_folder(sys_: Any, folder: Path | None) -> Path | None:
    """Check ``--export-trajectories`` before the work: an odometry system and a writable
    folder."""
    if folder is None:
        return None
    from tuner.odometry import OdometrySystem

    if not isinstance(sys_, OdometrySystem):
        raise ValueError(f"--export-trajectories needs an odometry system (vo, lo), not "
                         f"{sys_.name}: it has no trajectory")
    return prepare_output(folder, directory=True)


def _export_trajectories(sys_: Any, params: dict, folder: Path, label: str) -> None:
    from tuner.trajectories import export_trajectories

    written = export_trajectories(sys_, params, folder, label=label)
    Console().print(f"wrote {len(written)} TUM files to {folder} (evo_ape tum "
                    f"{folder}/execution-000.truth.tum {folder}/execution-000.filter.tum -a)")


@app.command()
def study(
    out: Annotated[Path, typer.Option(help="output directory")],
    system: SystemOpt = "sim",
    model: ModelOpt = None,
    context: ContextOpt = None,
    recordings: RecordingsOpt = None,
    trials: Annotated[int, typer.Option(help="uniformly drawn trials")] = 100,
    local_trials: Annotated[int, typer.Option(help="trials within ±0.1 of the best")] = 30,
    executions: Annotated[int, typer.Option(help="executions per trial")] = 10,
    seed: int = 0,
    resamples: Annotated[int, typer.Option(help="bootstrap resamples per N")] = 100,
    akf: AkfOpt = "default",
    choose_filter: ChooseFilterOpt = False,
    export_trajectories: TrajectoriesOpt = None,
) -> None:
    """Run the paper's protocol (Sec. IV-D) and its analyses (Sec. IV-E)."""
    from service import figures
    from tuner.study import check_protocol, run_study, summarize

    with user_errors():
        if resamples < 1:
            raise ValueError("--resamples must be at least 1")
        check_protocol(trials, local_trials, executions)
        sys_ = _system(system, model, context, recordings, akf)
        prepare_output(out, directory=True)
        trajectories = _trajectories_folder(sys_, export_trajectories)
        sys_, chosen_filter = _chosen_filter(sys_, choose_filter, seed)
        total = trials + local_trials
        with progress_bar(f"study {sys_.label}", total) as update:
            result = run_study(
                sys_, trials, local_trials, executions, seed,
                progress=lambda d, t: update(d, t, "trials"),
            )
        summary = summarize(result, resamples=resamples,
                            ns=tuple(n for n in range(1, 10) if n <= max(executions, 1)))
        summary["akf"] = akf
        summary["chosen_filter"] = chosen_filter
    with user_errors():
        _write_json(out / "summary.json", summary)
        _write_trials_csv(out / "trials.csv", result)
        title = f"{sys_.label}, {summary['trials_run']} trials × {executions}"
        figures.tau_vs_n(summary["bootstrap"], out / "tau_vs_n.png", title)
        figures.partition(summary["partition"], out / "partition.png", title)
    _print_study(summary, out)
    if trajectories is not None and summary["best_trial"]:
        with user_errors():
            _export_trajectories(sys_, summary["best_trial"]["params"], trajectories,
                                 f"study's best trial #{summary['best_trial']['index']} by SSE")


def _write_trials_csv(path: Path, result) -> None:
    from perception.metrics import METRICS
    from service.report import param_label

    tm = result.trials
    names = result.system.space.names
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        # θ once, in physical units (the normalised coordinates are in summary.json); the
        # header carries the units, so a spreadsheet's columns say what they hold.
        space = result.system.space
        w.writerow(["trial", "phase", *[param_label(s) for s in space.specs],
                    *[f"{f} [{METRICS[f].unit}]" for f in ("sse", "ape", "sol", "aol")], "n_obs",
                    "dropped"])
        for k, theta in enumerate(result.thetas):
            params = space.to_physical(theta)
            w.writerow([
                k, "local" if result.local[k] else "global", *[params[n] for n in names],
                *[f"{getattr(tm, f)[k]:.6g}" for f in ("sse", "ape", "sol", "aol", "n_obs")],
                int(tm.dropped[k]),
            ])


def _print_study(summary: dict, out: Path) -> None:
    from perception.metrics import METRICS

    table = Table(title=f"{summary['system']}/{summary['context']}: Kendall τ-b vs mean SSE")
    for col in ("APE", "SOL", "AOL", "trials", "dropped", "seconds"):
        table.add_column(col, justify="right")
    tau = summary["kendall_tau"]
    table.add_row(*(f"{tau[a]:.3f}" for a in ("ape", "sol", "aol")),
                  str(summary["trials_run"]), str(summary["trials_dropped"]),
                  f"{summary['seconds']:.1f}")
    Console().print(table)
    best = summary["best_trial"]
    if best:
        Console().print(
            f"best trial #{best['index']}: RMS {best['rms']:.4f} (√SSE; m/s and rad/s mixed), "
            f"APE {best['ape']:.4g} {METRICS['ape'].unit}, "
            f"AOL {best['aol']:.3f} {METRICS['aol'].unit}, "
            f"observations {best['n_obs']:.0f}; params {best['params']}")
    chosen = summary.get("chosen_trial") or {}
    if chosen:
        picks = ", ".join(f"{a.upper()} #{chosen[a]['rank']:.0f}" for a in ("ape", "sol", "aol"))
        Console().print(f"each score's first trial, ranked by SSE: {picks} of "
                        f"{summary['trials_run'] - summary['trials_dropped']}")
    Console().print(f"wrote {out}/summary.json, trials.csv, tau_vs_n.png, partition.png")


@app.command()
def sweep(
    json_path: Annotated[Path, typer.Option("--json", help="output JSON file")],
    system: SystemOpt = "sim",
    model: ModelOpt = "DN",
    executions: Annotated[int, typer.Option(help="executions per radius")] = 100,
    seed: int = 0,
    plot: Annotated[Path | None, typer.Option(help="PNG (default: next to the JSON)")] = None,
    akf: AkfOpt = "default",
) -> None:
    """Sweep θ = r·e1 and show that SSE and APE grow together with r."""
    from perception.metrics import METRICS
    from service import figures
    from tuner.sweep import RADII, radial_sweep

    with user_errors():
        if system != "sim":
            raise ValueError("sweep needs --system sim: the optimum θ* = 0 is known only there")
        if executions < 1:
            raise ValueError(f"--executions must be at least 1, got {executions}")
        sys_ = _system(system, model, None, akf=akf)
        prepare_output(json_path)
        if plot is not None:
            prepare_output(plot)
        with progress_bar(f"sweep {sys_.label}", executions * len(RADII)) as update:
            result = radial_sweep(sys_, RADII, executions, seed, lambda d, t: update(d, t))
    with user_errors():
        _write_json(json_path, result)
        figures.sweep(result, plot or json_path.with_suffix(".png"), sys_.label)
    table = Table(title=f"{sys_.label} radial sweep ({executions} executions per r)")
    for col in ("r", *(f"{f.upper()} [{METRICS[f].unit}]" for f in ("sse", "ape", "sol", "aol")),
                "obs"):
        table.add_column(col, justify="right")
    for i, r in enumerate(result["r"]):
        table.add_row(f"{r:g}", *(f"{result[f][i]:.4g}" for f in ("sse", "ape", "sol", "aol")),
                      f"{result['n_obs'][i]:.0f}")
    Console().print(table)


@app.command()
def tune(
    system: SystemOpt = "sim",
    model: ModelOpt = None,
    context: ContextOpt = None,
    recordings: RecordingsOpt = None,
    objective: Annotated[str, typer.Option(help="ape, sse, sol or aol")] = "ape",
    strategy: Annotated[str, typer.Option(help="gp-bo, random or paper")] = "gp-bo",
    budget: Annotated[int, typer.Option(help="trials")] = 30,
    executions: Annotated[int, typer.Option(help="executions per trial (fixed policy)")] = 10,
    executions_policy: Annotated[str, typer.Option(
        help="fixed: --executions per trial; adaptive: --min-executions, more (up to "
        "--max-executions) only while a trial could still be the best")] = "fixed",
    min_executions: Annotated[int, typer.Option(help="adaptive: first executions")] = 2,
    max_executions: Annotated[int, typer.Option(help="adaptive: most executions")] = 10,
    baseline: Annotated[str | None, typer.Option(
        help="the robot's current parameters, run first as the reference: 'current' (the "
        "system's declared values) or name=value,... in physical units (unnamed ones: "
        "current)")] = None,
    warm_start: Annotated[list[Path] | None, typer.Option(
        help="an earlier campaign of the same system (its --json result, e.g. another "
        "context): its best θ start this campaign's initial design; repeatable")] = None,
    warm_size: Annotated[int, typer.Option(help="θ taken from the warm-start campaigns")] = 5,
    stop_ei_fraction: Annotated[float | None, typer.Option(
        help="stop early once the expected improvement stayed below this fraction of the best "
        "value for --stop-patience proposals (gp-bo)")] = None,
    stop_patience: Annotated[int, typer.Option(help="proposals for --stop-ei-fraction")] = 5,
    seed: int = 0,
    validate: Annotated[int, typer.Option(help="fresh executions to validate the best θ")] = 50,
    acquisition: Annotated[str | None, typer.Option(help="gp-bo: EI, gp_hedge or LCB")] = None,
    json_path: Annotated[Path | None, typer.Option("--json", help="write the result here")] = None,
    akf: AkfOpt = "default",
    choose_filter: ChooseFilterOpt = False,
    drop_untrusted: Annotated[bool, typer.Option(
        help="treat a trial whose trust verdict says APE may mislead as dropped (it cannot "
        "be best)")] = False,
    export_trajectories: TrajectoriesOpt = None,
) -> None:
    """Tune in-process: a campaign of BUDGET trials, then validate the best θ with SSE.
    Every trial's consistency diagnostics give it a trust verdict (tuner.trust)."""
    from perception.metrics import METRICS
    from service.report import fmt_positive_ci
    from tuner import objectives, trust, tuning
    from tuner.campaign import StopRule, warm_thetas
    from tuner.executions import ExecutionPolicy
    from tuner.strategies import make_strategy

    with user_errors():
        if budget < 1:
            raise ValueError(f"--budget must be at least 1, got {budget}")
        if executions < 1:
            raise ValueError(f"--executions must be at least 1, got {executions}")
        if executions_policy not in ("fixed", "adaptive"):
            raise ValueError(f"--executions-policy must be fixed or adaptive, got "
                             f"{executions_policy!r}")
        policy = ExecutionPolicy.parse(
            {"policy": "adaptive", "min": min_executions, "max": max_executions}
            if executions_policy == "adaptive" else {"policy": "fixed", "n": executions})
        obj = objectives.parse_objective(objective)
        sys_ = _system(system, model, context, recordings, akf)
        if hasattr(sys_, "diagnostics"):
            sys_.diagnostics = True  # the trust verdict reads them
        objectives.require_ground_truth(obj, sys_.has_ground_truth)
        if recordings is not None:
            # Replayed logs are the same executions again, not fresh ones: no validation.
            validate = 0
        base_theta = None
        if baseline is not None:
            from tuner.registry import SYSTEMS

            given = None if baseline.strip() == "current" else tuning.parse_params(baseline)
            base_theta = tuning.baseline_theta(sys_.space, given, SYSTEMS.get(system).current)
        earlier = [tuning.campaign_from_result(_read_json(p), sys_) for p in warm_start or []]
        warm = warm_thetas(earlier, warm_size)
        stop = None if stop_ei_fraction is None else StopRule(stop_ei_fraction, stop_patience)
        options = {"acq_func": acquisition} if acquisition else {}
        # Bad strategy names and options fail here, before the progress bar is drawn.
        make_strategy(strategy, seed, sys_.space.dim, **options)
        if json_path:
            prepare_output(json_path)
        trajectories = _trajectories_folder(sys_, export_trajectories)
        sys_, chosen_filter = _chosen_filter(sys_, choose_filter, seed)
        start = time.perf_counter()
        with progress_bar(f"tune {sys_.label} by {obj.value}", budget) as update:
            campaign = tuning.run_campaign(
                sys_, obj.value, strategy, budget, executions, seed,
                progress=lambda d, b, best: update(
                    d, b,
                    "" if best is None
                    else f"best {obj.value} {best:.4g} {METRICS[obj.value].unit}"),
                policy=policy, baseline=base_theta, warm_start=warm, stop=stop,
                drop_untrusted=drop_untrusted, **options,
            )
        best = campaign.best()
        if best is None:
            raise ValueError(
                "every trial was dropped (an execution without observations"
                + (", or the trust verdict says APE may mislead" if drop_untrusted else "")
                + "): no parameters to recommend")
        check = base_check = None
        if validate and sys_.has_ground_truth:
            check = tuning.validate(sys_, best.theta, validate, seed)
            if base_theta is not None:  # same seed: the same fresh executions as the choice
                base_check = tuning.validate(sys_, base_theta, validate, seed)
    base = campaign.baseline_record()
    verdicts = [trust.judge(r.metrics) for r in campaign.records]
    judged = [v for v in verdicts if v is not None]
    best_verdict = trust.judge(best.metrics)
    payload = {
        "system": sys_.name, "context": sys_.context, "objective": obj.value,
        "strategy": strategy, "budget": budget, "executions": executions,
        "executions_policy": policy.as_dict(),
        "executions_used": tuning.executions_used(campaign), "seed": seed,
        "seconds": round(time.perf_counter() - start, 3),
        "best": {"theta": best.theta.tolist(), "params": sys_.space.to_physical(best.theta),
                 "objective": best.raw(obj), "metrics": dict(best.metrics)},
        "validation": check.as_dict() if check else None,
        "warm_start": [t.tolist() for t in warm], "chosen_filter": chosen_filter,
        "trials_run": len(campaign.trials), "stopped": campaign.stopped,
        "baseline": None if base is None else {
            "theta": base.theta.tolist(), "params": sys_.space.to_physical(base.theta),
            "objective": base.raw(obj), "metrics": dict(base.metrics), "dropped": base.dropped,
            "validation": base_check.as_dict() if base_check else None,
            "improvement": campaign.improvement(),
        },
        "history": [
            {"trial": i, "theta": r.theta.tolist(), "metrics": dict(r.metrics),
             "dropped": r.dropped, "objective": r.raw(obj), "executions": r.executions,
             "role": r.role, "trust": trust.verdict_dict(v)}
            for i, (r, v) in enumerate(zip(campaign.records, verdicts, strict=True))
        ],
        "akf": akf, "drop_untrusted": drop_untrusted,
        "trust": {"campaign": trust.campaign_verdict(judged),
                  "best": trust.verdict_dict(best_verdict)},
    }
    if json_path:
        with user_errors():
            _write_json(json_path, payload)
    out = Console()
    out.print(f"best θ {np.round(best.theta, 3).tolist()} ({obj.value} = {best.raw(obj):.4g} "
              f"{METRICS[obj.value].unit})")
    out.print(f"params {payload['best']['params']}")
    out.print(f"{len(campaign.trials)} trials, {payload['executions_used']} executions "
              f"({'adaptive' if policy.adaptive else 'fixed'})")
    out.print(f"stopped early: {campaign.stopped}" if campaign.stopped
              else f"ran the whole budget of {budget} trials")
    if best_verdict is not None:
        out.print(f"trust (best trial): {best_verdict.text}", markup=False)
        out.print(f"trust (campaign): {payload['trust']['campaign']['text']}", markup=False)
    else:
        out.print("trust: no consistency diagnostics for this system (no verdict)")
    if check:
        out.print(f"validation SSE {check.sse_mean:.4g} {METRICS['sse'].unit} (95% CI "
                  f"{fmt_positive_ci(*check.sse_ci95)}, {check.executions} executions)")
    if base is not None:
        for line in _baseline_lines(base, best, base_check, check):
            out.print(line)
    if trajectories is not None:
        with user_errors():
            _export_trajectories(sys_, payload["best"]["params"], trajectories,
                                 f"best trial of a {obj.value} campaign")


def _baseline_lines(base: Any, best: Any, base_check: Any, check: Any) -> list[str]:
    """The choice against the baseline: APE always, SSE when there is ground truth."""
    from perception.metrics import METRICS

    unit = METRICS["sse"].unit
    if base.dropped:
        return ["baseline: every execution must see observations; it was dropped, so there "
                "is no reference to compare with"]
    lines = []
    if best is base:
        lines.append("the baseline is still the best trial: no parameters beat it")
    for key in ("ape", "sse"):
        b, c = base.metrics.get(key), best.metrics.get(key)
        if b is None or c is None or not (np.isfinite(b) and np.isfinite(c)) or c <= 0:
            continue
        lines.append(f"baseline {key.upper()} {b:.4g} {unit} → {c:.4g} (trial means): "
                     f"{b / c:.2f}× {'lower' if b >= c else 'HIGHER'}")
    if base_check and check:
        b, c = base_check.sse_mean, check.sse_mean
        lines.append(f"baseline validation SSE {b:.4g} {unit} → {c:.4g} ({check.executions} "
                     f"fresh executions each): {b / c:.2f}× {'lower' if b >= c else 'HIGHER'}")
    return lines


def main() -> None:  # pragma: no cover - console entry point
    app()


# server/agent/report/demo: service/commands.py (the agent's own command is robot_agent.cli)
register_service_commands(app)

if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
