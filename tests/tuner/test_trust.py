from __future__ import annotations

import numpy as np
import pytest

from perception.akf import AKFConfig, run_akf
from perception.diagnostics import aggregate_diagnostics, diagnostics_batch
from tuner.trust import MAY_MISLEAD, SOUND, TrustRule, Verdict, campaign_verdict, verdict

CALM = {"nis_ratio": 1.0, "gap_ape_share": 0.0, "longest_gap_s": 0.0, "rho1": 0.0}


def test_each_rule_gives_its_reason() -> None:
    assert verdict(CALM) == Verdict(sound=True)
    assert verdict(CALM).text == SOUND
    over = verdict({**CALM, "nis_ratio": 8.0})
    assert not over.sound and over.codes == ("over-confident",)
    assert over.text.startswith(f"{MAY_MISLEAD}, because the innovations are 8.0x larger")
    assert verdict({**CALM, "nis_ratio": 0.05}).codes == ("pessimistic",)
    gaps = verdict({**CALM, "gap_ape_share": 0.9, "longest_gap_s": 2.5})
    assert gaps.codes == ("gaps",) and "90% of APE" in gaps.text and "2.50 s" in gaps.text
    assert verdict({**CALM, "rho1": 0.9}).codes == ("lagging",)
    both = verdict({**CALM, "nis_ratio": 8.0, "gap_ape_share": 0.9})
    assert both.codes == ("over-confident", "gaps") and "; and " in both.text
    # the thresholds are the rule's
    assert verdict({**CALM, "nis_ratio": 8.0}, TrustRule(nis_high=10.0)).sound


@pytest.mark.parametrize("bad", [{}, {"nis_ratio": float("nan")}, {"nis_ratio": "x"},
                                 {"nis_ratio": None, "rho1": [1]}])
def test_missing_or_malformed_figures_give_no_reason(bad: dict) -> None:
    assert verdict(bad).sound


def test_campaign_roll_up() -> None:
    vs = [verdict(CALM), verdict({**CALM, "gap_ape_share": 0.8}),
          verdict({**CALM, "gap_ape_share": 0.7, "nis_ratio": 9.0})]
    r = campaign_verdict(vs)
    assert r["trials"] == 3 and r["may_mislead"] == 2
    assert r["share_may_mislead"] == pytest.approx(2 / 3)
    assert r["reasons"] == {"gaps": 2, "over-confident": 1}
    assert r["commonest_reason"] == "gaps" and "2 of 3" in r["text"]
    assert campaign_verdict([verdict(CALM)])["text"].startswith(SOUND)
    assert campaign_verdict([])["text"] == "no trials yet"


def test_an_over_confident_filter_on_real_innovations_is_flagged() -> None:
    """End to end: a plain KF told R is 100x smaller than it is."""
    rng = np.random.default_rng(0)
    x = np.cumsum(rng.normal(0, 1e-2, (3, 1500, 3)), axis=1)
    z = x + rng.normal(0, np.sqrt(1e-3), x.shape)
    mask = np.ones(x.shape[:2], dtype=bool)
    cfg = AKFConfig(adapt=False)
    t = np.arange(1500) * cfg.dt
    for r, sound in ((1e-3, True), (1e-5, False)):
        trace = run_akf(z, mask, cfg, innovations=True, Q0=1e-4 * np.eye(3), R0=r * np.eye(3))
        v = verdict(aggregate_diagnostics(diagnostics_batch(trace, t)))
        assert v.sound is sound, v.text


def test_persistent_errors_rule_and_no_verdict_without_diagnostics() -> None:
    from tuner.trust import judge

    slow = verdict({**CALM, "variance_ratio": 8.0})
    assert slow.codes == ("persistent errors",) and "8.0x larger" in slow.text
    assert verdict({**CALM, "variance_ratio": 1.2}).sound
    assert verdict({**CALM, "variance_ratio": 8.0}, TrustRule(variance_high=np.inf)).sound
    # a trial without diagnostics (an older agent) is not judged, never "sound" by default
    assert judge({"ape": 0.1, "sse": None, "n_obs": 10}) is None
    assert judge({"ape": 0.1, "nis_ratio": None}) is None
    assert judge({"ape": 0.1, "variance_ratio": 8.0}).codes == ("persistent errors",)


def test_variance_ratio_sees_persistent_errors_that_lag_one_hides() -> None:
    from perception.diagnostics import autocorrelation, variance_ratio

    rng = np.random.default_rng(0)
    white = rng.standard_normal((4000, 3))
    assert variance_ratio(white) == pytest.approx(1.0, abs=0.15)
    # white noise plus a slow error of the same variance (period ~250 updates), normalised
    # to unit variance: ρ₁ ≈ 1/2, below the lagging rule's 0.6, while the sums over 10
    # updates carry the slow part 10 times (ratio ≈ (10 + 100) / 10 / 2 ≈ 5 > 3)
    slow = white + np.sqrt(2.0) * np.sin(np.arange(4000) / 40.0)[:, None]
    nu = slow / slow.std(axis=0)
    rho1 = float(np.mean(autocorrelation(nu, 1)[0]))
    assert 0.2 < rho1 < TrustRule().rho1_high
    assert variance_ratio(nu) > TrustRule().variance_high
    assert np.isnan(variance_ratio(white[:15]))
