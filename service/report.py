"""The data behind the web report: one campaign (``/campaigns/{id}``) or two side by side
(``/compare``), as plain JSON-safe dicts, and their rendering to HTML.

The same dict feeds three things, so they always agree: the page's first render (Jinja2,
``service/templates``), its live updates (the page polls ``/api/campaigns/{id}/report`` or
``/api/compare`` and applies the new dict without a reload, ``service/static/report.js``), and
the self-contained file of ``apetune report`` (the dict, the CSS and plotly.js inlined).

A report dict has
  ``display``  every number or word the page shows, already formatted (by :func:`fmt` here, so
               the page and its updates format alike); elements carry ``data-bind="key"``;
  ``flags``    booleans that show or hide sections (``data-show-if="flag"``); ``live`` says
               whether anything can still change (the page polls only then);
  ``figures``  complete Plotly figures ``{"data": [...], "layout": {...}}`` by name;
  ``urls``     where the page polls and links to (None in a self-contained file);
plus raw values (campaign, best, validation) for programs.

Analyses follow the paper's Sec. IV-E over the campaign's *kept* trials: completed, not
dropped, with SSE, APE, SOL and AOL all defined. Kendall τ-b of each approach against mean SSE
(``tuner.analysis.taus``), the r-partition curves (Fig. 4, ``tuner.analysis.partitions``) and
the bootstrap of τ against N executions per trial (Fig. 3, ``tuner.analysis.bootstrap_taus``,
100 resamples, N = 1..executions_per_trial). They need ground truth, i.e. agents that reported
SSE; without it the page says so.

The verdict of a comparison (:func:`verdict`) is defined in its docstring and in
docs/METHOD.md.
"""

from __future__ import annotations

import copy
import json
import math
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from functools import lru_cache
from pathlib import Path
from typing import Any
from urllib.parse import urlencode

import numpy as np
from scipy import stats

from perception.metrics import METRICS, ExecutionMetrics
from perception.params import ParamSpace
from service import paging
from service.engine import (
    BestTrial,
    CampaignSpec,
    CampaignView,
    Conflict,
    Engine,
    NotFound,
    ValidationView,
)
from service.storage import (
    ACTIVE_STATUSES,
    VALIDATION,
    CampaignRow,
    ExecutionRow,
    FailureRow,
    TrialRow,
)
from tuner import analysis, importance, objectives, params_file, trust
from tuner.registry import SYSTEMS
from tuner.spread import ALPHA, Spread, execution_spread
from tuner.strategies import STRATEGY_NAMES

TEMPLATES = Path(__file__).with_name("templates")
STATIC = Path(__file__).with_name("static")

PARTITION_RS = analysis.PARTITION_RS
BOOTSTRAP_RESAMPLES = analysis.BOOTSTRAP_RESAMPLES
DEFAULT_MARGIN = 0.10
"""Non-inferiority margin of :func:`verdict`: "as good" allows a mean SSE up to 10% higher."""

COLORS = {"sse": "#222222", "ape": "#1f77b4", "sol": "#ff7f0e", "aol": "#2ca02c"}
LABELS = {"sse": "SSE (ground truth)", "ape": "APE", "sol": "SOL", "aol": "AOL"}
#: The unit of each metric as shown to a person, from the metrics registry (the one place
#: units are declared), for templates and figures.
UNITS: dict[str, str] = {name: spec.unit for name, spec in METRICS.items()}
SIDE_COLORS = {"a": "#1f77b4", "b": "#444444"}
DASH = "—"


class NotACampaign(NotFound):
    """The id is a validation's; its report is its parent campaign's (``parent_id``)."""

    def __init__(self, campaign_id: int, parent_id: int) -> None:
        super().__init__(f"campaign {campaign_id} is a validation of campaign {parent_id}")
        self.parent_id = parent_id


class SameCampaign(ValueError):
    """A comparison of a campaign with itself: there is nothing to compare."""

    def __init__(self, campaign_id: int) -> None:
        super().__init__(f"cannot compare campaign {campaign_id} with itself: choose two "
                         "different campaigns (a != b)")
        self.campaign_id = campaign_id


# -- formatting -----------------------------------------------------------------------------


def fmt(value: Any, digits: int = 4) -> str:
    """A number as the pages show it: ``digits`` significant digits, ints as ints, ``—`` for
    missing or non-finite values."""
    if value is None or isinstance(value, bool):
        return DASH if value is None else str(value)
    if isinstance(value, int | np.integer):
        return str(int(value))
    try:
        v = float(value)
    except (TypeError, ValueError):
        return str(value)
    if not math.isfinite(v):
        return DASH
    return f"{v:.{digits}g}"


def unit(metric: str) -> str:
    """The unit of metric ``metric`` (``sse``, ``ape``, ``sol``, ``aol``, any case)."""
    return UNITS[metric.lower()]


def with_unit(label: str, metric: str) -> str:
    """``label [unit]``: an axis title or column header of a metric."""
    return f"{label} [{unit(metric)}]"


def param_label(spec: Any) -> str:
    """A parameter's name with its unit, for axes and column headers."""
    return f"{spec.name} [{spec.unit}]" if spec.unit else f"{spec.name} [dimensionless]"


def fmt_positive_ci(lo: float, hi: float, digits: int = 4) -> str:
    """The t-interval ``lo .. hi`` of the mean of a positive quantity (SSE): a lower bound
    below 0 is impossible for it, so it is shown as 0 and said so."""
    if lo < 0:
        return f"0 .. {fmt(hi, digits)} (lower bound {fmt(lo, 3)} clipped at 0)"
    return f"{fmt(lo, digits)} .. {fmt(hi, digits)}"


def fmt_tau(value: float | None) -> str:
    return DASH if value is None or not math.isfinite(value) else f"{value:.3f}"


def fmt_pct(value: float | None, digits: int = 1) -> str:
    return DASH if value is None or not math.isfinite(value) else f"{100 * value:.{digits}f}%"


def fmt_time(value: datetime | None) -> str:
    return DASH if value is None else value.astimezone(UTC).strftime("%Y-%m-%d %H:%M:%S UTC")


def _finite(value: Any) -> float | None:
    if value is None or isinstance(value, bool):
        return None
    v = float(value)
    return v if math.isfinite(v) else None


def json_safe(value: Any) -> Any:
    """``value`` with NaN/inf as None, numpy scalars as Python ones, datetimes as ISO text."""
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        return _finite(value)
    if isinstance(value, datetime):
        return value.isoformat()
    return value


# -- analyses -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Analyses:
    """Sec. IV-E over the kept trials of one campaign."""

    n_kept: int
    sse: list[float]
    ape: list[float]
    seqs: list[int]
    taus: dict[str, float]
    partitions: dict[str, list[float]]
    #: ``{N: {approach: (mean, std)}}``, N = 1..executions_per_trial
    bootstrap: dict[int, dict[str, tuple[float, float]]]


# A bootstrap is 100 resamples x N x 3 τ-b: 0.1 s of CPU for 30 trials, 0.4 s for 1,000, and
# a live page polls every 2 s: keep results until the campaign's completed trials change.
_CACHE: OrderedDict[tuple[Any, ...], Analyses] = OrderedDict()
#: whole campaign reports by everything they depend on (``campaign_report``); never modified
_REPORTS: OrderedDict[tuple[Any, ...], dict[str, Any]] = OrderedDict()
_CACHE_SIZE = 32
_CACHE_LOCK = threading.Lock()


def _trial_means(trials: Sequence[TrialRow]) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Trial means (K,) of the ranked metrics (NaN where undefined) and ``dropped`` (K,)."""
    means = {f: np.array([np.nan if (v := _finite(t.metrics.get(f))) is None else v
                          for t in trials]) for f in analysis.RANKED}
    return means, np.array([t.dropped for t in trials], dtype=bool)


def n_kept(completed: Sequence[TrialRow]) -> int:
    """How many completed trials the analyses keep (``tuner.analysis.kept_trials``)."""
    return int(analysis.kept_trials(*_trial_means(completed)).size)


def analyses(
    store_key: Any,
    c: CampaignRow,
    completed: Sequence[TrialRow],
    executions: Callable[[], Sequence[ExecutionRow]],
    *,
    resamples: int = BOOTSTRAP_RESAMPLES,
) -> Analyses | None:
    """The analyses of ``completed`` trials (``tuner.analysis.ranking_analysis``, the same
    as ``apetune study``), or None with fewer than two kept trials.

    ``executions()`` is only called (the per-execution rows are only read) when the result is
    not cached; ``store_key`` tells databases apart in the cache.
    """
    means, dropped = _trial_means(completed)
    kept_idx = analysis.kept_trials(means, dropped)
    if kept_idx.size < 2:
        return None
    kept = [completed[i] for i in kept_idx]
    key = (store_key, c.id, len(kept), max(t.id for t in kept), resamples,
           max(t.completed_at for t in kept if t.completed_at is not None))
    with _CACHE_LOCK:
        hit = _CACHE.get(key)
        if hit is not None:
            _CACHE.move_to_end(key)
            return hit
    n_exec = c.executions_per_trial
    per = _per_execution(completed, executions(), n_exec) if n_exec >= 1 else None
    an = analysis.ranking_analysis(
        means, dropped, per, range(1, n_exec + 1), np.random.default_rng(c.seed + 1), resamples
    )
    result = Analyses(
        n_kept=len(kept), sse=an.means["sse"].tolist(), ape=an.means["ape"].tolist(),
        seqs=[t.seq for t in kept], taus=an.taus,
        partitions={k: v.tolist() for k, v in an.partitions.items()}, bootstrap=an.bootstrap,
    )
    with _CACHE_LOCK:
        _CACHE[key] = result
        while len(_CACHE) > _CACHE_SIZE:
            _CACHE.popitem(last=False)
    return result


def _per_execution(
    trials: Sequence[TrialRow], rows: Iterable[ExecutionRow], n_exec: int
) -> ExecutionMetrics:
    """Metrics shaped (K, N) of ``trials``; NaN where a value is undefined."""
    index = {t.id: k for k, t in enumerate(trials)}
    arrays = {f: np.full((len(trials), n_exec), np.nan) for f in ("sse", "ape", "sol", "aol")}
    n_obs = np.zeros((len(trials), n_exec))
    for e in rows:
        k = index.get(e.trial_id)
        if k is None or not 0 <= e.index < n_exec:
            continue
        for f in ("sse", "ape", "sol", "aol"):
            v = getattr(e, f)
            if v is not None:
                arrays[f][k, e.index] = v
        n_obs[k, e.index] = e.n_obs
    return ExecutionMetrics(n_obs=n_obs, **arrays)


def best_so_far(objective: str, values: Sequence[float | None]) -> list[float | None]:
    """Running best of raw objective values (min, or max for SOL/AOL); None before the first."""
    maximise = objectives.parse_objective(objective).maximise
    out: list[float | None] = []
    best: float | None = None
    for v in values:
        if v is not None and (best is None or (v > best if maximise else v < best)):
            best = v
        out.append(best)
    return out


# -- the verdict ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Verdict:
    """Outcome of :func:`verdict`: ``better``, ``as_good``, ``worse``, ``inconclusive`` or
    ``pending`` (a validation is missing or unfinished)."""

    outcome: str
    headline: str
    detail: str
    margin: float
    mean_a: float | None = None
    mean_b: float | None = None
    diff: float | None = None
    diff_ci95: tuple[float, float] | None = None
    ratio: float | None = None
    df: float | None = None
    p_value: float | None = None


def welch(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, float, float, float]:
    """Welch's t for mean(a) - mean(b): ``(diff, ci_low, ci_high, df, two-sided p)``, 95%."""
    x, y = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    va, vb = x.var(ddof=1) / len(x), y.var(ddof=1) / len(y)
    diff = float(x.mean() - y.mean())
    se = math.sqrt(va + vb)
    if se == 0.0:
        return diff, diff, diff, math.inf, 0.0 if diff else 1.0
    df = (va + vb) ** 2 / (va**2 / (len(x) - 1) + vb**2 / (len(y) - 1))
    half = float(stats.t.ppf(0.975, df)) * se
    p = float(2 * stats.t.sf(abs(diff) / se, df))
    return diff, diff - half, diff + half, float(df), p


def verdict(
    a: Sequence[float] | None,
    b: Sequence[float] | None,
    *,
    margin: float = DEFAULT_MARGIN,
    label_a: str = "A",
    label_b: str = "B",
) -> Verdict:
    """Is A as good as B? From the per-execution SSE of their validations (lower is better).

    The rule, a non-inferiority test on Welch's 95% interval [lo, hi] of the difference of
    mean SSE ``d = mean_A - mean_B``, with margin ``δ = margin · mean_B`` (10% by default):

    * ``better``: hi < 0, A's mean SSE is lower with 95% confidence;
    * ``as_good``: hi ≤ δ, A's mean SSE is at most ``margin`` above B's with 95% confidence
      (this includes a difference too small to tell from zero, if the interval is narrow);
    * ``worse``: lo > δ, A's mean SSE is more than ``margin`` above B's with 95% confidence;
    * ``inconclusive``: otherwise (the interval straddles δ); more executions narrow it;
    * ``pending``: either side has fewer than two SSE values.
    """
    pct = f"{100 * margin:g} %"
    u = UNITS["sse"]
    if a is None or b is None or len(a) < 2 or len(b) < 2:
        missing = [n for n, v in ((label_a, a), (label_b, b)) if v is None or len(v) < 2]
        return Verdict(
            "pending", "No verdict yet",
            f"Validation SSE is still missing for {' and '.join(missing)}: the verdict needs "
            "a finished validation (at least 2 executions) of both campaigns.",
            margin,
        )
    mean_a, mean_b = float(np.mean(a)), float(np.mean(b))
    diff, lo, hi, df, p = welch(a, b)
    delta = margin * mean_b
    ratio = mean_a / mean_b if mean_b else None
    if ratio is None or ratio == 1.0:
        relation = f"the same as {label_b}"
    else:
        relation = (f"{100 * abs(ratio - 1.0):.1f} % {'above' if ratio > 1 else 'below'} "
                    f"{label_b} ({fmt(mean_b, 3)} {u})")
    common = (
        f"{label_a}: mean validation SSE {fmt(mean_a, 3)} {u}, {relation}. "
        f"95 % Welch interval of the difference: {fmt(lo, 3)} .. {fmt(hi, 3)} {u}; "
        f"the margin is +{fmt(delta, 3)} {u} ({pct} of {label_b}'s mean)."
    )
    if hi < 0:
        outcome, headline = "better", f"{label_a} is better than {label_b}"
    elif hi <= delta:
        outcome, headline = "as_good", f"{label_a} is as good as {label_b}"
        if lo > 0:
            common += f" {label_b} is slightly but significantly better, by less than {pct}."
    elif lo > delta:
        outcome, headline = "worse", f"{label_a} is worse than {label_b}"
    else:
        outcome, headline = "inconclusive", f"Inconclusive: {label_a} against {label_b}"
        common += (f" The interval straddles the margin, so the data cannot tell whether "
                   f"{label_a} is within {pct} of {label_b}; validate with more executions.")
    return Verdict(outcome, headline, common, margin, mean_a, mean_b, diff, (lo, hi), ratio,
                   df, p)


# -- figures --------------------------------------------------------------------------------


def _layout(title: str, xtitle: str, ytitle: str, **extra: Any) -> dict[str, Any]:
    layout: dict[str, Any] = {
        "title": {"text": title, "font": {"size": 14}, "x": 0.02, "xanchor": "left"},
        "xaxis": {"title": {"text": xtitle}, "gridcolor": "#e5e5e5", "zeroline": False},
        "yaxis": {"title": {"text": ytitle}, "gridcolor": "#e5e5e5", "zeroline": False},
        "margin": {"l": 70, "r": 20, "t": 36, "b": 96},
        "height": 380,
        "paper_bgcolor": "#ffffff",
        "plot_bgcolor": "#ffffff",
        "font": {"family": "system-ui, -apple-system, Segoe UI, Roboto, sans-serif", "size": 12},
        # Below the axis title: above the plot it collides with the title in narrow columns.
        "legend": {"orientation": "h", "x": 0, "xanchor": "left", "y": -0.3, "yanchor": "top"},
        "hovermode": "closest",
    }
    for axis in ("xaxis", "yaxis"):
        layout[axis].update(extra.pop(axis, {}))
    layout.update(extra)
    if layout.get("showlegend") is False:
        layout["margin"]["b"], layout["height"] = 56, 340
    return layout


def _log_ok(values: Iterable[float | None]) -> bool:
    vals = [v for v in values if v is not None]
    return bool(vals) and all(v > 0 for v in vals)


def _axis(values: Iterable[float | None], log: bool) -> dict[str, Any]:
    """A linear axis, or a log axis whose ticks read as numbers (0.02, not Plotly's bare 2)."""
    vals = [v for v in values if v is not None and v > 0]
    if not log or not vals:
        return {"type": "linear"}
    decades = math.log10(max(vals) / min(vals))
    # Labelled ticks: one per decade over a wide range (grid lines in between), else at 1, 2
    # and 5, or at every digit within less than a decade.
    if decades > 1.5:
        return {"type": "log", "tickformat": ".2~g", "dtick": 1,
                "minor": {"showgrid": True, "gridcolor": "#f2f2f2"}}
    axis: dict[str, Any] = {"type": "log", "tickformat": ".2~g",
                            "dtick": "D2" if decades > 0.7 else "D1"}
    if decades < 0.4:
        # Plotly pads one value (or a narrow spread) by a decade each side; keep it readable.
        lo, hi = math.log10(min(vals)), math.log10(max(vals))
        axis["range"] = [lo - 0.3, hi + 0.3]
    return axis


def _empty(title: str, message: str) -> dict[str, Any]:
    """A figure with nothing to plot: no axes (an empty Plotly axis shows a made-up −1..4
    range), only ``message``."""
    layout = _layout(title, "", "", showlegend=False,
                     xaxis={"visible": False}, yaxis={"visible": False})
    layout["annotations"] = [{"text": message, "showarrow": False, "xref": "paper",
                              "yref": "paper", "x": 0.5, "y": 0.5, "font": {"color": "#646970"}}]
    return {"data": [], "layout": layout}


def _trials_url(c: CampaignRow) -> str:
    """The ``meta`` of a trace of trials: where their pages are (report.js opens
    ``meta/customdata[0]`` on a click, on a served page)."""
    return f"/campaigns/{c.id}/trials"


def _trial_point(t: TrialRow, space: ParamSpace) -> list[Any]:
    """``customdata`` of a plotted trial: ``[trial id, seq, *physical params]``; report.js
    opens the trial's page on a click (``_trials_url``), the hover shows θ."""
    return [t.id, t.seq, *(_short(t.params.get(s.name)) for s in space.specs)]


def _short(value: Any) -> Any:
    """A float to 6 significant digits: what a page shows (4) with room to sort, at half the
    JSON of a full repr (1,000 trials x 6 parameters per figure and in the table)."""
    if isinstance(value, float) and math.isfinite(value):
        return float(f"{value:.6g}")
    return value


def _theta_hover(space: ParamSpace) -> str:
    """The θ lines of a hover over points carrying :func:`_trial_point` customdata."""
    lines = []
    for i, spec in enumerate(space.specs):
        value = f"%{{customdata[{i + 2}]:.4~g}}" if spec.kind == "float" else (
            f"%{{customdata[{i + 2}]}}")
        lines.append(f"{spec.name} = {value}{' ' + spec.unit if spec.unit else ''}")
    return "<br>".join(lines)


def convergence_figure(c: CampaignRow, completed: Sequence[TrialRow],
                       color: str = COLORS["ape"]) -> dict[str, Any]:
    """Objective of each completed trial (completion order) and the best so far: 2 traces,
    and a third marking the dropped trials (or invalid values) at the top of the plot."""
    obj = objectives.parse_objective(c.objective)
    space = SYSTEMS.get(c.system).space
    name = obj.value.upper()
    better = "higher" if obj.maximise else "lower"
    title = f"Convergence: trial {name} ({better} is better)"
    if not completed:
        return _empty(title, "No trial has completed yet.")
    xs = list(range(1, len(completed) + 1))
    values: list[float | None] = []
    for t in completed:
        v = _finite(t.objective_value)
        values.append(None if t.dropped or not objectives.is_valid_raw(obj, v) else v)
    best = best_so_far(c.objective, values)
    pts = [(x, v, t) for x, v, t in zip(xs, values, completed, strict=True) if v is not None]
    gone = [(x, t) for x, v, t in zip(xs, values, completed, strict=True) if v is None]
    u = unit(obj.value)
    data = [
        {
            "type": "scatter", "mode": "markers", "name": f"{name} of each trial",
            "x": [p[0] for p in pts], "y": [p[1] for p in pts],
            "customdata": [_trial_point(p[2], space) for p in pts], "meta": _trials_url(c),
            "hovertemplate": "trial %{customdata[1]}<br>" + name + " %{y:.4g} " + u + "<br>"
            + _theta_hover(space) + "<extra>click: open the trial</extra>",
            "marker": {"color": color, "size": 6, "opacity": 0.7},
        },
        {
            "type": "scatter", "mode": "lines", "name": "best so far", "x": xs, "y": best,
            "line": {"color": "#d62728", "width": 2, "shape": "hv"},
            "hovertemplate": "best %{y:.4g} " + u + "<extra></extra>",
        },
    ]
    log = not obj.maximise and _log_ok(values)
    yaxis = _axis(values, log)
    if gone:
        # No value to plot: a mark on the top edge (paper coordinates would leave the legend
        # without it), so a dropped trial is a visible gap, not a silent one.
        shown = [v for v in values if v is not None]
        top = (max(shown) if not obj.maximise else min(shown)) if shown else 1.0
        data.append({
            "type": "scatter", "mode": "markers", "name": "dropped (no value)",
            "x": [g[0] for g in gone], "y": [top] * len(gone),
            "customdata": [_trial_point(g[1], space) for g in gone], "meta": _trials_url(c),
            "hovertemplate": "trial %{customdata[1]} dropped: "
            + ("an execution had no observations" if any(g[1].dropped for g in gone)
               else "no valid value") + "<br>" + _theta_hover(space)
            + "<extra>click: open the trial</extra>",
            "marker": {"color": "#b32d2e", "symbol": "x-thin-open", "size": 10,
                       "line": {"width": 2}},
        })
    layout = _layout(
        title, "trials completed", with_unit(f"trial mean {name}", obj.value),
        xaxis={"dtick": 1} if len(xs) <= 12 else {}, yaxis=yaxis,
    )
    return {"data": data, "layout": layout}


def ape_sse_figure(an: Analyses, kept: Sequence[TrialRow] | None = None,
                   space: ParamSpace | None = None) -> dict[str, Any]:
    """APE against SSE of each kept trial, log-log when both are positive, with the line
    y = x (same unit on both axes: a point on it is a filter whose own error estimate equals
    its real error; below it the filter is over-confident): 2 traces."""
    point: dict[str, Any] = {
        "type": "scatter", "mode": "markers", "name": "trials",
        "x": an.sse, "y": an.ape, "text": [f"trial {s}" for s in an.seqs],
        "hovertemplate": "%{text}<br>SSE %{x:.4g} " + UNITS["sse"] + "<br>APE %{y:.4g} "
        + UNITS["ape"] + "<extra></extra>",
        "marker": {"color": COLORS["ape"], "size": 6, "opacity": 0.7},
    }
    if kept is not None and space is not None:
        point["customdata"] = [_trial_point(t, space) for t in kept]
        point["meta"] = f"/campaigns/{kept[0].campaign_id}/trials" if kept else None
        point["hovertemplate"] = ("trial %{customdata[1]}<br>SSE %{x:.4g} " + UNITS["sse"]
                                  + "<br>APE %{y:.4g} " + UNITS["ape"] + "<br>"
                                  + _theta_hover(space) + "<extra>click: open the trial</extra>")
    both = [v for v in (*an.sse, *an.ape) if v is not None and math.isfinite(v)]
    log = _log_ok(an.sse) and _log_ok(an.ape)
    lo, hi = (min(both), max(both)) if both else (0.0, 1.0)
    diagonal = {
        "type": "scatter", "mode": "lines", "name": "y = x (APE equals SSE)", "x": [lo, hi],
        "y": [lo, hi], "line": {"color": "#888888", "dash": "dot", "width": 1.5},
        "hoverinfo": "skip",
    }
    # The same axis on both sides, so that y = x is the diagonal.
    axis = _axis(both, log)
    layout = _layout(
        f"APE against SSE ({an.n_kept} trials, τ-b {fmt_tau(an.taus['ape'])})",
        with_unit("trial mean SSE (ground truth)", "sse"), with_unit("trial mean APE", "ape"),
        xaxis=dict(axis), yaxis=dict(axis),
    )
    return {"data": [point, diagonal], "layout": layout}


def partition_figure(an: Analyses) -> dict[str, Any]:
    """Fig. 4: mean SSE of the top 1 - r trials by each approach: 4 traces. SSE, the ideal,
    comes first as a wide pale band, so that an approach on top of it (APE often is) still
    shows both: the band around a thin line."""
    data = []
    symbols = {"ape": "circle", "sol": "square", "aol": "diamond"}
    for name in ("sse", "ape", "sol", "aol"):
        trace: dict[str, Any] = {
            "type": "scatter", "mode": "lines+markers", "name": LABELS[name],
            "x": list(PARTITION_RS), "y": an.partitions[name],
            "hovertemplate": LABELS[name] + "<br>r %{x}<br>mean SSE %{y:.4g} " + UNITS["sse"]
            + "<extra></extra>",
        }
        if name == "sse":
            trace.update(mode="lines", line={"color": _rgba(COLORS["sse"], 0.25), "width": 9})
        else:
            trace.update(line={"color": COLORS[name], "width": 2},
                         marker={"size": 6, "symbol": symbols[name]})
        data.append(trace)
    values = [v for curve in an.partitions.values() for v in curve]
    spread = (max(values) / min(values)) if _log_ok(values) else 1.0
    layout = _layout(
        "r-partitions: mean SSE of the top 1 − r trials by each approach",
        "partition r (top 1 − r of the trials kept)", with_unit("mean SSE", "sse"),
        yaxis=_axis(values, spread > 10),
    )
    return {"data": data, "layout": layout}


def bootstrap_figure(an: Analyses) -> dict[str, Any]:
    """Fig. 3: mean τ-b over bootstrap datasets against N, ±3σ bands: 6 traces (3 bands first)."""
    ns = sorted(an.bootstrap)
    bands, lines = [], []
    for a in analysis.APPROACHES:
        mean = [an.bootstrap[n][a][0] for n in ns]
        std = [an.bootstrap[n][a][1] for n in ns]
        hi = [m + 3 * s for m, s in zip(mean, std, strict=True)]
        lo = [m - 3 * s for m, s in zip(mean, std, strict=True)]
        bands.append({
            "type": "scatter", "mode": "lines", "name": f"{LABELS[a]} ±3σ", "x": ns + ns[::-1],
            "y": hi + lo[::-1], "fill": "toself", "fillcolor": _rgba(COLORS[a], 0.15),
            "line": {"width": 0}, "hoverinfo": "skip", "showlegend": False,
        })
        lines.append({
            "type": "scatter", "mode": "lines+markers", "name": LABELS[a], "x": ns, "y": mean,
            "line": {"color": COLORS[a]}, "customdata": std,
            "hovertemplate": LABELS[a] + "<br>N %{x}<br>τ %{y:.3f} ± %{customdata:.3f}"
            "<extra></extra>",
        })
    layout = _layout(
        f"Bootstrap τ-b against N ({BOOTSTRAP_RESAMPLES} resamples per N)",
        "executions per trial N", "Kendall τ-b vs mean SSE [unitless]",
        xaxis={"dtick": 1}, yaxis={"range": [-1.05, 1.05]},
    )
    return {"data": bands + lines, "layout": layout}


def validation_figure(sides: Sequence[tuple[str, ValidationView | None, str]]) -> dict[str, Any]:
    """Per-execution SSE of each validation as a box with every point: one trace per side, on
    a zero-based linear axis (a gap between two boxes is read as a ratio; an axis starting at
    the lower box would exaggerate it). No axes while there is nothing to show."""
    data = []
    values_all: list[float] = []
    title = "Validation: SSE of fresh executions of the best θ"
    for label, v, color in sides:
        values = [] if v is None else [x for x in v.sse if x is not None]
        values_all.extend(values)
        data.append({
            "type": "box", "name": label, "y": values, "boxpoints": "all", "jitter": 0.5,
            "pointpos": 0, "boxmean": True, "marker": {"color": color, "size": 5},
            "line": {"color": color},
            "hovertemplate": "SSE %{y:.4g} " + UNITS["sse"] + _validated_theta(v)
            + "<extra>" + label + "</extra>",
        })
    if not values_all:
        return _empty(title, "No validation SSE recorded yet.")
    layout = _layout(
        title, "", with_unit("SSE per execution", "sse"),
        yaxis={"type": "linear", "rangemode": "tozero", "zeroline": True,
               "zerolinecolor": "#999999"},
        showlegend=False,
    )
    return {"data": data, "layout": layout}


# -- parameter views ------------------------------------------------------------------------

IMPORTANCE_METHOD = (
    "First-order variance decomposition (fANOVA-style main effects, tuner.importance): the "
    "share of the variance of the objective's model value (log₁₀ for APE and SSE) that each "
    "parameter explains alone, from equal-count bins of the completed, not dropped trials. "
    "Interactions are not attributed; trials proposed by Bayesian optimisation cluster near "
    "the optimum, so the importances describe the region the tuner searched.")


#: figures of the campaign page that the comparison does not show
CAMPAIGN_ONLY_FIGURES = frozenset({"importance", "slices", "parallel"})


def parameters_report(engine: Engine, campaign_id: int) -> dict[str, Any]:
    """The parameter views of ``/campaigns/{id}`` (importance, slices, parallel coordinates)
    as ``{"figures": {...}}``. Not part of :func:`campaign_report`: for 1,000 trials they
    weigh about 1 MB of JSON, so the page fetches them when their section is opened."""
    view = engine.get_campaign(campaign_id)
    c = view.campaign
    if c.kind == VALIDATION:
        raise NotACampaign(c.id, int(c.parent_id or 0))
    completed = [t for t in engine.list_trials(c.id) if t.state == "completed"]
    completed.sort(key=lambda t: t.seq)
    space = SYSTEMS.get(c.system).space
    kept = _param_trials(c, completed)
    figures = {}
    for name, build in (("importance", importance_figure), ("slices", slice_figure),
                        ("parallel", parallel_figure)):
        fig = build(c, kept, space)
        if fig is not None:
            figures[name] = fig
    return json_safe({"kind": "parameters", "campaign_id": c.id, "n_trials": len(kept),
                      "importance_method": IMPORTANCE_METHOD, "figures": figures})


def with_parameters(data: Mapping[str, Any], parameters: Mapping[str, Any]) -> dict[str, Any]:
    """A campaign report with the parameter views inlined (for a self-contained file)."""
    out = dict(data)
    out["figures"] = {**data["figures"], **parameters["figures"]}
    return out


def _param_trials(c: CampaignRow, completed: Sequence[TrialRow]) -> list[TrialRow]:
    """Completed, not dropped trials with a valid objective value."""
    obj = objectives.parse_objective(c.objective)
    return [t for t in completed if not t.dropped
            and objectives.is_valid_raw(obj, _finite(t.objective_value))]


def importance_figure(c: CampaignRow, trials: Sequence[TrialRow],
                      space: ParamSpace) -> dict[str, Any] | None:
    """Horizontal bars of :func:`tuner.importance.main_effects` of the objective's model
    value, most important on top; None with too few trials."""
    if len(trials) < importance.MIN_TRIALS:
        return None
    obj = objectives.parse_objective(c.objective)
    theta = np.array([t.theta for t in trials], dtype=float)
    y = np.array([objectives.model_value(obj, float(t.objective_value)) for t in trials])
    imp = importance.main_effects(theta, y)
    order = np.argsort(imp)  # Plotly draws the first bar at the bottom
    names = [param_label(space.specs[i]) for i in order]
    data = [{
        "type": "bar", "orientation": "h", "x": [float(imp[i]) for i in order], "y": names,
        "marker": {"color": COLORS["ape"]},
        "hovertemplate": "%{y}<br>%{x:.2f} of the variance<extra></extra>",
    }]
    layout = _layout(
        f"Parameter importance for {obj.value.upper()} ({len(trials)} trials)",
        "share of the variance explained alone [0..1]", "",
        xaxis={"range": [0, max(0.05, float(imp.max()) * 1.1)]}, showlegend=False,
    )
    layout["margin"]["l"] = 200
    return {"data": data, "layout": layout}


def slice_figure(c: CampaignRow, trials: Sequence[TrialRow],
                 space: ParamSpace) -> dict[str, Any] | None:
    """The objective of every kept trial against each parameter, one small plot per
    parameter (optuna's slice plot); None without trials."""
    if not trials:
        return None
    obj = objectives.parse_objective(c.objective)
    name = obj.value.upper()
    values = [float(t.objective_value) for t in trials]
    log = not obj.maximise and _log_ok(values)
    cols = 3
    rows = math.ceil(space.dim / cols)
    data: list[dict[str, Any]] = []
    layout = _layout(f"Slices: trial {name} against each parameter", "", "", showlegend=False)
    layout["grid"] = {"rows": rows, "columns": cols, "pattern": "independent",
                      "xgap": 0.12, "ygap": 0.35}
    layout["height"] = 250 * rows + 60
    layout["margin"]["b"] = 60
    custom = [_trial_point(t, space) for t in trials]
    hover = ("trial %{customdata[1]}<br>" + name + " %{y:.4g} " + unit(obj.value) + "<br>"
             + _theta_hover(space) + "<extra>click: open the trial</extra>")
    yaxis = _axis(values, log)
    for i, spec in enumerate(space.specs):
        n = "" if i == 0 else str(i + 1)
        data.append({
            "type": "scatter", "mode": "markers", "name": spec.name,
            "x": [t.params.get(spec.name) for t in trials], "y": values,
            "xaxis": f"x{n}", "yaxis": f"y{n}", "customdata": custom, "meta": _trials_url(c),
            "hovertemplate": hover,
            "marker": {"color": list(range(len(trials))), "colorscale": "Blues", "size": 5,
                       "opacity": 0.7, "cmin": -0.3 * len(trials), "cmax": len(trials)},
        })
        layout[f"xaxis{n}"] = {"title": {"text": param_label(spec)}, "gridcolor": "#e5e5e5",
                               "type": "log" if spec.scale == "log" else "linear"}
        layout[f"yaxis{n}"] = {
            **yaxis, "gridcolor": "#e5e5e5",
            "title": {"text": with_unit(name, obj.value) if i % cols == 0 else ""}}
    return {"data": data, "layout": layout}


def parallel_figure(c: CampaignRow, trials: Sequence[TrialRow],
                    space: ParamSpace) -> dict[str, Any] | None:
    """Parallel coordinates (optuna's): one line per kept trial through its parameters (in
    physical units, each axis over the parameter's range) to its objective, coloured by the
    objective; None with fewer than two trials."""
    if len(trials) < 2:
        return None
    obj = objectives.parse_objective(c.objective)
    name = obj.value.upper()
    values = [float(t.objective_value) for t in trials]
    log = not obj.maximise and _log_ok(values)
    shown = [math.log10(v) for v in values] if log else values
    label = (f"log₁₀ {name} [{unit(obj.value)}]" if log else with_unit(name, obj.value))
    dims = [{"label": param_label(s), "values": [t.params.get(s.name) for t in trials],
             "range": [s.low, s.high]} for s in space.specs]
    dims.append({"label": label, "values": shown})
    data = [{
        "type": "parcoords", "dimensions": dims,
        "line": {"color": shown, "colorscale": "Viridis", "reversescale": not obj.maximise,
                 "showscale": True, "colorbar": {"title": {"text": label, "side": "right"}}},
        "labelangle": -20, "labelside": "bottom",
    }]
    layout = _layout(f"Parallel coordinates: {len(trials)} trials (brighter is better)", "", "",
                     showlegend=False)
    layout["margin"].update(l=60, r=60, t=70, b=90)
    return {"data": data, "layout": layout}


def _validated_theta(v: ValidationView | None) -> str:
    """Hover lines naming the validated trial and its θ (physical, with units)."""
    if v is None:
        return ""
    space = SYSTEMS.get(v.validation.system).space
    lines = [f"{s.name} = {fmt(v.params.get(s.name))}{' ' + s.unit if s.unit else ''}"
             for s in space.specs]
    return "<br>" + "<br>".join([f"best θ: trial {v.trial_seq}", *lines])


def _rgba(hex_color: str, alpha: float) -> str:
    r, g, b = (int(hex_color[i : i + 2], 16) for i in (1, 3, 5))
    return f"rgba({r},{g},{b},{alpha})"


# -- one campaign ---------------------------------------------------------------------------


def _label(c: CampaignRow) -> str:
    return label(c.objective, c.id)


def label(objective: str, campaign_id: int) -> str:
    """How pages and verdicts name a campaign: ``APE-tuned #1``."""
    return f"{objective.upper()}-tuned #{campaign_id}"


def _params_rows(space: ParamSpace, params: Mapping[str, Any] | None) -> list[dict[str, Any]]:
    rows = []
    for spec in space.specs:
        value = None if params is None else params.get(spec.name)
        rows.append({
            "name": spec.name, "unit": spec.unit or "—", "description": spec.description,
            "low": spec.low, "high": spec.high, "value": value,
        })
    return rows


def _validation_out(v: ValidationView | None) -> dict[str, Any] | None:
    if v is None:
        return None
    return {
        "campaign_id": v.campaign_id, "validation_id": v.validation.id, "status": v.status,
        "trial_id": v.trial_id, "trial_seq": v.trial_seq, "theta": v.theta, "params": v.params,
        "executions": v.executions, "executions_recorded": v.executions_recorded,
        "sse": v.sse, "sse_mean": v.sse_mean, "sse_std": v.sse_std,
        "sse_ci95": None if v.sse_ci95 is None else list(v.sse_ci95), "agents": v.agents,
        "created_at": v.validation.created_at, "finished_at": v.validation.finished_at,
    }


def _validation_display(v: ValidationView | None) -> dict[str, str]:
    if v is None:
        return {"val.status": "not started", "val.mean": DASH, "val.ci": DASH, "val.n": DASH,
                "val.std": DASH, "val.trial": DASH, "val.progress": DASH, "val.agents": DASH}
    ci = DASH if v.sse_ci95 is None else fmt_positive_ci(*v.sse_ci95)
    return {
        "val.status": v.status, "val.mean": fmt(v.sse_mean), "val.ci": ci, "val.n": str(v.n),
        "val.std": fmt(v.sse_std), "val.trial": str(v.trial_seq),
        "val.progress": f"{v.executions_recorded} / {v.executions}",
        "val.agents": ", ".join(v.agents) or DASH,
    }


def campaign_report(
    engine: Engine, campaign_id: int, *, resamples: int = BOOTSTRAP_RESAMPLES
) -> dict[str, Any]:
    """Everything ``/campaigns/{id}`` shows (module docstring). NotFound for unknown ids,
    NotACampaign for a validation's id."""
    view = engine.get_campaign(campaign_id)
    c = view.campaign
    if c.kind == VALIDATION:
        raise NotACampaign(c.id, int(c.parent_id or 0))
    validation = engine.get_validation(c.id)
    # Everything the report depends on, in a few cheap queries: while none of it changes (a
    # finished campaign, a page polling between two reports), the report is not rebuilt.
    p = view.progress
    failures = engine.store.list_campaign_failures(c.id)
    key = (id(engine.store), c.id, c.status, c.updated_at, p.trials_completed, p.trials_queued,
           p.trials_leased, p.trials_dropped, p.executions_recorded, len(failures),
           p.conflicts,
           None if view.best is None else view.best.trial_id,
           None if validation is None else (validation.validation.id, validation.status,
                                            validation.executions_recorded),
           resamples)
    with _CACHE_LOCK:
        hit = _REPORTS.get(key)
        if hit is not None:
            _REPORTS.move_to_end(key)
    if hit is not None:
        return _fresh(hit)
    data = _build_campaign_report(engine, view, validation, resamples, failures)
    with _CACHE_LOCK:
        _REPORTS[key] = data
        while len(_REPORTS) > _CACHE_SIZE:
            _REPORTS.popitem(last=False)
    return _fresh(data)


def _fresh(data: dict[str, Any]) -> dict[str, Any]:
    """A cached report with this moment's timestamps (the cached one is never modified)."""
    now = datetime.now(UTC)
    out = dict(data)
    out["display"] = {**data["display"], "updated": now.strftime("%H:%M:%S")}
    out["generated_at"] = now.isoformat()
    return out


def _build_campaign_report(
    engine: Engine, view: CampaignView, validation: ValidationView | None, resamples: int,
    failures: Sequence[FailureRow] = (),
) -> dict[str, Any]:
    c = view.campaign
    trials = engine.list_trials(c.id)
    completed = sorted(
        (t for t in trials if t.state == "completed"),
        key=lambda t: (t.completed_at is None, t.completed_at, t.id),
    )
    an = analyses(
        id(engine.store), c, completed,
        lambda: engine.store.list_campaign_executions(c.id), resamples=resamples,
    )
    space = SYSTEMS.get(c.system).space
    best = view.best
    rows = _params_rows(space, None if best is None else best.params)
    best_trial = None if best is None else next((t for t in trials if t.id == best.trial_id),
                                                None)
    spread = None if best is None else execution_spread(
        [e.metrics.get(c.objective) for e in engine.store.list_executions(best.trial_id)])
    check = best_check(c, completed, best_trial, spread)

    display: dict[str, str] = {
        "name": c.name, "id": str(c.id), "status": c.status, "system": c.system,
        "context": c.context, "objective": c.objective.upper(), "strategy": c.strategy,
        "budget": str(c.budget), "executions_per_trial": str(c.executions_per_trial),
        "parallel_trials": str(c.parallel_trials), "seed": str(c.seed),
        "created_at": fmt_time(c.created_at), "finished_at": fmt_time(c.finished_at),
        "error": c.error or "", "label": _label(c),
        "unit.objective": unit(c.objective), "unit.sse": UNITS["sse"],
    }
    display.update(_progress_display(view))
    display.update({
        "best.value": DASH if best is None else fmt(best.value),
        "best.seq": DASH if best is None else str(best.seq),
        "best.sse": DASH if best is None else fmt(best.metrics.get("sse")),
        "best.ape": DASH if best is None else fmt(best.metrics.get("ape")),
        "progress.conflicts": str(view.progress.conflicts),
        **check["display"],
    })
    for row in rows:
        display[f"param.{row['name']}"] = fmt(row["value"])
    display.update({
        "gt.n": str(n_kept(completed) if an is None else an.n_kept),
        "tau.ape": fmt_tau(None if an is None else an.taus["ape"]),
        "tau.sol": fmt_tau(None if an is None else an.taus["sol"]),
        "tau.aol": fmt_tau(None if an is None else an.taus["aol"]),
    })
    display.update(_validation_display(validation))
    trust_out = trust_report(c, completed, best)
    display.update(trust_out.pop("display"))
    display["updated"] = datetime.now(UTC).strftime("%H:%M:%S")
    display["importance.method"] = IMPORTANCE_METHOD
    outcome_display, outcome_flags = outcome(view)
    display.update(outcome_display)

    figures: dict[str, Any] = {"convergence": convergence_figure(c, completed)}
    if an is not None:
        by_seq = {t.seq: t for t in completed}
        figures["ape_sse"] = ape_sse_figure(an, [by_seq[q] for q in an.seqs], space)
        figures["partition"] = partition_figure(an)
        if an.bootstrap:
            figures["bootstrap"] = bootstrap_figure(an)
    if validation is not None:
        figures["validation"] = validation_figure([(_label(c), validation, COLORS["ape"])])
    n_param_trials = len(_param_trials(c, completed))

    has_sse = any(_finite(t.metrics.get("sse")) is not None for t in completed)
    active = c.status in ACTIVE_STATUSES
    val_active = validation is not None and validation.status in ACTIVE_STATUSES
    flags = {
        "active": active, "live": active or val_active, "has_trials": bool(completed),
        "has_any_trial": bool(trials),
        # The parameter views come from parameters_report, when their section is opened.
        "has_params_views": n_param_trials >= 1,
        "has_importance": n_param_trials >= importance.MIN_TRIALS,
        "few_for_importance": 1 <= n_param_trials < importance.MIN_TRIALS,
        "no_trials": not completed, "has_best": best is not None,
        "has_gt": an is not None,
        "no_gt": an is None and bool(completed) and not has_sse,
        "few_gt": an is None and has_sse,
        "has_bootstrap": an is not None and bool(an.bootstrap),
        "has_validation": validation is not None, "no_validation": validation is None,
        "validation_active": val_active,
        "can_validate": not active and best is not None and (
            validation is None or validation.status in ("cancelled", "failed")),
        "cancelled": c.status == "cancelled", "failed": c.status == "failed",
        "has_error": bool(c.error), **check["flags"],
        "has_failures": bool(failures),
        "has_trust": trust_out["campaign"]["trials"] > 0,
        "no_trust": bool(completed) and trust_out["campaign"]["trials"] == 0,
        "trust_doubtful": trust_out["campaign"]["may_mislead"] > 0,
        **outcome_flags,
    }
    return json_safe({
        "kind": "campaign",
        "trust": trust_out,
        "baseline": None if view.baseline is None else {
            "trial_id": view.baseline.trial_id, "seq": view.baseline.seq,
            "params": view.baseline.params, "metrics": view.baseline.metrics,
            "improvement": view.improvement,
        },
        "stop_reason": c.stop_reason,
        "campaign": _campaign_raw(view),
        "best": None if best is None else {
            "trial_id": best.trial_id, "seq": best.seq, "theta": best.theta,
            "params": best.params, "objective": best.objective, "value": best.value,
            "metrics": best.metrics, "conflicts": check["raw"]["conflicts"],
            "spread": check["raw"]["spread"],
        },
        "params": rows,
        "trials_table": trials_table(c, trials, space, failures),
        "failures": failure_rows(failures, {t.id: t.seq for t in trials}),
        "tau": None if an is None else an.taus,
        "validation": _validation_out(validation),
        "display": display,
        "flags": flags,
        "figures": figures,
        "urls": {
            "page": f"/campaigns/{c.id}", "api": f"/api/campaigns/{c.id}/report",
            "rest": f"/api/campaigns/{c.id}", "validate": f"/api/campaigns/{c.id}/validate",
            "trials": f"/campaigns/{c.id}/trials",
            "cancel": f"/api/campaigns/{c.id}/cancel",
            "parameters": f"/api/campaigns/{c.id}/parameters",
            "export": f"/api/campaigns/{c.id}/best-params",
        },
        "generated_at": datetime.now(UTC),
    })


def best_check(c: CampaignRow, completed: Sequence[TrialRow], best: TrialRow | None,
               spread: Spread | None) -> dict[str, Any]:
    """How far to trust the best trial: the spread of its executions' objective values, the
    outlying ones (``tuner.spread``), whether it stays the best without them, and its
    conflicts. ``display`` strings, ``flags`` and ``raw`` values for the campaign report."""
    u = unit(c.objective)
    name = c.objective.upper()
    display = {"best.spread": DASH, "best.outliers": "", "best.conflicts": "0",
               "best.conflict_text": ""}
    flags = {"best_has_spread": False, "best_outlier": False, "best_conflicts": False}
    raw: dict[str, Any] = {"conflicts": 0 if best is None else best.conflicts, "spread": None}
    if best is not None and best.conflicts:
        flags["best_conflicts"] = True
        display["best.conflicts"] = str(best.conflicts)
        display["best.conflict_text"] = (
            f"Trial {best.seq} got {best.conflicts} conflicting result"
            f"{'s' if best.conflicts > 1 else ''}: a second, different report of an execution it "
            f"had already recorded (policy {c.conflict_policy}: the first result counts); see "
            "the trial's page.")
    if spread is None:
        return {"display": display, "flags": flags, "raw": raw}
    flags["best_has_spread"] = True
    rel = spread.relative_range
    n = sum(v is not None for v in spread.values)
    display["best.spread"] = (
        f"{fmt(spread.low)} .. {fmt(spread.high)} {u} over {n} executions "
        f"(median {fmt(spread.median)}, MAD {fmt(spread.mad)}"
        + ("" if rel is None else f", range {fmt_pct(rel)} of the median") + ")")
    maximise = objectives.parse_objective(c.objective).maximise
    others = [t.objective_value for t in completed
              if t.id != best.id and not t.dropped and t.objective_value is not None]
    runner_up = (max if maximise else min)(others) if others else None
    still_best = None
    if spread.mean_without is not None and runner_up is not None:
        still_best = (spread.mean_without >= runner_up if maximise
                      else spread.mean_without <= runner_up)
    if spread.outliers:
        flags["best_outlier"] = True
        parts = [f"execution {i} ({name} {fmt(spread.values[i])} {u}, t = "
                 f"{spread.t[i]:+.1f})" for i in spread.outliers]
        text = (f"Outlying: {'; '.join(parts)} is far from the trial's other executions "
                f"(|t| > {spread.limit:.1f}: outside the {100 * (1 - ALPHA):g}% prediction "
                "interval of the others, tuner.spread). Without "
                f"{'it' if len(parts) == 1 else 'them'} the trial's mean {name} is "
                f"{fmt(spread.mean_without)} {u}")
        if still_best is None:
            text += "."
        elif still_best:
            text += f", still the best (next: {fmt(runner_up)} {u})."
        else:
            text += (f", which would NOT be the best (another trial has {fmt(runner_up)} {u}):"
                     " this trial is best because of its outlying execution"
                     f"{'' if len(parts) == 1 else 's'}; check it before using θ.")
        display["best.outliers"] = text
    raw["spread"] = {
        "values": list(spread.values), "median": spread.median, "mad": spread.mad,
        "low": spread.low, "high": spread.high, "t": list(spread.t), "limit": spread.limit,
        "outliers": list(spread.outliers), "mean_without_outliers": spread.mean_without,
        "still_best_without_outliers": still_best, "runner_up": runner_up,
    }
    return {"display": display, "flags": flags, "raw": raw}


def trust_report(c: CampaignRow, completed: Sequence[TrialRow],
                 best: BestTrial | None) -> dict[str, Any]:
    """The trust verdicts (``tuner.trust``) of a campaign: per completed trial that reported
    consistency diagnostics, the roll-up over them, the best trial's, and display strings."""
    judged = {t.seq: v for t in completed if (v := trust.judge(t.metrics)) is not None}
    roll = trust.campaign_verdict(list(judged.values()))
    best_v = None if best is None else trust.judge(best.metrics)
    display = {
        "trust.campaign": roll["text"] if judged else DASH,
        "trust.judged": f"{len(judged)} of {len(completed)}",
        "trust.may_mislead": str(roll["may_mislead"]),
        "trust.best": DASH if best_v is None else best_v.text,
        "trust.drop": ("yes: a trial that may mislead counts as dropped"
                       if c.options.get("drop_untrusted") else "no"),
        "trust.akf": str(c.options.get("akf", "default")),
    }
    return {
        "campaign": roll,
        "best": trust.verdict_dict(best_v),
        "trials": {str(seq): trust.verdict_dict(v) for seq, v in judged.items()},
        "drop_untrusted": bool(c.options.get("drop_untrusted", False)),
        "akf": c.options.get("akf", "default"),
        "display": display,
    }


def outcome(view: CampaignView) -> tuple[dict[str, str], dict[str, bool]]:
    """What the campaign page says of the baseline and of why the campaign stopped.

    Display keys ``baseline.*`` (the baseline's trial means and the choice against them: APE
    always, SSE when the agents reported ground truth, each ``baseline → best: factor×
    lower/higher``, units from the metrics registry) and ``stop.reason`` (budget, stopping rule
    with its numbers as the engine stored them, cancelled, failed, or still running); flags
    ``has_baseline``, ``baseline_pending`` (named but not run yet), ``baseline_has_sse``,
    ``stopped_early``.
    """
    c, p, best, base = view.campaign, view.progress, view.best, view.baseline
    display: dict[str, str] = {}
    lines: dict[str, str] = {}
    for key in ("ape", "sse"):
        b = None if base is None else _finite(base.metrics.get(key))
        x = None if best is None else _finite(best.metrics.get(key))
        display[f"baseline.{key}"] = DASH if b is None else f"{fmt(b)} {UNITS[key]}"
        if b is None or x is None or x <= 0 or b <= 0:
            lines[key] = DASH
            continue
        factor = b / x
        change = (f"{factor:.3g}× lower" if factor > 1 else "no change" if factor == 1
                  else f"{1 / factor:.3g}× HIGHER (worse)")
        lines[key] = f"{fmt(b)} → {fmt(x)} {UNITS[key]}: {change} ({fmt_pct(x / b - 1)})"
    display["improvement.ape"], display["improvement.sse"] = lines["ape"], lines["sse"]
    display["baseline.seq"] = DASH if base is None else str(base.seq)
    display["baseline.note"] = "" if base is None or best is None else (
        "No trial beat the baseline: it is still the best, so the robot's current parameters "
        "stand." if best.trial_id == base.trial_id else
        f"Best trial {best.seq} against the baseline (trial {base.seq}), trial means of their "
        "executions; > 1× lower is better.")
    # The baseline runs on top of the budget: it is not one of the budget's trials.
    done = f"{p.trials_completed - (base is not None)} of {c.budget} trials"
    if c.status == "cancelled":
        reason = f"Cancelled after {done} ({p.executions_recorded} executions recorded)."
    elif c.status == "failed":
        reason = f"Failed after {done}: {c.error or 'no error recorded'}."
    elif c.status in ACTIVE_STATUSES:
        reason = f"Still running: {done} so far."
    elif c.stop_reason:
        reason = f"Stopped early by the stopping rule: {c.stop_reason}."
    else:
        reason = (f"Ran its whole budget: {done} ({p.executions_recorded} executions"
                  f"{', baseline trial on top' if c.baseline is not None else ''}).")
    display["stop.reason"] = reason
    flags = {
        "has_baseline": base is not None,
        "baseline_pending": c.baseline is not None and base is None,
        "baseline_has_sse": base is not None and _finite(base.metrics.get("sse")) is not None,
        "stopped_early": bool(c.stop_reason) and c.status not in ACTIVE_STATUSES,
    }
    return display, flags


@dataclass(frozen=True)
class ReplicateVerdict:
    """Outcome of :func:`replicate_verdict` (outcomes as :class:`Verdict`'s), with the spread
    it separates: ``luck_*`` the SD between one side's campaigns that validation noise does not
    explain (tuning luck), ``noise_*`` the SE of one validation mean (validation noise), both
    in SSE units; ``pairings`` counts the single-campaign verdicts of every A × B pairing."""

    outcome: str
    headline: str
    detail: str
    margin: float
    replicates: tuple[int, int]
    mean_a: float
    mean_b: float
    diff_ci95: tuple[float, float]
    luck_a: float
    luck_b: float
    noise_a: float
    noise_b: float
    pairings: dict[str, int]


def replicate_verdict(
    a: Sequence[Sequence[float]],
    b: Sequence[Sequence[float]],
    *,
    margin: float = DEFAULT_MARGIN,
    label_a: str = "A",
    label_b: str = "B",
) -> ReplicateVerdict:
    """Is A as good as B, from several campaigns per side (each a list of per-execution
    validation SSE)? The unit of evidence is a campaign, not an execution.

    Each campaign's validation mean m_i; the sides' means M_A, M_B (mean over campaigns); the
    rule of :func:`verdict` on Welch's 95% interval of M_A - M_B computed from the spread of
    the m_i *between campaigns* (which holds tuning luck and validation noise), margin
    δ = margin · M_B. Tuning luck is the between-campaign SD beyond what the validations'
    own standard errors explain: sqrt(max(0, var(m_i) - mean(se_i²))). Needs at least two
    campaigns per side, each with at least two SSE values (ValueError otherwise).
    """
    if len(a) < 2 or len(b) < 2 or any(len(x) < 2 for x in (*a, *b)):
        raise ValueError("a replicate verdict needs at least 2 validated campaigns per side, "
                         "each with at least 2 SSE values")
    u = UNITS["sse"]
    pct = f"{100 * margin:g} %"

    def side(runs: Sequence[Sequence[float]]) -> tuple[np.ndarray, float, float]:
        means = np.array([float(np.mean(r)) for r in runs])
        se2 = np.array([float(np.var(r, ddof=1)) / len(r) for r in runs])
        luck = math.sqrt(max(0.0, float(np.var(means, ddof=1)) - float(np.mean(se2))))
        return means, luck, math.sqrt(float(np.mean(se2)))

    ma, luck_a, noise_a = side(a)
    mb, luck_b, noise_b = side(b)
    _diff, lo, hi, _df, _p = welch(ma, mb)
    mean_a, mean_b = float(ma.mean()), float(mb.mean())
    delta = margin * mean_b
    pairings = {k: 0 for k in ("better", "as_good", "worse", "inconclusive")}
    for x in a:
        for y in b:
            pairings[verdict(x, y, margin=margin).outcome] += 1
    n = f"{len(a)} campaigns of {label_a} and {len(b)} of {label_b}"
    if hi < 0:
        outcome, headline = "better", f"{label_a} is better than {label_b} ({n})"
    elif hi <= delta:
        outcome, headline = "as_good", f"{label_a} is as good as {label_b} ({n})"
    elif lo > delta:
        outcome, headline = "worse", f"{label_a} is worse than {label_b} ({n})"
    else:
        outcome, headline = ("inconclusive", f"No difference beyond tuning luck between "
                             f"{label_a} and {label_b} ({n})")
    luck = max(luck_a, luck_b)
    noise = max(noise_a, noise_b)
    single = ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in pairings.items() if v)
    detail = (
        f"Mean validation SSE over campaigns: {label_a} {fmt(mean_a, 3)} {u} (campaigns "
        f"{', '.join(fmt(m, 3) for m in ma)}), {label_b} {fmt(mean_b, 3)} {u} (campaigns "
        f"{', '.join(fmt(m, 3) for m in mb)}). 95 % Welch interval of the difference, from the "
        f"spread between campaigns: {fmt(lo, 3)} .. {fmt(hi, 3)} {u}; margin +{fmt(delta, 3)} "
        f"{u} ({pct} of {label_b}'s mean). Tuning luck (SD between one side's campaigns beyond "
        f"validation noise): {label_a} {fmt(luck_a, 3)}, {label_b} {fmt(luck_b, 3)} {u}; "
        f"validation noise (SE of one validation mean): {fmt(noise_a, 3)}, {fmt(noise_b, 3)} "
        f"{u}. " + (
            f"Tuning luck is {luck / noise:.1f}× the validation noise: which campaign ran "
            "matters more than how long it was validated, so one campaign per side can flip "
            "the verdict. " if noise > 0 and luck > noise else
            "Validation noise is as large as tuning luck: longer validations narrow the "
            "verdict. ") +
        f"One campaign per side, every pairing: {single} (of {len(a) * len(b)}).")
    return ReplicateVerdict(outcome, headline, detail, margin, (len(a), len(b)), mean_a,
                            mean_b, (lo, hi), luck_a, luck_b, noise_a, noise_b, pairings)


def _campaign_raw(view: CampaignView) -> dict[str, Any]:
    c, p = view.campaign, view.progress
    return {
        "id": c.id, "name": c.name, "system": c.system, "context": c.context,
        "objective": c.objective, "strategy": c.strategy, "budget": c.budget,
        "executions_per_trial": c.executions_per_trial, "parallel_trials": c.parallel_trials,
        "seed": c.seed, "status": c.status, "error": c.error, "created_at": c.created_at,
        "finished_at": c.finished_at,
        "progress": {
            "trials_completed": p.trials_completed, "budget": p.budget, "fraction": p.fraction,
            "trials_dropped": p.trials_dropped, "trials_queued": p.trials_queued,
            "trials_leased": p.trials_leased, "executions_recorded": p.executions_recorded,
            "executions_total": p.executions_total, "trials_failed": p.trials_failed,
            "conflicts": p.conflicts,
        },
        "failure_retries": c.failure_retries,
        "conflict_policy": c.conflict_policy,
    }


def _progress_display(view: CampaignView) -> dict[str, str]:
    p = view.progress
    return {
        "progress.trials": f"{p.trials_completed} / {p.budget}",
        "progress.pct": f"{100 * p.fraction:.0f}%",
        "progress.executions": f"{p.executions_recorded} / {p.executions_total}",
        "progress.queued": str(p.trials_queued), "progress.leased": str(p.trials_leased),
        "progress.dropped": str(p.trials_dropped),
        "progress.failed": str(p.trials_failed),
    }


# -- two campaigns --------------------------------------------------------------------------


def compare_report(
    engine: Engine, a_id: int, b_id: int, *, margin: float = DEFAULT_MARGIN,
    resamples: int = BOOTSTRAP_RESAMPLES,
) -> dict[str, Any]:
    """Everything ``/compare?a=..&b=..`` shows: both campaigns, the parameter table with
    differences (Table III style), both validations and the verdict."""
    if not 0 < margin < 10:
        raise ValueError(f"margin must be in (0, 10), got {margin}")
    if a_id == b_id:
        raise SameCampaign(a_id)
    ra = campaign_report(engine, a_id, resamples=resamples)
    rb = campaign_report(engine, b_id, resamples=resamples)
    ca, cb = ra["campaign"], rb["campaign"]
    label_a, label_b = ra["display"]["label"], rb["display"]["label"]
    va, vb = engine.get_validation(a_id), engine.get_validation(b_id)

    display: dict[str, str] = {}
    flags: dict[str, bool] = {}
    figures: dict[str, Any] = {}
    for side, r in (("a", ra), ("b", rb)):
        display.update({f"{side}.{k}": v for k, v in r["display"].items()})
        flags.update({f"{side}.{k}": v for k, v in r["flags"].items()})
        for name, fig in r["figures"].items():
            if name not in CAMPAIGN_ONLY_FIGURES:
                figures[f"{side}.{name}"] = fig
    # The convergence plots side by side get their side's colour (on copies: the campaign
    # reports are cached and shared).
    for side in ("a", "b"):
        fig = copy.deepcopy(figures[f"{side}.convergence"])
        if fig["data"]:
            fig["data"][0]["marker"]["color"] = SIDE_COLORS[side]
        figures[f"{side}.convergence"] = fig

    same_system = ca["system"] == cb["system"]
    rows: list[dict[str, Any]] = []
    if same_system:
        space = SYSTEMS.get(ca["system"]).space
        pa = (ra["best"] or {}).get("params") or {}
        pb = (rb["best"] or {}).get("params") or {}
        for spec in space.specs:
            xa, xb = _finite(pa.get(spec.name)), _finite(pb.get(spec.name))
            diff = None if xa is None or xb is None else xa - xb
            rel = None if diff is None else diff / (spec.high - spec.low)
            rows.append({"name": spec.name, "unit": spec.unit or "—", "a": pa.get(spec.name),
                         "b": pb.get(spec.name), "diff": diff, "diff_range": rel})
            display[f"diff.{spec.name}"] = fmt(diff) if diff is None or diff == 0 else (
                f"{diff:+.4g}")
            display[f"diff_range.{spec.name}"] = fmt_pct(rel)

    sse_a = None if va is None or not va.complete else [x for x in va.sse if x is not None]
    sse_b = None if vb is None or not vb.complete else [x for x in vb.sse if x is not None]
    v = verdict(sse_a, sse_b, margin=margin, label_a=label_a, label_b=label_b)
    display.update({
        "verdict.outcome": v.outcome, "verdict.headline": v.headline,
        "verdict.detail": v.detail, "verdict.margin": fmt_pct(margin, 0),
        "verdict.diff": fmt(v.diff), "verdict.ratio": DASH if v.ratio is None else fmt_pct(
            v.ratio - 1.0),
        "verdict.ci": DASH if v.diff_ci95 is None else
        f"{fmt(v.diff_ci95[0])} .. {fmt(v.diff_ci95[1])}",
        "verdict.p": DASH if v.p_value is None else fmt(v.p_value, 3),
        "verdict.df": DASH if v.df is None else fmt(v.df, 3),
        "label.a": label_a, "label.b": label_b, "updated": ra["display"]["updated"],
        # A comparison page always holds one campaign per side: one seed each.
        "verdict.scope": (
            f"This verdict rests on one campaign per side ({label_a} with seed {ca['seed']}, "
            f"{label_b} with seed {cb['seed']}): it says how these two sets of parameters "
            "compare, not how the two objectives compare in general; campaigns with other "
            "seeds can end elsewhere."),
    })
    figures["validation"] = validation_figure(
        [(label_a, va, SIDE_COLORS["a"]), (label_b, vb, SIDE_COLORS["b"])]
    )
    flags.update({
        "live": ra["flags"]["live"] or rb["flags"]["live"],
        "same_system": same_system, "different_system": not same_system,
        "different_context": same_system and ca["context"] != cb["context"],
        "has_any_validation": va is not None or vb is not None,
        "verdict_pending": v.outcome == "pending", "has_verdict": v.outcome != "pending",
    })
    raw = ("campaign", "best", "params", "tau", "validation", "trust")
    return json_safe({
        "kind": "compare",
        "margin": margin,
        # Display strings, flags and figures of both sides are above under "a." / "b.".
        "a": {k: ra[k] for k in raw}, "b": {k: rb[k] for k in raw},
        "params": rows,
        "verdict": {
            "outcome": v.outcome, "headline": v.headline, "detail": v.detail,
            "margin": v.margin, "mean_a": v.mean_a, "mean_b": v.mean_b, "diff": v.diff,
            "diff_ci95": None if v.diff_ci95 is None else list(v.diff_ci95),
            "ratio": v.ratio, "df": v.df, "p_value": v.p_value,
        },
        "display": display,
        "flags": flags,
        "figures": figures,
        "urls": {
            "page": f"/compare?a={a_id}&b={b_id}",
            "api": f"/api/compare?a={a_id}&b={b_id}&margin={margin:g}",
            "a": f"/campaigns/{a_id}", "b": f"/campaigns/{b_id}",
        },
        "generated_at": datetime.now(UTC),
    })


# -- the list -------------------------------------------------------------------------------


#: The campaign list of ``/`` and ``/api/overview``: its cursors are of this list (newest first).
OVERVIEW_LIST = "overview"


def index_report(engine: Engine, *, limit: int = paging.DEFAULT_LIMIT,
                 after: int | None = None) -> dict[str, Any]:
    """The campaign list of ``/``: one page of campaigns, newest first (``limit`` of them,
    those with ids below ``after``): status, progress, best value, validation, compare links.

    The page polls ``urls.api`` (``/api/overview`` for this same page) and updates each row
    in place; it reloads itself when campaigns appear or disappear. ``display`` holds each
    row's cells under ``c{id}.status``, ``c{id}.progress``, ``c{id}.best``,
    ``c{id}.best_trial`` and ``c{id}.validation``; ``display["ids"]`` is the shown ids,
    comma-separated. ``page``: ``total`` campaigns, ``limit``, ``after`` (the id the next
    page starts below, or None on the last page) and the ``next`` / ``first`` page URLs.
    A fixed number of queries whatever the number of campaigns (``Store.campaign_page``).
    """
    rows = []
    display: dict[str, str | None] = {}
    live = False
    got = engine.campaign_page(limit, after=after, newest_first=True, overview=True)
    for view in got.views:
        c = view.campaign
        best = view.best
        val = got.validations.get(c.id)
        live = live or c.status in ACTIVE_STATUSES or (
            val is not None and val.status in ACTIVE_STATUSES)
        row = {
            "id": c.id, "name": c.name, "system": c.system, "context": c.context,
            "objective": c.objective, "strategy": c.strategy, "status": c.status,
            "progress": f"{view.progress.trials_completed} / {view.progress.budget}",
            "best": None if best is None else fmt(best.value),
            "best_seq": None if best is None else best.seq,
            "unit": unit(c.objective),
            "validation": None if val is None else (
                f"{fmt(val.sse_mean)} ({val.n})" if val.complete else val.status),
            "created_at": fmt_time(c.created_at),
        }
        rows.append(row)
        key = f"c{c.id}."
        display.update({
            key + "status": c.status, key + "progress": row["progress"],
            key + "best": row["best"] or "\u2014",
            key + "best_trial": "" if best is None else f"(trial {best.seq})",
            key + "best_unit": "" if best is None else row["unit"],
            key + "validation": row["validation"] or "\u2014",
        })
    display["ids"] = ",".join(str(r["id"]) for r in rows)
    display["updated"] = datetime.now(UTC).strftime("%H:%M:%S")
    nxt = rows[-1]["id"] if got.more and rows else None
    here = _page_query(limit, after)
    return json_safe({"kind": "index", "campaigns": rows,
                      "pairs": suggested_pairs(got.views, got.newest), "units": UNITS,
                      "form": campaign_form(),
                      # "live" while any campaign or validation of the page runs; "poll"
                      # always: a new campaign can be created at any time.
                      "flags": {"live": live, "poll": True},
                      "display": display, "figures": {},
                      # The page polls its own page only.
                      "urls": {"api": "/api/overview" + here},
                      "page": {"total": got.total, "limit": limit, "after": nxt,
                               "first": None if after is None else "/" + _page_query(limit),
                               "next": None if nxt is None else "/" + _page_query(limit, nxt)},
                      "generated_at": datetime.now(UTC)})


def _page_query(limit: int, after: int | None = None) -> str:
    """``?limit=..&cursor=..`` of a page of the overview (only what differs from the first)."""
    query = {} if limit == paging.DEFAULT_LIMIT else {"limit": str(limit)}
    if after is not None:
        query["cursor"] = paging.encode_cursor(OVERVIEW_LIST, after)
    return "?" + urlencode(query) if query else ""


def campaign_form() -> dict[str, Any]:
    """What the create-campaign form offers: systems with their contexts (and what a context
    is called: ``model`` for sim), objectives, strategies and the body's defaults."""
    fields = CampaignSpec.model_fields
    return {
        "systems": [{"name": s.name, "context_label": s.context_label,
                     "contexts": list(s.contexts)} for s in SYSTEMS],
        "objectives": [o.value for o in objectives.Objective],
        "strategies": list(STRATEGY_NAMES),
        "defaults": {k: fields[k].default for k in
                     ("strategy", "budget", "executions_per_trial", "parallel_trials", "seed")},
    }


def suggested_pairs(views: Sequence[CampaignView],
                    newest: Mapping[tuple[str, str, str], int]) -> list[dict[str, Any]]:
    """For each ground-truth-free campaign of ``views``, the newest SSE campaign on the same
    system and context (``newest``: id per system, context and objective, as
    ``Engine.campaign_page`` gives it): the comparison the product is about."""
    sse = objectives.Objective.SSE.value
    pairs = []
    for v in views:
        c = v.campaign
        ref = newest.get((c.system, c.context, sse))
        if c.objective != sse and ref is not None:
            pairs.append({"a": c.id, "b": ref,
                          "label": f"#{c.id} {c.objective.upper()} vs #{ref} SSE "
                                   f"({c.system}/{c.context})"})
    return pairs


# -- rendering ------------------------------------------------------------------------------


@lru_cache(maxsize=1)
def _environment() -> Any:
    from jinja2 import Environment, FileSystemLoader, select_autoescape

    env = Environment(
        loader=FileSystemLoader(str(TEMPLATES)),
        autoescape=select_autoescape(("html",)),
        trim_blocks=True,
        lstrip_blocks=True,
    )
    return env


@lru_cache(maxsize=1)
def plotly_js_path() -> Path:
    """The plotly.min.js bundled with the installed plotly package (served offline)."""
    import plotly

    path = Path(plotly.__file__).parent / "package_data" / "plotly.min.js"
    if not path.is_file():
        raise FileNotFoundError(f"plotly.min.js not found at {path}; reinstall plotly")
    return path


@lru_cache(maxsize=1)
def _inline_assets() -> tuple[str, str, str]:
    return (
        (STATIC / "style.css").read_text(),
        plotly_js_path().read_text(),
        (STATIC / "report.js").read_text(),
    )


def data_json(data: Mapping[str, Any]) -> str:
    """``data`` as JSON that is safe inside a ``<script>`` element."""
    text = json.dumps(data, separators=(",", ":"), allow_nan=False)
    return text.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")


#: template -> (page name, whether it draws figures, whether it runs the page script)
_PAGES: dict[str, tuple[str, bool, bool]] = {
    "campaign.html": ("campaign", True, True),
    "compare.html": ("compare", True, True),
    "index.html": ("index", False, True),
    "error.html": ("error", False, False),
    "agents.html": ("agents", False, False),
    "trial.html": ("trial", False, True),
}


def page_title(template: str, data: Mapping[str, Any], status: str | None = None) -> str:
    """The ``<title>`` of a page."""
    if template == "campaign.html":
        c = data["campaign"]
        return f"Campaign {c['id']}: {c['name']} · APE Tuner"
    if template == "compare.html":
        return f"{data['display']['label.a']} vs {data['display']['label.b']} · APE Tuner"
    if template == "index.html":
        return "Campaigns · APE Tuner"
    if template == "trial.html":
        return (f"Trial {data['trial']['seq']} of campaign {data['campaign']['id']} · "
                "APE Tuner")
    return f"{status or 'Not found'} · APE Tuner"


def _context(template: str, *, standalone: bool, title: str, **extra: Any) -> dict[str, Any]:
    page, plotly, scripts = _PAGES[template]
    if standalone:
        css, plotly_js, page_js = _inline_assets()
    else:
        css = plotly_js = page_js = None
    return dict(standalone=standalone, inline_css=css, inline_plotly=plotly_js,
                inline_js=page_js, title=title, page=page, plotly=plotly, scripts=scripts,
                **extra)


def render(template: str, data: Mapping[str, Any], *, standalone: bool = False,
           status: str | None = None, **extra: Any) -> str:
    """HTML of ``template`` for report ``data``.

    ``standalone``: one self-contained file: CSS, plotly.js, the page script and the data
    inline, no links back to a server, no polling.
    """
    if standalone:
        data = _standalone(data)
    title = page_title(template, data, status)
    ctx = _context(template, standalone=standalone, title=title, status=status, **extra)
    return _environment().get_template(template).render(d=data, data_json=data_json(data), **ctx)


def render_stream(template: str, title: str,
                  data: Callable[[], Mapping[str, Any]]) -> Iterator[str]:
    """The served page in two parts: the head at once (it starts plotly.js loading, see
    _head.html), then the rest once ``data()`` has assembled the report."""
    env = _environment()
    ctx = _context(template, standalone=False, title=title)
    yield env.get_template("_head.html").render(**ctx)
    d = data()
    yield env.get_template(template).render(d=d, data_json=data_json(d), head_sent=True, **ctx)


def _standalone(data: Mapping[str, Any]) -> dict[str, Any]:
    """A copy of ``data`` that never polls and links nowhere."""
    out = dict(data)
    out["urls"] = {k: None for k in (data.get("urls") or {})}
    flags = dict(out.get("flags") or {})
    flags["live"] = False
    out["flags"] = flags
    return out


# -- trials ---------------------------------------------------------------------------------

#: the metric columns of the trials table and the trial page, in this order
METRIC_COLUMNS = ("sse", "ape", "sol", "aol")
DROP_REASON = "an execution had no observations (SOL, AOL undefined; paper Sec. IV-D)"


def trial_status(t: TrialRow) -> str:
    """``failed`` for a trial dropped by the failure rule, ``dropped`` for another completed,
    dropped trial, else the trial's state."""
    if t.state == "completed" and t.failed:
        return "failed"
    return "dropped" if t.state == "completed" and t.dropped else t.state


def failure_text(f: FailureRow) -> str:
    """One line naming a failed attempt: ``execution 2 (attempt 1): exit: <reason>``."""
    return f"execution {f.index} (attempt {f.attempt}): {f.code}: {f.reason}"


def failure_rows(failures: Sequence[FailureRow], seqs: Mapping[int, int]) -> list[dict[str, Any]]:
    """Failed attempts as the pages list them (text only; the templates escape it)."""
    return [{
        "trial_id": f.trial_id, "seq": seqs.get(f.trial_id), "index": f.index,
        "attempt": f.attempt, "code": f.code, "reason": f.reason, "tail": f.output_tail,
        "agent": f.agent, "started_at": fmt_time(f.started_at),
        "finished_at": fmt_time(f.finished_at), "recorded_at": fmt_time(f.recorded_at),
    } for f in failures]


def trials_table(c: CampaignRow, trials: Sequence[TrialRow],
                 space: ParamSpace, failures: Sequence[FailureRow] = ()) -> dict[str, Any]:
    """Every trial of a campaign as the trials table shows it (report.js sorts, filters and
    pages it in the browser): ``columns`` ``[{key, label, num}]`` and ``rows``, one list of
    raw values per trial in column order (the first is the trial id, for links)."""
    columns = [{"key": "id", "label": "trial id", "num": True},
               {"key": "seq", "label": "#", "num": True},
               {"key": "status", "label": "status", "num": False}]
    columns += [{"key": f"param.{s.name}", "label": param_label(s), "num": True}
                for s in space.specs]
    columns += [{"key": f, "label": with_unit(f"mean {f.upper()}", f), "num": True}
                for f in METRIC_COLUMNS]
    columns += [{"key": "n_obs", "label": "observations per execution", "num": True},
                {"key": "executions", "label": "executions", "num": True},
                {"key": "note", "label": "dropped because", "num": False},
                {"key": "conflicts", "label": "conflicting results", "num": True},
                {"key": "trust", "label": "trust verdict", "num": False}]
    last_failure = {f.trial_id: failure_text(f) for f in failures}  # the latest per trial
    rows = []
    for t in sorted(trials, key=lambda t: t.seq):
        status = trial_status(t)
        note = ""
        if status == "failed":
            note = last_failure.get(t.id, "")
        elif status == "dropped":
            # A conflict drops a trial only when no execution lacked observations.
            note = DROP_REASON if not t.conflicts or t.metrics.get("aol") is None else (
                "a conflicting result")
        elif t.state == "cancelled" and t.conflicts:
            note = "re-run: a conflicting result"
        rows.append([
            t.id, t.seq, status, *(_short(t.params.get(s.name)) for s in space.specs),
            *(_short(_finite(t.metrics.get(f))) for f in METRIC_COLUMNS),
            _short(_finite(t.metrics.get("n_obs"))),
            t.executions_recorded, note, t.conflicts, _trust_cell(t),
        ])
    return {"columns": columns, "rows": rows, "executions_per_trial": c.executions_per_trial}


def _trust_cell(t: TrialRow) -> str:
    """A trial's verdict in a table cell: "sound", "may mislead: <codes>" or "" (no
    diagnostics, or not completed)."""
    v = trust.judge(t.metrics) if t.state == "completed" else None
    if v is None:
        return ""
    return "sound" if v.sound else "may mislead: " + ", ".join(v.codes)


def trial_report(engine: Engine, campaign_id: int, trial_id: int) -> dict[str, Any]:
    """Everything ``/campaigns/{id}/trials/{trial_id}`` shows: the trial's θ (physical, with
    units), its means and each execution. NotFound if the trial is not the campaign's."""
    executions = engine.list_executions(campaign_id, trial_id)
    failures = engine.list_failures(campaign_id, trial_id)
    c = engine.store.get_campaign(campaign_id)
    t = engine.store.get_trial(trial_id)
    conflicts = engine.store.list_conflicts(trial_id) if t.conflicts else []
    space = SYSTEMS.get(c.system).space
    status = trial_status(t)
    empty = [e.index for e in executions if e.n_obs == 0]
    reason = ""
    if status == "dropped" and conflicts and not empty:
        reason = ("Dropped: an execution got a second, different result (a conflict, below); "
                  f"the campaign's conflict policy is {c.conflict_policy}, so the trial "
                  "cannot be the best.")
    elif status == "dropped":
        reason = (f"Dropped: execution{'s' if len(empty) > 1 else ''} "
                  f"{', '.join(str(i) for i in empty) or '?'} had no observations, so SOL "
                  "and AOL are undefined (paper Sec. IV-D); the trial is left out of the "
                  "ranking analyses and cannot be the best.")
    elif status == "failed":
        last = failures[-1] if failures else None
        reason = ("Failed: " + (failure_text(last) if last else "an execution kept failing")
                  + f". The campaign re-runs a failed execution {c.failure_retries} time"
                  + ("s" if c.failure_retries != 1 else "") + " before it drops the trial; "
                  "no metric was made up, and the tuner was told it as a dropped trial.")
    display = {
        "campaign": f"Campaign {c.id}: {c.name}", "label": _label(c), "seq": str(t.seq),
        "status": status, "objective": c.objective.upper(),
        "objective_value": fmt(t.objective_value), "unit.objective": unit(c.objective),
        "executions": f"{t.executions_recorded} / {c.executions_per_trial}",
        "reason": reason, "updated": datetime.now(UTC).strftime("%H:%M:%S"),
        "conflicts": str(len(conflicts)),
        "conflict_reason": (
            "Second reports of executions this trial had already recorded, with different "
            "metrics: two runs of one execution (same seed) disagree, so one of them is wrong "
            "or the robot is not deterministic. The first result is the one in the means; "
            f"this campaign's conflict policy is {c.conflict_policy}."),
    }
    metrics = [{"key": f, "label": f.upper(), "unit": UNITS[f], "value": t.metrics.get(f),
                "text": fmt(t.metrics.get(f))} for f in METRIC_COLUMNS]
    rows = _params_rows(space, t.params)
    for row in rows:
        row["text"] = fmt(row["value"])
    execs = [{
        "index": e.index, "agent": e.agent, "n_obs": e.n_obs,
        **{f: getattr(e, f) for f in METRIC_COLUMNS},
        **{f"{f}_text": fmt(getattr(e, f)) for f in METRIC_COLUMNS},
        "started_at": fmt_time(e.started_at), "finished_at": fmt_time(e.finished_at),
        "recorded_at": fmt_time(e.recorded_at), "empty": e.n_obs == 0,
    } for e in executions]
    actions = {"kept": "kept (the first result counts)", "dropped": "trial dropped"}
    conflict_rows = [{
        "index": x.index, "agent": x.agent, "n_obs": int(x.metrics.get("n_obs") or 0),
        "metrics": x.metrics,
        **{f"{f}_text": fmt(x.metrics.get(f)) for f in METRIC_COLUMNS},
        "recorded_at": fmt_time(x.recorded_at), "action": x.action,
        "rerun_trial_id": x.rerun_trial_id,
        "action_text": actions.get(x.action, f"re-run as trial id {x.rerun_trial_id}"),
    } for x in conflicts]
    live = t.state in ("queued", "leased") and c.status in ACTIVE_STATUSES
    return json_safe({
        "kind": "trial",
        "campaign": {"id": c.id, "name": c.name, "system": c.system, "context": c.context,
                     "objective": c.objective, "status": c.status},
        "trial": {"id": t.id, "seq": t.seq, "state": t.state, "status": status,
                  "theta": t.theta, "params": t.params, "metrics": t.metrics,
                  "objective_value": t.objective_value, "dropped": t.dropped,
                  "failed": t.failed, "executions_recorded": t.executions_recorded,
                  "conflicts": t.conflicts},
        "params": rows, "metrics": metrics, "executions": execs, "units": UNITS,
        "failures": failure_rows(failures, {t.id: t.seq}),
        "conflicts": conflict_rows,
        "display": display,
        "flags": {"live": live, "dropped": status in ("dropped", "failed"),
                  "has_executions": bool(execs), "no_executions": not execs,
                  "has_failures": bool(failures), "has_conflicts": bool(conflict_rows)},
        "figures": {},
        "urls": {"page": f"/campaigns/{c.id}/trials/{t.id}", "campaign": f"/campaigns/{c.id}",
                 "api": f"/api/campaigns/{c.id}/trials/{t.id}/report",
                 "rest": f"/api/campaigns/{c.id}/trials/{t.id}/executions",
                 "failures": f"/api/campaigns/{c.id}/trials/{t.id}/failures"},
        "generated_at": datetime.now(UTC),
    })


# -- export of the best parameters ----------------------------------------------------------

EXPORT_MEDIA = {"json": "application/json", "yaml": "application/yaml; charset=utf-8",
                "ros2": "application/yaml; charset=utf-8"}


@dataclass(frozen=True)
class ParamsFile:
    """A file of a campaign's best parameters: its text, media type and download name."""

    text: str
    media_type: str
    filename: str


def best_params_file(engine: Engine, campaign_id: int, fmt_name: str = "json",
                     node: str | None = None) -> ParamsFile:
    """The best parameters of a campaign (physical units) as JSON, YAML or a ROS 2
    parameters file for ``node`` (default ``/<system>_node``). NotFound for an unknown
    campaign, Conflict without a best trial, ValueError for a bad format or node name."""
    if fmt_name not in params_file.FORMATS:
        raise ValueError(f"format must be one of {', '.join(params_file.FORMATS)}, "
                         f"got {fmt_name!r}")
    view = engine.get_campaign(campaign_id)
    c, best = view.campaign, view.best
    if c.kind == VALIDATION:
        raise NotACampaign(c.id, int(c.parent_id or 0))
    if best is None:
        raise Conflict(f"campaign {c.id} has no best trial yet: nothing to export")
    space = SYSTEMS.get(c.system).space
    params = {s.name: best.params[s.name] for s in space.specs if s.name in best.params}
    units = space.units()
    header = (f"Best parameters of campaign {c.id} ({c.name}): {c.system}/{c.context}, "
              f"trial {best.seq}, {c.objective.upper()} {fmt(best.value)} "
              f"{unit(c.objective)}; campaign {c.status}.")
    stem = f"campaign-{c.id}-best"
    if fmt_name == "json":
        meta = {"campaign_id": c.id, "name": c.name, "system": c.system,
                "context": c.context, "status": c.status, "trial_id": best.trial_id,
                "trial_seq": best.seq, "objective": c.objective, "value": best.value,
                "unit": unit(c.objective), "units": units}
        return ParamsFile(params_file.to_json(params, json_safe(meta)), EXPORT_MEDIA["json"],
                          f"{stem}.json")
    if fmt_name == "yaml":
        return ParamsFile(params_file.to_yaml(params, units, header), EXPORT_MEDIA["yaml"],
                          f"{stem}.yaml")
    node = node or f"/{c.system}_node"
    return ParamsFile(params_file.to_ros2(params, units, node, header), EXPORT_MEDIA["ros2"],
                      f"{stem}.ros2.yaml")
