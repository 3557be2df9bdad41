"""The trust verdict: is a trial's APE a sound estimate of its error, judged without ground truth?

A trial's verdict comes from its consistency diagnostics (``perception.diagnostics``,
aggregated over its executions). APE (Eq. 10) is the filter's own account of its error, so it
can mislead in these known ways, each with a rule:

* **over-confident filter**: innovations larger than the filter predicts, ``NIS / m >
  nis_high``. Its covariance, and so APE, is too small: the filter under-reports.
* **pessimistic filter**: ``NIS / m < nis_low``: APE over-reports.
* **APE made in the dark**: more than ``gap_share`` of APE accumulated through gaps (long
  silent stretches, ``gap_ape_share``). That part is the motion model's guess (Q times the
  time), not a measurement, and through long cut-outs it under-reports the real error
  (docs/BENCHMARKS.md, DNR+C).
* **lagging filter**: whitened innovations correlated at lag 1 above ``rho1_high``: the
  filter follows the motion late, its errors are systematic and its covariance does not see
  them.
* **persistent errors**: the whitened innovations summed over blocks of 10 updates have more
  than ``variance_high`` times the variance a consistent filter gives them
  (``variance_ratio``, the NIS of the sub-sampled innovations). Errors that persist over
  many updates (a registration bias the filter follows, an over-adapted Q) are invisible to
  the per-update NIS and to a small lag-1 autocorrelation but accumulate here; the factor 3
  is the NIS rule's.

The thresholds (:class:`TrustRule`) were set on the simulated studies; their precision and
recall on every study with ground truth are in docs/BENCHMARKS.md
(``benchmarks/bench_trust.py``). A campaign's roll-up counts the trials of each verdict and
names the commonest reason.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

SOUND = "APE is a sound estimate here"
MAY_MISLEAD = "APE may mislead here"


@dataclass(frozen=True)
class TrustRule:
    """Thresholds of the verdict (dimensionless)."""

    nis_high: float = 3.0
    nis_low: float = 0.2
    gap_share: float = 0.3
    rho1_high: float = 0.6
    variance_high: float = 3.0


@dataclass(frozen=True)
class Verdict:
    """A trial's verdict: ``sound`` and, when not, the ``reasons`` (short codes and text)."""

    sound: bool
    reasons: tuple[str, ...] = ()
    codes: tuple[str, ...] = field(default=(), compare=False)

    @property
    def text(self) -> str:
        if self.sound:
            return SOUND
        return f"{MAY_MISLEAD}, because " + "; and ".join(self.reasons)


def verdict(diag: Mapping[str, float], rule: TrustRule | None = None) -> Verdict:
    """The verdict of one trial (or execution) from its diagnostics (keys of
    ``perception.diagnostics.DIAGNOSTIC_NAMES``). Missing or NaN figures give no reason."""
    rule = rule or TrustRule()
    reasons: list[str] = []
    codes: list[str] = []

    def get(key: str) -> float:
        value = diag.get(key, float("nan"))
        try:
            return float(value)
        except (TypeError, ValueError):
            return float("nan")

    nis = get("nis_ratio")
    if nis > rule.nis_high:
        codes.append("over-confident")
        reasons.append(f"the innovations are {nis:.1f}x larger than the filter predicts "
                       f"(NIS/m = {nis:.2f}), so APE under-reports the error")
    elif nis < rule.nis_low:
        codes.append("pessimistic")
        reasons.append(f"the innovations are smaller than the filter predicts "
                       f"(NIS/m = {nis:.2f}), so APE over-reports the error")
    gap = get("gap_ape_share")
    if gap > rule.gap_share:
        codes.append("gaps")
        reasons.append(f"{100 * gap:.0f}% of APE accumulated while no observation came "
                       f"(longest gap {get('longest_gap_s'):.2f} s): that part is the motion "
                       "model's guess, not a measurement")
    rho1 = get("rho1")
    if rho1 > rule.rho1_high:
        codes.append("lagging")
        reasons.append(f"the innovations are correlated (lag-1 autocorrelation {rho1:.2f}): "
                       "the filter lags the motion and its covariance does not see it")
    vr = get("variance_ratio")
    if vr > rule.variance_high:
        codes.append("persistent errors")
        reasons.append(f"the innovations summed over 10 updates are {vr:.1f}x larger than "
                       "the filter predicts: errors persist over many updates (a drift the "
                       "filter follows), so APE under-reports the error")
    return Verdict(sound=not reasons, reasons=tuple(reasons), codes=tuple(codes))


#: The diagnostics a verdict reads; a trial with none of them reported is not judged.
JUDGED_BY: tuple[str, ...] = ("nis_ratio", "gap_ape_share", "rho1", "variance_ratio")


def judge(metrics: Mapping[str, float | None], rule: TrustRule | None = None) -> Verdict | None:
    """The verdict of a trial from its metric map (core metrics and diagnostics, as stored),
    or None when it carries no diagnostics (an agent that does not compute them)."""
    def known(v: object) -> bool:
        try:
            return v is not None and float(v) == float(v)  # type: ignore[arg-type]
        except (TypeError, ValueError):
            return False

    if not any(known(metrics.get(k)) for k in JUDGED_BY):
        return None
    return verdict({k: v for k, v in metrics.items() if v is not None}, rule)


def verdict_dict(v: Verdict | None) -> dict[str, object] | None:
    """A verdict as JSON (REST, pages): ``sound``, ``text``, ``codes``, ``reasons``."""
    if v is None:
        return None
    return {"sound": v.sound, "text": v.text, "codes": list(v.codes), "reasons": list(v.reasons)}


def campaign_verdict(verdicts: Sequence[Verdict]) -> dict[str, object]:
    """Roll-up of a campaign's trial verdicts: counts, the share that may mislead, the
    commonest reason, and a one-line summary."""
    n = len(verdicts)
    doubtful = [v for v in verdicts if not v.sound]
    reasons = Counter(code for v in doubtful for code in v.codes)
    common = reasons.most_common(1)[0][0] if reasons else None
    if n == 0:
        text = "no trials yet"
    elif not doubtful:
        text = f"{SOUND}: every one of {n} trials passes the consistency checks"
    else:
        text = (f"{MAY_MISLEAD} on {len(doubtful)} of {n} trials (mostly: {common}); "
                "rank with those trials dropped, or check them against ground truth")
    return {
        "trials": n,
        "may_mislead": len(doubtful),
        "share_may_mislead": len(doubtful) / n if n else float("nan"),
        "reasons": dict(reasons),
        "commonest_reason": common,
        "text": text,
    }
