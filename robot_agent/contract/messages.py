"""The wire contract between the APE Tuner server and its robot agents (Zenoh, JSON).

This module is the single source of truth for what travels over Zenoh; ``docs/PROTOCOL.md``
describes the same contract for people writing an agent in another language. It depends on
pydantic and the metrics registry (``perception.metrics``, numpy-level) only, no Zenoh and no
server module, so that a robot can import it without the server's dependencies.

Transport
    Every message is one UTF-8 JSON object carried as a Zenoh payload. Every object has an
    integer ``version`` (:data:`PROTOCOL_VERSION`) and a string ``kind`` naming its model.
    Unknown fields are ignored, so additive changes do not need a new version; a changed or
    removed field does, and the key expressions carry the version too (``apetune/v1/...``,
    see :class:`KeyExprs`).

Exchanges (all are Zenoh queries, answered by exactly one reply)
    * ``get(JOBS_PULL, JobRequest)`` → ok reply :class:`JobReply`, or err reply :class:`ErrorReply`.
    * ``get(RESULTS_REPORT, ExecutionResult)`` → ok reply :class:`ResultAck`, or err reply
      :class:`ErrorReply`. Reporting is idempotent on ``(trial_id, index)``: retry until acked.
      An execution that failed is reported the same way with a :class:`Failure` instead of
      metrics (idempotent on ``(job_id, index)``).
    * ``get(JOBS_RENEW, LeaseRenew)`` → ok reply :class:`LeaseState`, or err reply
      :class:`ErrorReply`: the agent's heartbeat while an execution runs (optional: an agent
      that never renews relies on each report extending its lease).
    * Liveliness token ``KeyExprs.agent(name)`` declared by each agent while it runs.

Decoding is strict and never raises anything but :class:`ProtocolError`, whose ``code`` is one
of :data:`ErrorCode` and whose :meth:`ProtocolError.to_reply` is the :class:`ErrorReply` to send:

* strict JSON: no ``NaN``/``Infinity`` literals, no number that overflows a float (``1e400``),
  integers within a signed 64-bit range, at most :data:`MAX_DEPTH` nested arrays/objects, no
  lone UTF-16 surrogate in any string, at most :data:`MAX_MESSAGE_BYTES`;
* strict types: an integer field takes a JSON integer only (not ``2.0``, ``"2"`` or ``true``), a
  bool field ``true``/``false`` only, a number field a JSON number only (not ``"0.01"``), a
  timestamp an ISO 8601 string only;
* metric domains (:class:`Metrics`, :data:`METRIC_DOMAINS`).

Type and syntax errors are ``malformed``, values outside a metric's domain ``invalid``; both are
non-retryable.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Annotated, Any, Literal, TypeVar

from pydantic import (
    AwareDatetime,
    BaseModel,
    ConfigDict,
    Field,
    StrictBool,
    StrictFloat,
    StrictInt,
    StrictStr,
    StringConstraints,
    ValidationError,
    create_model,
    field_validator,
    model_serializer,
    model_validator,
)
from pydantic_core import PydanticCustomError

from perception.metrics import METRICS

#: Bumped on any incompatible change; also the ``v1`` in every key expression.
PROTOCOL_VERSION: int = 1


class ProtocolError(ValueError):
    """A message that cannot be accepted: ``code`` (an :data:`ErrorCode`) and ``message``."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message

    def to_reply(self) -> ErrorReply:
        return error_reply(self.code, self.message)


#: Default first chunk of every key expression (``Settings.zenoh_key_prefix``); deployments
#: sharing one Zenoh network tell themselves apart by choosing another prefix.
DEFAULT_KEY_PREFIX = "apetune"

#: Key-expression chunks: no wildcards or separators-in-chunk characters, never empty.
_CHUNK_RE = re.compile(r"^[A-Za-z0-9_.\-]+$")


@dataclass(frozen=True)
class KeyExprs:
    """The key expressions of one deployment: ``<prefix>/v<PROTOCOL_VERSION>/...``.

    ``jobs_pull``: server queryable, query payload JobRequest. ``results_report``: server
    queryable, query payload ExecutionResult. ``jobs_renew``: server queryable, query payload
    LeaseRenew. ``agents_all``: liveliness subscription of every
    agent token; :meth:`agent` is one agent's token.
    """

    prefix: str = DEFAULT_KEY_PREFIX

    def __post_init__(self) -> None:
        chunks = self.prefix.split("/")
        if not all(_CHUNK_RE.match(c) for c in chunks):
            raise ProtocolError(
                "invalid", f"key prefix {self.prefix!r} must be '/'-separated [A-Za-z0-9_.-] chunks"
            )

    @property
    def root(self) -> str:
        return f"{self.prefix}/v{PROTOCOL_VERSION}"

    @property
    def jobs_pull(self) -> str:
        return f"{self.root}/jobs/pull"

    @property
    def results_report(self) -> str:
        return f"{self.root}/results/report"

    @property
    def jobs_renew(self) -> str:
        return f"{self.root}/jobs/renew"

    @property
    def agents_prefix(self) -> str:
        return f"{self.root}/agents"

    @property
    def agents_all(self) -> str:
        return f"{self.agents_prefix}/*"

    def agent(self, name: str) -> str:
        """Liveliness key of agent ``name``; raises ProtocolError for a name unusable in a key."""
        if not isinstance(name, str) or not _AGENT_NAME_RE.match(name):
            raise ProtocolError(
                "invalid",
                f"agent name {name!r} must match {AGENT_NAME_PATTERN} "
                "(letters, digits, '_', '.', '-')",
            )
        return f"{self.agents_prefix}/{name}"

    def agent_name(self, key: str) -> str | None:
        """The agent name of a liveliness key ``.../agents/<name>``, or None if it is not one."""
        head = self.agents_prefix + "/"
        if not key.startswith(head):
            return None
        name = key[len(head) :]
        return name if _AGENT_NAME_RE.match(name) else None


#: Agent names become one key-expression chunk, so no '/', '*', '$', '?', '#' or spaces.
AGENT_NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$"
_AGENT_NAME_RE = re.compile(AGENT_NAME_PATTERN)

#: The default deployment's keys: ``apetune/v1/jobs/pull``, ``apetune/v1/results/report``,
#: ``apetune/v1/agents/<name>``.
KEYS = KeyExprs()
JOBS_PULL = KEYS.jobs_pull
RESULTS_REPORT = KEYS.results_report
JOBS_RENEW = KEYS.jobs_renew
AGENTS_ALL = KEYS.agents_all

#: In ``Capabilities.contexts``, "every context of this system".
WILDCARD = "*"

#: The AKF preset of a job that names none, and the only one an agent that predates
#: ``Capabilities.filters`` runs.
DEFAULT_FILTER = "default"

#: Messages larger than this are refused before parsing (a job or a result is < 4 KiB).
MAX_MESSAGE_BYTES = 1 << 20

#: Deepest nesting of JSON arrays/objects accepted (the deepest message has 4 levels); checked
#: before parsing, so a hostile payload can never exhaust the parser's recursion.
MAX_DEPTH = 16

#: Every JSON integer must lie in [-2^63, 2^63): ids, counts and seeds fit a database BIGINT.
INT_BOUND = 2**63

#: Execution indexes lie in [0, MAX_EXECUTIONS) (a trial has at most this many executions).
MAX_EXECUTIONS = 10_000

ErrorCode = Literal[
    "malformed",  # not JSON, not an object, missing/ill-typed fields, wrong kind, too large
    "unsupported_version",  # the message's ``version`` is not PROTOCOL_VERSION
    "invalid",  # well-formed but semantically wrong (e.g. index not part of the job)
    "unknown_job",  # job_id unknown to the server (never leased, or its campaign was deleted)
    "unavailable",  # the server cannot serve right now (shutting down, database down)
    "internal",  # a server bug; the message says what
    "unauthorized",  # a missing (when required), unknown, revoked or another agent's credential
]

#: Whether an agent should retry the same request after this error (same payload).
RETRYABLE: dict[str, bool] = {
    "malformed": False,
    "unsupported_version": False,
    "invalid": False,
    "unknown_job": False,
    "unavailable": True,
    "internal": True,
    "unauthorized": False,
}

AgentName = Annotated[str, StringConstraints(pattern=AGENT_NAME_PATTERN)]
#: Opaque ids (job, campaign, trial) and names (system, context, objective, parameter): printable
#: ASCII without spaces, so that no control character or NUL reaches a log line or a database.
Identifier = Annotated[str, StringConstraints(pattern=r"^[!-~]{1,128}$")]
Name = Annotated[str, StringConstraints(pattern=r"^[!-~]{1,64}$")]
#: A JSON integer, never a float, string or bool.
Int = StrictInt
#: An agent credential as sent: any JSON string (the server refuses one it did not issue as
#: ``unauthorized``, whatever it holds); kept out of reprs so that no log line shows it.
Credential = Annotated[StrictStr | None, Field(default=None, repr=False)]
#: Most leases one agent may ask to hold at once (``Capabilities.max_leases``).
MAX_LEASES = 64
#: A JSON number (an integer is a number too), never a string or bool.
Number = StrictFloat


def _iso_string(v: Any) -> Any:
    # Lax pydantic would read a number as seconds since 1970; the contract says ISO 8601 text.
    if isinstance(v, (int, float)):
        raise ValueError("must be an ISO 8601 string with a UTC offset")
    return v


class _Message(BaseModel):
    """Common base: frozen, unknown fields ignored, ``version`` fixed to PROTOCOL_VERSION."""

    model_config = ConfigDict(extra="ignore", frozen=True)

    version: Int = PROTOCOL_VERSION

    @field_validator("version")
    @classmethod
    def _same_version(cls, v: int) -> int:
        if v != PROTOCOL_VERSION:
            raise ValueError(f"version must be {PROTOCOL_VERSION}")
        return v


class Capabilities(BaseModel):
    """What an agent can run.

    ``systems``: system kinds ('sim', 'vo', 'lo', or a custom kind the server knows).
    ``contexts``: for each system, the contexts (sim: sensor model DN/DNR/DNRC; vo: carpet,
    concrete; lo: clear, clutter) the robot can run; ``"*"`` means any context of that system.
    Every system needs at least one entry.
    ``has_ground_truth``: whether the robot measures ground truth (motion capture), i.e. whether
    the ``sse`` it reports is meaningful.
    ``max_leases``: how many jobs the agent runs at once (1: one at a time, the default; the
    server may cap it lower); a pull while it holds that many ends the oldest.
    ``filters`` (optional, default ``["default"]``): the named AKF presets
    (``perception.akf.AKF_PRESETS``: ``default``, ``paper``) the robot can filter with; a job's
    ``akf`` is always one of them. An agent that predates the field runs the default filter only.
    """

    model_config = ConfigDict(extra="ignore", frozen=True)

    systems: list[Name] = Field(min_length=1, max_length=32)
    contexts: dict[Name, Annotated[list[Name], Field(max_length=64)]] = Field(max_length=32)
    has_ground_truth: StrictBool = False
    max_leases: Int = Field(default=1, ge=1, le=MAX_LEASES)
    filters: list[Name] = Field(default_factory=lambda: [DEFAULT_FILTER], min_length=1,
                                max_length=16)

    @model_validator(mode="after")
    def _contexts_cover_systems(self) -> Capabilities:
        missing = [s for s in self.systems if not self.contexts.get(s)]
        if missing:
            raise ValueError(f"contexts must list at least one context for {', '.join(missing)}")
        extra = sorted(set(self.contexts) - set(self.systems))
        if extra:
            raise ValueError(f"contexts names systems not in systems: {', '.join(extra)}")
        return self

    def can_run(self, system: str, context: str, needs_ground_truth: bool = False,
                akf: str = "default") -> bool:
        """The one rule of who may run what: ``system`` is advertised, ``context`` is listed
        for it (``"*"``: any context), a job whose objective ``needs_ground_truth`` (an
        ``sse`` campaign or a validation) goes only to a robot that has it, and a campaign's
        filter preset ``akf`` only to a robot that lists it in ``filters``."""
        if akf not in self.filters:
            return False
        # Case-insensitive: the server spells contexts canonically ('DN', 'carpet') whatever
        # spelling the agent advertised.
        contexts = {c.casefold() for c in self.contexts.get(system, [])}
        fits = system in self.systems and (context.casefold() in contexts or WILDCARD in contexts)
        return fits and (self.has_ground_truth or not needs_ground_truth)


class JobRequest(_Message):
    """Agent → server on :data:`JOBS_PULL`: "give me work I can run"."""

    kind: Literal["job_request"] = "job_request"
    agent: AgentName
    capabilities: Capabilities
    #: the agent's credential (``docs/PROTOCOL.md`` §4.8); optional unless the server requires it
    credential: Credential


class Job(BaseModel):
    """One leased unit of work: some executions of one trial (one θ).

    ``theta`` is the normalized parameter vector (each coordinate in [-1, 1]); ``params`` the
    same point in physical units (name → value, see ``perception.params``). ``executions`` are
    the execution indexes (0-based, within the trial) to run and report, and ``seeds[i]`` the
    RNG seed of ``executions[i]`` (a rerun with the same seed must give the same result on a
    simulated system). ``lease_expires_at`` (UTC) is when the server may hand the executions not
    yet reported to another agent.
    """

    model_config = ConfigDict(extra="ignore", frozen=True)

    job_id: Identifier
    campaign_id: Identifier
    trial_id: Identifier
    system: Name
    context: Name
    theta: list[Number] = Field(min_length=1, max_length=64)
    params: dict[Name, Int | Number] = Field(max_length=64)
    executions: list[Annotated[Int, Field(ge=0, lt=MAX_EXECUTIONS)]] = Field(
        min_length=1, max_length=MAX_EXECUTIONS
    )
    seeds: list[Annotated[Int, Field(ge=0, lt=2**63)]]
    objective: Name
    lease_expires_at: AwareDatetime
    #: the campaign's AKF preset (``perception.akf.AKF_PRESETS``); the system's filter
    #: settings (rate, bounds, windows) are the robot's, the preset picks the adaptation rules
    akf: Name = DEFAULT_FILTER

    _iso = field_validator("lease_expires_at", mode="before")(_iso_string)

    @field_validator("theta")
    @classmethod
    def _theta_in_box(cls, v: list[float]) -> list[float]:
        for i, u in enumerate(v):
            if not math.isfinite(u) or not -1.0 <= u <= 1.0:
                raise ValueError(f"theta[{i}] = {u} is outside [-1, 1]")
        return v

    @model_validator(mode="after")
    def _seeds_match(self) -> Job:
        if len(self.seeds) != len(self.executions):
            raise ValueError("seeds must have one entry per execution")
        if len(set(self.executions)) != len(self.executions):
            raise ValueError("executions must be distinct")
        return self


class JobReply(_Message):
    """Server → agent, ok reply on :data:`JOBS_PULL`.

    ``job`` is None when there is no work for this agent; ``retry_after`` (seconds, ≥ 0) is then
    the server's hint of how long to wait before pulling again (agents may wait longer).
    """

    kind: Literal["job_reply"] = "job_reply"
    job: Job | None = None
    retry_after: Number = Field(default=0.0, ge=0.0, le=3600.0)


#: Largest magnitude of any metric: sums and means over a campaign's executions stay finite.
METRIC_MAGNITUDE = 1e12
#: Largest ``n_obs`` (the registry's bound: a 200 Hz filter clock observing for 58 days).
MAX_N_OBS = int(METRICS["n_obs"].maximum or 10**9)
#: ``aol`` must equal ``sol / n_obs`` within this relative tolerance (of max(1, |sol / n_obs|)):
#: float32 arithmetic on the robot passes, an AOL from another execution does not.
AOL_TOLERANCE = 1e-6

#: Each metric's domain as sent on the wire (``docs/PROTOCOL.md`` §3.3 states the same rules).
METRIC_DOMAINS: dict[str, str] = {
    "sse": "null (no ground truth) or a finite number in [0, 1e12], (m/s)² + (rad/s)²",
    "ape": "a finite number in [0, 1e12], (m/s)² + (rad/s)²",
    "sol": "a finite number in [-1e12, 1e12], nats",
    "aol": "sol / n_obs within a relative 1e-6, nats; null or omitted: derived; null if n_obs = 0",
    "n_obs": f"an integer in [0, {MAX_N_OBS}]",
}


def _optional_domain(name: str) -> str:
    spec = METRICS[name]
    lo = "-1e12" if spec.minimum is None else f"{spec.minimum:g}"
    hi = "1e12" if spec.maximum is None else f"{spec.maximum:g}"
    kind = "an integer" if spec.integer else "a finite number"
    return f"optional: null/omitted or {kind} in [{lo}, {hi}], {spec.unit}"


METRIC_DOMAINS.update({name: _optional_domain(name)
                       for name, spec in METRICS.items() if not spec.core})


def _domain(message: str) -> PydanticCustomError:
    """A value of the right type outside its domain: decoded as ``invalid``, not ``malformed``."""
    return PydanticCustomError("domain", message)


def _finite_or_none(v: Any) -> Any:
    """In Python, a metric that is not a finite number is None (JSON cannot carry NaN)."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def _optional_metric_fields() -> dict[str, Any]:
    """One optional field per optional metric of the registry (``core=False``: the consistency
    diagnostics): a JSON integer for a counting metric, else a number; null or omitted when
    not computed."""
    return {name: (Int | None if spec.integer else Number | None, None)
            for name, spec in METRICS.items() if not spec.core}


#: The optional metrics the wire carries (the registry's ``core=False`` entries at import).
OPTIONAL_METRICS: tuple[str, ...] = tuple(_optional_metric_fields())

_OptionalMetrics = create_model(  # type: ignore[call-overload]
    "_OptionalMetrics", __config__=ConfigDict(extra="ignore", frozen=True),
    **_optional_metric_fields(),
)


class Metrics(_OptionalMetrics):  # type: ignore[misc,valid-type]
    """Metrics of one execution (``perception.metrics``), each within :data:`METRIC_DOMAINS`.

    ``sse`` (m/s)² + (rad/s)²: time-averaged squared error against ground truth (None without
    ground truth). ``ape`` same units: time-averaged trace of the posterior covariance.
    ``sol`` (nats): sum of the observations' log-likelihoods. ``aol`` (nats): sol / n_obs (None
    when n_obs = 0; derived when not given). ``n_obs``: number of observations the filter
    received. Types are strict (no ``"0.01"``, no ``true`` or ``2.0`` for ``n_obs``); values
    outside their domain raise a ``domain`` error (decoded as ``invalid``). Backends hand over
    numpy values through :meth:`from_values`.

    The optional fields :data:`OPTIONAL_METRICS` (consistency diagnostics, e.g. ``nis_ratio``,
    ``ljung_box_p``, ``gap_ape_share``) are each null/omitted or a finite number within the
    registry's domain (``perception.metrics.METRICS``; a p-value or share in [0, 1], NIS ≥ 0).
    """

    model_config = ConfigDict(extra="ignore", frozen=True)

    sse: Number | None = None
    ape: Number
    sol: Number
    aol: Number | None = None
    n_obs: Int

    @field_validator("sse", "ape", "sol", "aol", *OPTIONAL_METRICS, mode="before")
    @classmethod
    def _nan_to_none(cls, v: Any) -> Any:
        return _finite_or_none(v)

    @model_validator(mode="before")
    @classmethod
    def _derive_aol(cls, data: Any) -> Any:
        # Omitted or null aol is derived from sol and n_obs when both are well-typed; the
        # after-validator then checks a given one against the same quotient.
        if isinstance(data, Mapping) and _finite_or_none(data.get("aol")) is None:
            sol, n = data.get("sol"), data.get("n_obs")
            if (
                type(n) is int
                and 0 < n <= MAX_N_OBS
                and type(sol) in (int, float)
                and math.isfinite(sol)
            ):
                return {**data, "aol": sol / n}
        return data

    @model_validator(mode="after")
    def _domains(self) -> Metrics:
        # Bounds from the metrics registry (one source for every layer), then the magnitude
        # cap that keeps a campaign's sums finite.
        for name in ("sse", "ape", "sol", "n_obs", *OPTIONAL_METRICS):
            v = getattr(self, name)
            if v is None:
                continue
            why = METRICS[name].check(v)
            if why is None and abs(v) > METRIC_MAGNITUDE:
                why = f"{name} must be within ±{METRIC_MAGNITUDE:g}, got {v!r}"
            if why is not None:
                raise _domain(why)
        if self.n_obs == 0:
            if self.aol is not None:
                raise _domain("aol must be null when n_obs = 0")
        else:
            expected = self.sol / self.n_obs
            if self.aol is None or abs(self.aol - expected) > AOL_TOLERANCE * max(
                1.0, abs(expected)
            ):
                raise _domain(
                    f"aol = {self.aol} is not sol / n_obs = {expected:.9g} "
                    f"(relative tolerance {AOL_TOLERANCE:g})"
                )
        return self

    @model_serializer(mode="wrap")
    def _omit_unset_optional(self, handler: Any) -> dict[str, Any]:
        # An optional metric not computed is omitted (not null): a message from a backend
        # without diagnostics is byte for byte what it was before they existed.
        return {k: v for k, v in handler(self).items()
                if v is not None or k not in OPTIONAL_METRICS}

    @classmethod
    def from_values(cls, values: Mapping[str, Any]) -> Metrics:
        """Metrics from a backend's dict of Python or numpy numbers (``perception.metrics``
        rows): integral floats and numpy integers become ``n_obs``, NaN becomes None. Raises
        ValueError (a pydantic ValidationError) when a value is outside its domain."""
        out: dict[str, Any] = {}
        for key in ("sse", "ape", "sol", "aol"):
            if key in values and values[key] is not None:
                out[key] = _finite_or_none(float(values[key]))
        n = values.get("n_obs")
        if n is not None and not isinstance(n, (bool, str)) and float(n).is_integer():
            n = int(n)
        out["n_obs"] = n
        for key in OPTIONAL_METRICS:
            v = values.get(key)
            if v is None or isinstance(v, (bool, str)):
                out[key] = v
            elif METRICS[key].integer and float(v).is_integer():
                out[key] = int(v)
            else:
                out[key] = _finite_or_none(float(v))
        return cls.model_validate({k: v for k, v in out.items() if v is not None})

    def as_floats(self) -> dict[str, float]:
        """Plain floats for the tuner and storage: null becomes NaN; an optional metric is
        left out when it was not sent (or null)."""
        return {k: (float("nan") if v is None else float(v))
                for k, v in self.model_dump().items()
                if v is not None or k not in OPTIONAL_METRICS}


#: Longest failure reason (characters, one line).
MAX_REASON_CHARS = 500
#: Largest output tail kept with a failure (bytes of UTF-8).
TAIL_BYTES = 2048

#: Why an execution failed (``Failure.code``); ``docs/PROTOCOL.md`` §3.3.1 says the same.
FAILURE_CODES: dict[str, str] = {
    "spawn": "the robot's program could not be started",
    "exit": "the program exited with a non-zero status or was killed by a signal",
    "timeout": "the execution did not finish within the agent's timeout",
    "output": "missing, empty, ambiguous or garbled output (incl. times that do not increase, "
              "non-finite values)",
    "time": "the output's time span is shorter than a filter step or implausibly long",
    "no_observation": "the pipeline never tracked: no observation to score",
    "ground_truth": "the ground truth is missing, garbled or does not overlap the odometry",
    "metrics": "the backend produced metrics outside the contract's domains",
    "internal": "the backend raised an unexpected error (a bug, or a broken robot)",
}
FailureCode = Literal[
    "spawn", "exit", "timeout", "output", "time", "no_observation", "ground_truth", "metrics",
    "internal",
]

#: Characters a reason may not hold: every control character (it is one line).
_REASON_BAD = re.compile(r"[\x00-\x1f\x7f-\x9f]")
#: Characters a tail may not hold: control characters but tab, newline, carriage return.
_TAIL_BAD = re.compile(r"[\x00-\x08\x0b\x0c\x0e-\x1f\x7f]")


def one_line(text: str, limit: int = MAX_REASON_CHARS) -> str:
    """``text`` as a failure reason: control characters and whitespace runs (newlines
    included) as one space, at most ``limit`` characters; never empty."""
    plain = str(text).encode("utf-8", errors="replace").decode("utf-8")
    line = " ".join(_REASON_BAD.sub(" ", plain).split())[:limit]
    return line or "no reason given"


def clip_tail(text: str, limit: int = TAIL_BYTES) -> str:
    """The last ``limit`` bytes (UTF-8) of ``text`` on character boundaries, with control
    characters other than tab/newline/CR shown as U+FFFD (a database cannot store NUL)."""
    # A lone surrogate (a file name read with surrogateescape) cannot travel: '?' instead.
    data = _TAIL_BAD.sub("\ufffd", str(text)).encode("utf-8", errors="replace")
    return data[-limit:].decode("utf-8", errors="ignore")


class Failure(BaseModel):
    """Why an execution produced no metrics.

    ``code``: one of :data:`FAILURE_CODES`. ``reason``: one line (no control character) of
    1..:data:`MAX_REASON_CHARS` characters. ``output_tail``: the end of the program's
    stdout/stderr, at most :data:`TAIL_BYTES` bytes of UTF-8, newlines and tabs allowed,
    no other control character. Over-long or multi-line values are refused (``invalid``),
    not cut: :func:`one_line` and :func:`clip_tail` are how an agent makes them fit.
    """

    model_config = ConfigDict(extra="ignore", frozen=True)

    code: FailureCode
    reason: Annotated[str, StringConstraints(min_length=1)]
    output_tail: str = ""

    @field_validator("reason")
    @classmethod
    def _one_line(cls, v: str) -> str:
        if len(v) > MAX_REASON_CHARS:
            raise _domain(f"reason has {len(v)} characters, more than {MAX_REASON_CHARS}")
        if _REASON_BAD.search(v):
            raise _domain("reason must be one line without control characters")
        if not v.strip():
            raise _domain("reason must not be blank")
        return v

    @field_validator("output_tail")
    @classmethod
    def _bounded_tail(cls, v: str) -> str:
        size = len(v.encode("utf-8", errors="replace"))
        if size > TAIL_BYTES:
            raise _domain(f"output_tail has {size} bytes of UTF-8, more than {TAIL_BYTES}")
        if _TAIL_BAD.search(v):
            raise _domain("output_tail must not hold control characters other than tab, "
                          "newline and carriage return")
        return v


class ExecutionResult(_Message):
    """Agent → server on :data:`RESULTS_REPORT`: the outcome of execution ``index`` of a trial.

    Exactly one of ``metrics`` (the execution ran and was scored) and ``failure`` (it failed:
    no metric is made up) is given. ``started_at`` / ``finished_at`` are the agent's UTC clock
    around the execution.
    """

    kind: Literal["execution_result"] = "execution_result"
    job_id: Identifier
    trial_id: Identifier
    index: Int = Field(ge=0, lt=MAX_EXECUTIONS)
    metrics: Metrics | None = None
    failure: Failure | None = None
    agent: AgentName
    started_at: AwareDatetime
    finished_at: AwareDatetime
    #: as in :class:`JobRequest`
    credential: Credential

    _iso = field_validator("started_at", "finished_at", mode="before")(_iso_string)

    @model_validator(mode="after")
    def _ordered_times(self) -> ExecutionResult:
        if self.finished_at < self.started_at:
            raise ValueError("finished_at is before started_at")
        if (self.metrics is None) == (self.failure is None):
            raise _domain("give exactly one of metrics (a scored execution) and failure")
        return self

    @property
    def failed(self) -> bool:
        return self.failure is not None


class ResultAck(_Message):
    """Server → agent, ok reply on :data:`RESULTS_REPORT`: the result is durably stored.

    ``status`` is ``recorded`` the first time, ``duplicate`` when (trial_id, index) was already
    stored (a retry, or another agent after a lease expiry); either way the agent is done with it.
    ``lease_active`` (failure reports only) tells whether to go on with the job.
    ``conflict`` (optional, default false) is true with ``duplicate`` when the stored result
    differs from this one: the server kept this one as a conflict, not in the trial's means.
    It is a field, not a third status, so that a version-1 agent (whose decoder knows only the
    two statuses) still takes the ack as final.
    """

    kind: Literal["result_ack"] = "result_ack"
    job_id: Identifier
    trial_id: Identifier
    index: Int = Field(ge=0, lt=MAX_EXECUTIONS)
    status: Literal["recorded", "duplicate"]
    #: After a failure report: whether the job's lease still holds. False when the failure
    #: dropped the trial (or the lease ended otherwise): run no further execution of the job.
    #: None (omitted) after a report with metrics.
    lease_active: StrictBool | None = None
    #: True with ``duplicate`` when this result differs from the stored one (kept as a conflict).
    conflict: StrictBool = False


class LeaseRenew(_Message):
    """Agent → server on :data:`JOBS_RENEW`: "I am still running job ``job_id``".

    Sent while an execution runs, every third of the lease (the reference agent), so that an
    execution longer than the server's lease keeps its lease.
    """

    kind: Literal["lease_renew"] = "lease_renew"
    job_id: Identifier
    agent: AgentName
    #: as in :class:`JobRequest`
    credential: Credential


class LeaseState(_Message):
    """Server → agent, ok reply on :data:`JOBS_RENEW`.

    ``active``: the lease still holds, now until ``expires_at`` (UTC). False when it ended
    (its trial completed, failed or was cancelled, or it expired and was handed to another
    agent, or a newer pull superseded it): finish or abandon the execution in progress, report
    it anyway (it is stored while its index is still missing) and run no further execution of
    the job.
    """

    kind: Literal["lease_state"] = "lease_state"
    job_id: Identifier
    active: StrictBool
    expires_at: AwareDatetime

    _iso = field_validator("expires_at", mode="before")(_iso_string)


class ErrorReply(_Message):
    """Server → agent, err reply on either queryable. ``retryable``: send the same request again
    later (``unavailable``, ``internal``); otherwise retrying the same payload is pointless."""

    kind: Literal["error"] = "error"
    code: ErrorCode
    message: Annotated[str, StringConstraints(max_length=2000)]
    retryable: StrictBool = False


Message = (
    JobRequest | JobReply | ExecutionResult | ResultAck | LeaseRenew | LeaseState | ErrorReply
)
M = TypeVar("M", bound=_Message)

_KINDS: dict[str, type[_Message]] = {
    "job_request": JobRequest,
    "job_reply": JobReply,
    "execution_result": ExecutionResult,
    "result_ack": ResultAck,
    "lease_renew": LeaseRenew,
    "lease_state": LeaseState,
    "error": ErrorReply,
}


def error_reply(code: str, message: str, retryable: bool | None = None) -> ErrorReply:
    """An ErrorReply; ``retryable`` defaults to the code's entry in :data:`RETRYABLE`."""
    return ErrorReply(
        code=code,  # type: ignore[arg-type]
        message=message[:2000],
        retryable=RETRYABLE.get(code, False) if retryable is None else retryable,
    )


def encode(message: _Message) -> bytes:
    """UTF-8 JSON bytes of ``message`` (NaN metrics as null, datetimes ISO 8601)."""
    return message.model_dump_json().encode("utf-8")


#: A JSON string literal (escapes included), removed before counting brackets.
_JSON_STRING_RE = re.compile(r'"(?:[^"\\]|\\.)*"', re.DOTALL)


def nesting_depth(text: str) -> int:
    """The deepest nesting of ``[``/``{`` outside string literals of JSON ``text``, counted
    without recursion and up to just past :data:`MAX_DEPTH` (an upper bound for text that is
    not valid JSON, which the parser refuses anyway). The REST layer uses it too."""
    if text.count("[") + text.count("{") <= MAX_DEPTH:
        return 0  # the common case: a handful of brackets cannot nest deeper than the limit
    depth = deepest = 0
    for c in _JSON_STRING_RE.sub("", text):
        if c in "[{":
            depth += 1
            if depth > deepest:
                deepest = depth
                if deepest > MAX_DEPTH:
                    break
        elif c in "]}":
            depth -= 1
    return deepest


def _refuse_constant(name: str) -> Any:
    raise ValueError(f"{name} is not JSON (a non-finite metric travels as null)")


def _finite_float(text: str) -> float:
    v = float(text)
    if not math.isfinite(v):
        raise ValueError(f"number {text[:40]} overflows a 64-bit float")
    return v


def _bounded_int(text: str) -> int:
    if len(text) > 20:  # 2^63 has 19 digits; refuse before converting a megabyte of digits
        raise ValueError(f"integer {text[:40]}... is out of range")
    v = int(text)
    if not -INT_BOUND <= v < INT_BOUND:
        raise ValueError(f"integer {v} is outside the signed 64-bit range")
    return v


def _check_strings(obj: Any) -> None:
    """Refuse lone UTF-16 surrogates (``"\\ud800"``) anywhere: no database or log can store them.
    Recursion is bounded by MAX_DEPTH, checked before parsing."""
    if isinstance(obj, str):
        try:
            obj.encode("utf-8")
        except UnicodeEncodeError:
            raise ValueError("a string holds a lone UTF-16 surrogate escape") from None
    elif isinstance(obj, dict):
        for k, v in obj.items():
            _check_strings(k)
            _check_strings(v)
    elif isinstance(obj, list):
        for v in obj:
            _check_strings(v)


def _load_object(data: bytes | bytearray | memoryview | str | None) -> dict[str, Any]:
    """The payload as a JSON object under the strict rules of this module; ProtocolError only."""
    if data is None:
        raise ProtocolError("malformed", "empty payload; expected a JSON object")
    try:
        if isinstance(data, str):
            text = data
            size = len(data)  # a lower bound of the UTF-8 size, checked again below
        else:
            raw = bytes(data)
            size = len(raw)
            if size > MAX_MESSAGE_BYTES:
                raise ProtocolError(
                    "malformed", f"payload of {size} bytes exceeds {MAX_MESSAGE_BYTES}"
                )
            text = raw.decode("utf-8")
        if size > MAX_MESSAGE_BYTES or len(text.encode("utf-8")) > MAX_MESSAGE_BYTES:
            raise ProtocolError("malformed", f"payload exceeds {MAX_MESSAGE_BYTES} bytes")
    except UnicodeError as exc:
        raise ProtocolError("malformed", f"payload is not UTF-8: {exc}") from None
    if not text.strip():
        raise ProtocolError("malformed", "empty payload; expected a JSON object")
    if nesting_depth(text) > MAX_DEPTH:
        raise ProtocolError("malformed", f"JSON nested deeper than {MAX_DEPTH} levels")
    try:
        obj = json.loads(
            text,
            parse_constant=_refuse_constant,
            parse_float=_finite_float,
            parse_int=_bounded_int,
        )
        _check_strings(obj)
    except RecursionError:  # cannot happen after the depth check; never let it escape
        raise ProtocolError("malformed", f"JSON nested deeper than {MAX_DEPTH} levels") from None
    except ValueError as exc:  # JSONDecodeError is a ValueError too
        raise ProtocolError("malformed", f"payload is not strict JSON: {exc}") from None
    if not isinstance(obj, dict):
        raise ProtocolError("malformed", f"expected a JSON object, got {type(obj).__name__}")
    return obj


def _check_version(obj: dict[str, Any]) -> None:
    # Checked before validation so that a future version's message gets "unsupported_version"
    # rather than a confusing list of field errors.
    version = obj.get("version")
    if version is None:
        raise ProtocolError("malformed", "missing integer field 'version'")
    if isinstance(version, bool) or not isinstance(version, int):
        raise ProtocolError("malformed", f"'version' must be an integer, got {_short(version)}")
    if version != PROTOCOL_VERSION:
        raise ProtocolError(
            "unsupported_version",
            f"protocol version {version} is not supported; this side speaks {PROTOCOL_VERSION}",
        )


def _summarise(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors()[:5]:
        where = ".".join(str(p) for p in err["loc"]) or "message"
        parts.append(f"{where}: {err['msg']}")
    more = exc.error_count() - len(parts)
    return "; ".join(parts) + (f" (+{more} more)" if more > 0 else "")


#: Pydantic error types that mean "right type, value out of range": decoded as ``invalid``.
_RANGE_ERRORS = frozenset(
    {"domain", "greater_than", "greater_than_equal", "less_than", "less_than_equal"}
)


def _validation_error(kind: str, exc: ValidationError) -> ProtocolError:
    """``invalid`` when every error is a value outside its range, else ``malformed``."""
    domain_only = all(err["type"] in _RANGE_ERRORS for err in exc.errors())
    code = "invalid" if domain_only else "malformed"
    return ProtocolError(code, f"bad {kind}: {_summarise(exc)}")


def _validate(model: type[M], obj: dict[str, Any]) -> M:
    try:
        return model.model_validate(obj)
    except ValidationError as exc:
        raise _validation_error(str(obj.get("kind")), exc) from None
    except RecursionError:  # bounded by MAX_DEPTH already; the promise is ProtocolError only
        raise ProtocolError("malformed", "message nested too deeply") from None


def decode(data: bytes | bytearray | memoryview | str | None, expected: type[M]) -> M:
    """Parse one message of model ``expected``.

    Raises ProtocolError only: ``malformed`` (not strict JSON, not an object, wrong ``kind``,
    bad or missing fields, wrong types), ``unsupported_version`` (a ``version`` other than
    PROTOCOL_VERSION), ``invalid`` (a metric outside its domain).
    """
    obj = _load_object(data)
    _check_version(obj)
    want = expected.model_fields["kind"].default
    kind = obj.get("kind")
    if kind != want:
        raise ProtocolError("malformed", f"expected kind '{want}', got {_short(kind)}")
    return _validate(expected, obj)


def _short(v: Any) -> str:
    text = repr(v)
    return text if len(text) <= 40 else text[:37] + "..."


def decode_any(data: bytes | bytearray | memoryview | str | None) -> Message:
    """Parse a message of any kind (dispatching on ``kind``); raises ProtocolError only."""
    obj = _load_object(data)
    _check_version(obj)
    kind = obj.get("kind")
    model = _KINDS.get(kind) if isinstance(kind, str) else None
    if model is None:
        raise ProtocolError("malformed", f"unknown kind {_short(kind)}")
    return _validate(model, obj)  # type: ignore[return-value]


def decode_job_request(data: bytes | str | None) -> JobRequest:
    return decode(data, JobRequest)


def decode_job_reply(data: bytes | str | None) -> JobReply:
    return decode(data, JobReply)


def decode_execution_result(data: bytes | str | None) -> ExecutionResult:
    return decode(data, ExecutionResult)


def decode_result_ack(data: bytes | str | None) -> ResultAck:
    return decode(data, ResultAck)


def decode_error_reply(data: bytes | str | None) -> ErrorReply:
    return decode(data, ErrorReply)


def decode_lease_renew(data: bytes | str | None) -> LeaseRenew:
    return decode(data, LeaseRenew)


def decode_lease_state(data: bytes | str | None) -> LeaseState:
    return decode(data, LeaseState)
