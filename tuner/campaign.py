"""A tuning campaign: an objective, a strategy and a budget of trials, as plain state.

The campaign keeps one :class:`TrialRecord` per finished trial (θ, trial-mean metrics, dropped)
and the θ still pending. Strategy values are always recomputed from the *whole* record list
(``tuner.objectives.penalised_values``: a dropped trial's penalty depends on the worst trial seen
so far), and the strategy is rebuilt from (seed, values, pending) whenever it is asked. A
campaign is therefore a pure function of what the service stores, which is how a restarted
server resumes one (``Campaign(..., records=stored, pending=stored_pending)``).

Options beyond the budget (all off by default, and then the campaign behaves as before):

- ``executions``: a :class:`tuner.executions.ExecutionPolicy`. With ``adaptive``, a trial's
  executions are raced against the incumbent (:meth:`Campaign.more_executions`) and the GP is
  told each trial's noise, the variance of its mean in model space
  (:meth:`Campaign.model_noise`), so a trial of 2 executions counts for less than one of 10.
- ``baseline``: θ of the robot's current parameters. It is asked first, and its record
  (``role="baseline"``) is the reference the report compares the choice with; it is told to
  the strategy like any trial but not counted against the budget.
- ``drop_untrusted``: a trial whose consistency diagnostics say APE may mislead
  (``tuner.trust.verdict``) counts as dropped (Sec. IV-D's penalty, never the best). A trial
  without diagnostics is judged sound.
- ``warm_start``: θ chosen by earlier campaigns of the same system (:func:`warm_thetas`).
  They are asked right after the baseline, as the start of the initial design (the strategy's
  own space-filling design fills the rest); they are this campaign's trials, run here, while
  the earlier campaigns' trials are never counted as this campaign's.
- ``prior``: trials of earlier campaigns of the same system (``TrialRecord`` list, e.g. the
  other context's ``records``), told to the strategy as extra points whose noise variance is
  ``PRIOR_NOISE`` × the variance of their model values (:meth:`Campaign.prior_history`): they
  shape the GP from the first proposal, a measured trial of this campaign outweighs them, and
  they are never this campaign's trials (not in ``records``, the budget, ``best`` or the
  report). Only a strategy that takes per-point noise (``gp-bo``) can use them.
- ``stop``: a :class:`StopRule`; the campaign stops before its budget when the expected
  improvement at ``patience`` successive model proposals stayed below ``ei_fraction`` of
  the best value, and ``stopped`` says why.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from tuner import objectives, strategies, trust
from tuner.executions import ExecutionPolicy

ROLES: tuple[str, ...] = ("trial", "baseline")
#: noise variance of a prior point (``Campaign.prior``), as a fraction of the variance of the
#: prior's model values: SD ≈ 0.3 of their spread, so the other context's landscape guides the
#: GP while one of this campaign's own trials at the same place outweighs it about tenfold
PRIOR_NOISE = 0.1


@dataclass(frozen=True)
class TrialRecord:
    """A finished trial: ``theta`` (dim,), trial means ``metrics`` (sse, ape, sol, aol, n_obs)
    and whether it was ``dropped`` (an execution received no observation).

    ``executions`` is how many executions the means are over (0: not recorded) and
    ``variance`` the per-execution sample variance of each metric (raw units, ddof 1; empty
    when not recorded). ``role`` is ``"trial"`` or ``"baseline"`` (the robot's current θ).
    """

    theta: np.ndarray
    metrics: Mapping[str, float]
    dropped: bool = False
    executions: int = 0
    variance: Mapping[str, float] = field(default_factory=dict)
    role: str = "trial"

    def raw(self, objective: objectives.Objective) -> float | None:
        v = self.metrics.get(objective.value)
        return None if v is None else float(v)


@dataclass(frozen=True)
class StopRule:
    """Stop when EI stayed below ``ei_fraction`` × |best raw value| for ``patience`` proposals.

    EI is the expected improvement of the *raw* objective at each model-based proposal,
    integrated over the GP's predictive distribution there (``GPBOStrategy.last_prediction``),
    so ``ei_fraction = 0.01`` reads "the model expects less than 1 % improvement". Only
    strategies that report a predictive distribution (``gp-bo``) can stop early.
    """

    ei_fraction: float = 0.01
    patience: int = 5

    def __post_init__(self) -> None:
        f = self.ei_fraction
        if isinstance(f, bool) or not isinstance(f, int | float) or not 0 < f < 1:
            raise ValueError(f"stop ei_fraction must be a number in (0, 1), got {f!r}")
        p = self.patience
        if isinstance(p, bool) or not isinstance(p, int) or p < 1:
            raise ValueError(f"stop patience must be an integer >= 1, got {p!r}")

    @staticmethod
    def parse(spec: StopRule | Mapping[str, Any] | None) -> StopRule | None:
        if spec is None or isinstance(spec, StopRule):
            return spec
        if not isinstance(spec, Mapping):
            raise ValueError(f"stop must be a mapping {{'ei_fraction': f, 'patience': K}}, "
                             f"got {spec!r}")
        unknown = sorted(set(spec) - {"ei_fraction", "patience"})
        if unknown:
            raise ValueError(f"unknown stop option(s): {', '.join(map(str, unknown))}")
        return StopRule(**spec)


@dataclass
class Campaign:
    """``budget`` trials of ``strategy`` minimising ``objective`` (model space); options in
    the module docstring."""

    objective: str
    strategy: str = "gp-bo"
    seed: int = 0
    budget: int = 30
    dim: int = 6
    records: list[TrialRecord] = field(default_factory=list)
    pending: list[np.ndarray] = field(default_factory=list)
    strategy_options: dict[str, Any] = field(default_factory=dict)
    executions: ExecutionPolicy | Mapping[str, Any] | int | None = None
    baseline: Sequence[float] | np.ndarray | None = None
    warm_start: Sequence[Sequence[float] | np.ndarray] = ()
    stop: StopRule | Mapping[str, Any] | None = None
    #: earlier campaigns' trials for the strategy's prior (module docstring)
    prior: Sequence[TrialRecord] = ()
    #: why the campaign stopped before its budget (None: it did not)
    stopped: str | None = None
    #: EI / |best| at each model-based proposal (the stop rule's evidence), in ask order
    ei_trace: list[float] = field(default_factory=list)
    #: EI / |best| of each θ the last ``ask`` returned (None: not a model proposal, or no
    #: stop rule), for a service to store with the trial and hand back as ``ei_trace``
    last_ei: list[float | None] = field(default_factory=list)
    #: treat a trial whose trust verdict (``tuner.trust.verdict`` of its diagnostics) says
    #: APE may mislead as dropped: penalised for the strategy, never the best
    drop_untrusted: bool = False

    def __post_init__(self) -> None:
        self._objective = objectives.parse_objective(self.objective)
        if isinstance(self.budget, bool) or not isinstance(self.budget, int) or self.budget < 1:
            raise ValueError(f"budget must be an integer >= 1, got {self.budget!r}")
        # Validates the name and the options now rather than at the first ask.
        strategies.make_strategy(self.strategy, self.seed, self.dim, **self.strategy_options)
        self.pending = [np.asarray(p, dtype=float) for p in self.pending]
        self.executions = ExecutionPolicy.parse(self.executions)
        self.stop = StopRule.parse(self.stop)
        if self.baseline is not None:
            self.baseline = _unit_theta("baseline", self.baseline, self.dim)
        self.warm_start = [_unit_theta("warm_start θ", t, self.dim) for t in self.warm_start]
        self.records = [self._judged(r) for r in self.records]
        self.prior = [dataclasses.replace(r, theta=_unit_theta("prior θ", r.theta, self.dim))
                      for r in self.prior]
        if self.prior and not strategies.takes_noise(self.strategy):
            raise ValueError(f"a prior from earlier campaigns needs a strategy that takes "
                             f"per-point noise (gp-bo), not {self.strategy!r}")
        if self.baseline is not None and self.baseline_record() is None:
            # Rows rebuilt from storage carry no role: the first record at the baseline θ is it.
            for i, r in enumerate(self.records):
                if np.allclose(r.theta, self.baseline, rtol=0.0, atol=1e-9):
                    self.records[i] = dataclasses.replace(r, role="baseline")
                    break

    @property
    def policy(self) -> ExecutionPolicy:
        assert isinstance(self.executions, ExecutionPolicy)
        return self.executions

    @property
    def trials(self) -> list[TrialRecord]:
        """The records that count against the budget (the baseline does not)."""
        return [r for r in self.records if r.role == "trial"]

    def _baseline_pending(self) -> bool:
        return self.baseline is not None and any(
            np.array_equal(p, self.baseline) for p in self.pending)

    @property
    def remaining(self) -> int:
        """Trials not yet asked for: budget - finished - pending (0 once stopped)."""
        if self.stopped is not None:
            return 0
        pending = len(self.pending) - int(self._baseline_pending())
        return max(0, self.budget - len(self.trials) - pending)

    @property
    def done(self) -> bool:
        return len(self.trials) >= self.budget or (self.stopped is not None and not self.pending)

    def baseline_record(self) -> TrialRecord | None:
        return next((r for r in self.records if r.role == "baseline"), None)

    def model_values(self) -> list[float]:
        """Strategy-space values of all records, penalties included (lower is better)."""
        raws = [r.raw(self._objective) for r in self.records]
        return objectives.penalised_values(self._objective, raws, [r.dropped for r in self.records])

    def _exec_model_var(self, r: TrialRecord) -> float | None:
        """Per-execution variance of ``r``'s objective in model units (None: not known)."""
        raw, var = r.raw(self._objective), r.variance.get(self._objective.value)
        if r.dropped or var is None or not objectives.is_valid_raw(self._objective, raw) or not (
                np.isfinite(var) and var >= 0):
            return None
        return objectives.model_variance(self._objective, raw, var)

    def _var_floor(self) -> float:
        known = [v for v in map(self._exec_model_var, self.records) if v is not None]
        return float(np.median(known)) if known else 0.0

    def model_noise(self, r: TrialRecord, floor: float | None = None) -> float:
        """Variance of ``r``'s model value: per-execution model variance (floored at the
        campaign's median, ``tuner.executions``) over its executions; 0 when unknown."""
        v = self._exec_model_var(r)
        if v is None and r.executions == 1 and not r.dropped and objectives.is_valid_raw(
                self._objective, r.raw(self._objective)):
            v = 0.0  # one execution has no sample variance: the campaign's floor stands in
        if v is None or r.executions < 1:
            return 0.0
        return max(v, self._var_floor() if floor is None else floor) / r.executions

    def more_executions(self, partial: TrialRecord) -> int:
        """Executions to add to a running trial whose executions so far are summarised by
        ``partial`` (the racing rule of ``tuner.executions``; 0: the trial is finished)."""
        pol = self.policy
        if not pol.adaptive or partial.dropped or partial.executions >= pol.max:
            return 0
        raw = partial.raw(self._objective)
        if not objectives.is_valid_raw(self._objective, raw):
            return 0
        m = objectives.model_value(self._objective, raw)
        se = float(np.sqrt(self.model_noise(partial)))
        best = self.best()
        incumbent = None
        if best is not None:
            incumbent = (objectives.model_value(self._objective, best.raw(self._objective)),
                         float(np.sqrt(self.model_noise(best))))
        return pol.more(partial.executions, m, se, incumbent)

    def prior_history(self) -> tuple[list[tuple[np.ndarray, float]], list[float]]:
        """The prior's (θ, model value) pairs and the noise variance of each (model units):
        valid, not dropped, and not at a θ this campaign has measured (its own trial there
        supersedes the prior's)."""
        own = [r.theta for r in self.records] + list(self.pending)
        pairs = []
        for r in self.prior:
            raw = r.raw(self._objective)
            if r.dropped or not objectives.is_valid_raw(self._objective, raw) or any(
                    np.array_equal(r.theta, t) for t in own):
                continue
            pairs.append((r.theta, objectives.model_value(self._objective, raw)))
        if not pairs:
            return [], []
        spread = float(np.var([v for _, v in pairs])) if len(pairs) > 1 else 1.0
        return pairs, [PRIOR_NOISE * (spread or 1.0)] * len(pairs)

    def _strategy(self) -> strategies.Strategy:
        history = list(zip([r.theta for r in self.records], self.model_values(), strict=True))
        prior, prior_var = self.prior_history()
        s = strategies.rebuild(
            self.strategy, self.seed, prior + history, pending=self.pending, dim=self.dim,
            **self.strategy_options,
        )
        if (self.policy.adaptive or prior) and hasattr(s, "set_noise") and (
                self.records or prior):
            floor = self._var_floor()
            own = [self.model_noise(r, floor) if self.policy.adaptive else 0.0
                   for r in self.records]
            s.set_noise([t for t, _ in prior] + [r.theta for r in self.records],
                        prior_var + own)
        return s

    def _queued(self) -> list[np.ndarray]:
        """Baseline, then warm-start θ, that are neither told nor pending."""
        used = [r.theta for r in self.records] + list(self.pending)
        queue = ([self.baseline] if self.baseline is not None else []) + list(self.warm_start)
        out: list[np.ndarray] = []
        for t in queue:
            if not any(np.array_equal(t, u) for u in used + out):
                out.append(t)
        return out

    def ask(self, n: int = 1) -> list[np.ndarray]:
        """Up to ``n`` new θ (fewer when the budget is nearly used or the stop rule fired);
        they become pending. The baseline comes first and is not counted in the budget."""
        out: list[np.ndarray] = []
        self.last_ei = []
        queue = self._queued()
        if queue and self.baseline is not None and np.array_equal(queue[0], self.baseline):
            out.append(queue.pop(0))
            self.pending.append(out[-1])
            n -= 1
        n = min(int(n), self.remaining)
        take = queue[: max(n, 0)]
        self.pending.extend(take)
        out.extend(take)
        n -= len(take)
        self.last_ei = [None] * len(out)
        if n <= 0:
            return out
        s = self._strategy()
        for _ in range(n):
            if self._should_stop():
                break
            theta = s.ask(1)[0]
            self.last_ei.append(self._note_ei(s))
            self.pending.append(theta)
            out.append(theta)
        return out

    def _should_stop(self) -> bool:
        rule = self.stop
        if not isinstance(rule, StopRule) or len(self.ei_trace) < rule.patience:
            return False
        last = self.ei_trace[-rule.patience:]
        if max(last) >= rule.ei_fraction:
            return False
        self.stopped = (f"expected improvement stayed below {rule.ei_fraction:g} of the best "
                        f"{self._objective.value} for {rule.patience} proposals (max "
                        f"{max(last):.3g}) after {len(self.trials)} of {self.budget} trials")
        return True

    def _note_ei(self, s: strategies.Strategy) -> float | None:
        """Record EI / |best raw| of the proposal just made, if the strategy reports one."""
        pred = getattr(s, "last_prediction", None)
        if self.stop is None or pred is None:
            return None
        # only now: best() scores every record, and most campaigns have no stop rule (at
        # 1,000 trials it was more than half of a random campaign's refill)
        best = self.best()
        if best is None:
            return None
        nodes, weights = pred
        best_raw = best.raw(self._objective)
        raws = np.array([objectives.raw_value(self._objective, v) for v in nodes])
        gain = raws - best_raw if self._objective.maximise else best_raw - raws
        ei = float(np.sum(weights * np.maximum(gain, 0.0)))
        self.ei_trace.append(ei / max(abs(best_raw), objectives.LOG_FLOOR))
        return self.ei_trace[-1]

    def tell(self, record: TrialRecord) -> None:
        """Record a finished trial; its θ stops being pending. The first record at the
        baseline θ becomes the baseline."""
        theta = np.asarray(record.theta, dtype=float)
        self.pending = [p for p in self.pending if not np.array_equal(p, theta)]
        role = record.role
        if role not in ROLES:
            raise ValueError(f"role must be one of {', '.join(ROLES)}, got {role!r}")
        if (self.baseline is not None and np.array_equal(theta, self.baseline)
                and self.baseline_record() is None):
            role = "baseline"
        self.records.append(self._judged(TrialRecord(
            theta, dict(record.metrics), bool(record.dropped), int(record.executions),
            dict(record.variance), role)))

    def _judged(self, record: TrialRecord) -> TrialRecord:
        """``record``, dropped when ``drop_untrusted`` and its APE may mislead."""
        if not self.drop_untrusted or record.dropped or trust.verdict(record.metrics).sound:
            return record
        return dataclasses.replace(record, dropped=True)

    def discard(self, theta: Sequence[float] | np.ndarray) -> None:
        """Forget a pending θ that will not be run (it returns to the budget)."""
        theta = np.asarray(theta, dtype=float)
        self.pending = [p for p in self.pending if not np.array_equal(p, theta)]

    def best_index(self) -> int | None:
        """Index of the best non-dropped record by the campaign's own objective."""
        values = self.model_values()
        good = [
            i for i, r in enumerate(self.records)
            if not r.dropped and objectives.is_valid_raw(self._objective, r.raw(self._objective))
        ]
        return min(good, key=lambda i: values[i]) if good else None

    def best(self) -> TrialRecord | None:
        i = self.best_index()
        return None if i is None else self.records[i]

    def improvement(self) -> dict[str, float] | None:
        """The choice against the baseline: ``{metric: baseline / best}`` for the campaign's
        objective (as a factor, > 1 is better for APE/SSE) and SSE when measured; for SOL/AOL
        the difference best - baseline (nats). None without a baseline or a choice."""
        base, best = self.baseline_record(), self.best()
        if base is None or best is None:
            return None
        out: dict[str, float] = {}
        for key in dict.fromkeys([self._objective.value, "ape", "sse"]):
            b, c = base.metrics.get(key), best.metrics.get(key)
            if b is None or c is None or not (np.isfinite(b) and np.isfinite(c)):
                continue
            if key in ("sol", "aol"):
                out[key] = float(c - b)
            elif c > 0:
                out[key] = float(b / c)
        return out

    @staticmethod
    def from_rows(
        objective: str,
        strategy: str,
        seed: int,
        budget: int,
        rows: Iterable[tuple[Sequence[float], Mapping[str, float], bool]],
        pending: Iterable[Sequence[float]] = (),
        *,
        dim: int,
        baseline: Sequence[float] | np.ndarray | None = None,
        warm_start: Sequence[Sequence[float] | np.ndarray] = (),
        drop_untrusted: bool = False,
        **strategy_options: Any,
    ) -> Campaign:
        """Rebuild from stored rows ``(theta, metrics, dropped)`` in completion order; ``dim``
        is the system's number of parameters; ``baseline`` and ``warm_start`` as stored with
        the campaign (the first row at the baseline θ is the baseline)."""
        return Campaign(
            baseline=baseline,
            warm_start=list(warm_start),
            objective=objective,
            strategy=strategy,
            seed=seed,
            budget=budget,
            dim=dim,
            records=[TrialRecord(np.asarray(t, dtype=float), dict(m), bool(d)) for t, m, d in rows],
            pending=[np.asarray(p, dtype=float) for p in pending],
            strategy_options=dict(strategy_options),
            drop_untrusted=drop_untrusted,
        )


def _unit_theta(label: str, theta: Sequence[float] | np.ndarray, dim: int) -> np.ndarray:
    try:
        x = np.asarray(theta, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{label} must be {dim} numbers in [-1, 1]") from None
    if x.shape != (dim,) or not np.all(np.isfinite(x)) or np.any(np.abs(x) > 1.0):
        raise ValueError(f"{label} must be {dim} finite numbers in [-1, 1], got {theta!r}")
    return x


def warm_thetas(earlier: Sequence[Campaign], k: int = 5) -> list[np.ndarray]:
    """The ``k`` best distinct θ of earlier campaigns (each ranked by its own objective, best
    of each campaign first, then round-robin), to warm-start a campaign of the same system."""
    if isinstance(k, bool) or not isinstance(k, int) or k < 0:
        raise ValueError(f"warm-start size must be an integer >= 0, got {k!r}")
    ranked: list[list[np.ndarray]] = []
    for c in earlier:
        values = c.model_values()
        good = [i for i, r in enumerate(c.records) if not r.dropped
                and objectives.is_valid_raw(c._objective, r.raw(c._objective))]
        ranked.append([c.records[i].theta for i in sorted(good, key=lambda i: values[i])])
    out: list[np.ndarray] = []
    depth = 0
    while len(out) < k and any(depth < len(r) for r in ranked):
        for r in ranked:
            if depth < len(r) and len(out) < k and not any(
                    np.array_equal(r[depth], t) for t in out):
                out.append(r[depth])
        depth += 1
    return out


@dataclass(frozen=True)
class AskRequest:
    """Everything :func:`ask_from_rows` needs to rebuild a campaign from its stored rows and
    ask it: plain values only, so that it can cross to a worker process (pickled)."""

    objective: str
    strategy: str
    seed: int
    budget: int
    dim: int
    #: completed trials in completion order: (θ, metrics, dropped)
    rows: list[tuple[list[float], dict[str, float], bool]]
    #: θ of the trials queued or leased
    pending: list[list[float]]
    n: int
    baseline: list[float] | None = None
    warm_start: list[list[float]] = field(default_factory=list)
    drop_untrusted: bool = False
    strategy_options: dict[str, Any] = field(default_factory=dict)
    stop: dict[str, Any] | None = None
    #: the EI stored with every trial, in the order it was asked (the stop rule's evidence)
    ei_trace: list[float] = field(default_factory=list)


def ask_from_rows(req: AskRequest) -> tuple[list[list[float]], list[float | None], str | None]:
    """Up to ``req.n`` proposals (θ in [-1, 1]), the EI of each, and why the campaign stopped
    (None: it did not). A pure function of the request: the same request gives the same
    answer in this process or another."""
    tuner = Campaign.from_rows(req.objective, req.strategy, req.seed, req.budget, req.rows,
                               req.pending, dim=req.dim, baseline=req.baseline,
                               warm_start=req.warm_start, drop_untrusted=req.drop_untrusted,
                               **req.strategy_options)
    if req.stop:
        tuner.stop = StopRule.parse(req.stop)
        tuner.ei_trace = list(req.ei_trace)
    thetas = tuner.ask(req.n)
    return [[float(x) for x in t] for t in thetas], list(tuner.last_ei), tuner.stopped
