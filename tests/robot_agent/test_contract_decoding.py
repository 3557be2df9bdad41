"""Strict decoding of the wire contract: what a hostile or careless agent sends, refused with a
non-retryable ``malformed`` or ``invalid``; and a fuzz test that nothing but ProtocolError ever
escapes the decoder."""

from __future__ import annotations

import json
import math
from datetime import UTC, datetime, timedelta
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from robot_agent.contract import messages as wire

NOW = datetime(2026, 12, 15, 12, 0, 0, tzinfo=UTC)


def _result_obj(**metrics: Any) -> dict[str, Any]:
    """A well-formed execution_result as a JSON object; ``metrics`` overrides its metrics."""
    base = {"sse": 0.5, "ape": 0.25, "sol": -3.0, "aol": -0.1, "n_obs": 30}
    base.update(metrics)
    for k in [k for k, v in base.items() if v is _DROP]:
        del base[k]
    return {
        "version": 1,
        "kind": "execution_result",
        "job_id": "abc123",
        "trial_id": "7",
        "index": 1,
        "metrics": base,
        "agent": "robot-1",
        "started_at": NOW.isoformat(),
        "finished_at": (NOW + timedelta(seconds=2)).isoformat(),
    }


_DROP = object()


def _refused(payload: bytes | str, code: str, fragment: str) -> None:
    with pytest.raises(wire.ProtocolError) as err:
        wire.decode_execution_result(payload)
    assert err.value.code == code, err.value.message
    assert fragment.lower() in err.value.message.lower(), err.value.message
    reply = err.value.to_reply()
    assert reply.retryable is False and reply.kind == "error" and reply.version == 1


def test_well_formed_result_decodes() -> None:
    res = wire.decode_execution_result(json.dumps(_result_obj()))
    assert res.metrics.ape == 0.25 and res.metrics.n_obs == 30 and res.index == 1


@pytest.mark.parametrize(
    ("literal", "fragment"),
    [
        ("NaN", "not JSON"),
        ("Infinity", "not JSON"),
        ("-Infinity", "not JSON"),
        ("1e400", "overflows"),
        ("-1e400", "overflows"),
    ],
)
def test_non_finite_literals_are_malformed(literal: str, fragment: str) -> None:
    text = json.dumps(_result_obj(ape=0.123456)).replace("0.123456", literal)
    assert literal in text
    _refused(text, "malformed", fragment)


@pytest.mark.parametrize("value", ["nan", "inf", "0.01", True, None, [], {}])
def test_ape_must_be_a_json_number(value: Any) -> None:
    _refused(json.dumps(_result_obj(ape=value)), "malformed", "metrics.ape")


@pytest.mark.parametrize("value", ["0.01", True, "nan"])
def test_sse_sol_aol_must_be_numbers(value: Any) -> None:
    for field in ("sse", "sol", "aol"):
        _refused(json.dumps(_result_obj(**{field: value})), "malformed", f"metrics.{field}")


@pytest.mark.parametrize("value", [30.0, "30", True, 2.5, None])
def test_n_obs_must_be_a_json_integer(value: Any) -> None:
    _refused(json.dumps(_result_obj(n_obs=value)), "malformed", "metrics.n_obs")


@pytest.mark.parametrize("value", [2.0, "2", True, False, None, 1.5])
def test_index_must_be_a_json_integer(value: Any) -> None:
    obj = _result_obj()
    obj["index"] = value
    _refused(json.dumps(obj), "malformed", "index")


@pytest.mark.parametrize("value", [1.0, "1", True])
def test_version_must_be_a_json_integer(value: Any) -> None:
    obj = _result_obj()
    obj["version"] = value
    _refused(json.dumps(obj), "malformed", "version")


@pytest.mark.parametrize(
    ("metrics", "fragment"),
    [
        ({"ape": -0.05}, "ape must be >= 0, got -0.05"),
        ({"ape": -1}, "ape must be >= 0"),
        ({"ape": 1e308}, "within"),
        ({"sse": -1e-9}, "sse"),
        ({"sse": 1e308}, "sse"),
        ({"sol": 1e308, "aol": _DROP}, "sol"),
        ({"n_obs": -1}, "n_obs must be >= 0"),
        ({"n_obs": 2**63 - 1}, "n_obs"),
        ({"n_obs": 10**9 + 1}, "n_obs"),
        ({"aol": -0.2}, "aol"),  # sol / n_obs is -0.1
        ({"aol": 5.0, "n_obs": 0, "sol": 0.0}, "n_obs = 0"),
    ],
)
def test_metrics_outside_their_domain_are_invalid(metrics: dict, fragment: str) -> None:
    _refused(json.dumps(_result_obj(**metrics)), "invalid", fragment)


def test_index_beyond_any_trial_is_invalid_not_a_database_overflow() -> None:
    for index in (2**63 - 1, wire.MAX_EXECUTIONS):
        obj = _result_obj()
        obj["index"] = index
        with pytest.raises(wire.ProtocolError) as err:
            wire.decode_execution_result(json.dumps(obj))
        assert err.value.code in ("malformed", "invalid") and "index" in err.value.message


def test_integers_beyond_64_bits_are_malformed() -> None:
    _refused(json.dumps(_result_obj(n_obs=2**63)), "malformed", "64-bit")
    text = json.dumps(_result_obj(n_obs=12345)).replace("12345", "9" * 5000)
    _refused(text, "malformed", "out of range")


def test_aol_is_derived_when_omitted_or_null_and_tolerates_float32() -> None:
    for aol in (_DROP, None):
        res = wire.decode_execution_result(json.dumps(_result_obj(aol=aol)))
        assert res.metrics.aol == pytest.approx(-0.1)
    sol = -3.0
    f32 = float(__import__("numpy").float32(sol / 30))  # a robot computing in float32
    res = wire.decode_execution_result(json.dumps(_result_obj(aol=f32)))
    assert res.metrics.aol == f32
    res = wire.decode_execution_result(json.dumps(_result_obj(n_obs=0, sol=0.0, aol=None)))
    assert res.metrics.aol is None and math.isnan(res.metrics.as_floats()["aol"])


def test_sse_may_be_null_but_ape_and_sol_may_not() -> None:
    assert wire.decode_execution_result(json.dumps(_result_obj(sse=None))).metrics.sse is None
    assert wire.decode_execution_result(json.dumps(_result_obj(sse=_DROP))).metrics.sse is None
    _refused(json.dumps(_result_obj(ape=None)), "malformed", "ape")
    _refused(json.dumps(_result_obj(sol=None, aol=_DROP)), "malformed", "sol")


@pytest.mark.parametrize("depth", [wire.MAX_DEPTH + 1, 10_000, 200_000])
def test_deep_nesting_is_malformed_without_recursion_error(depth: int) -> None:
    obj = _result_obj()
    text = json.dumps(obj)[:-1] + ', "pad": ' + "[" * depth + "]" * depth + "}"
    _refused(text, "malformed", "nested deeper")
    _refused(text[: len(text) // 2], "malformed", "")  # truncated as well as deep


def test_brackets_inside_strings_do_not_count_as_nesting() -> None:
    obj = _result_obj()
    obj["note"] = "[" * 1000 + '\\"{' * 100
    assert wire.decode_execution_result(json.dumps(obj)).index == 1


@pytest.mark.parametrize("field", ["job_id", "trial_id", "agent", "note"])
def test_lone_surrogates_are_malformed(field: str) -> None:
    obj = _result_obj()
    obj[field] = "PLACEHOLDER"  # "note": an unknown field, ignored but still checked
    text = json.dumps(obj).replace("PLACEHOLDER", "\\ud800")
    _refused(text, "malformed", "surrogate")
    # A str payload carrying the surrogate itself (not escaped) is refused the same way.
    _refused(text.replace("\\ud800", "\ud800"), "malformed", "UTF-8")


def test_a_surrogate_pair_escape_is_a_valid_character() -> None:
    obj = _result_obj()
    obj["note"] = "PLACEHOLDER"
    res = wire.decode_execution_result(json.dumps(obj).replace("PLACEHOLDER", "\\ud83d\\ude00"))
    assert res.index == 1


@pytest.mark.parametrize("value", ["", "a b", "x\u0000y", "é", "x" * 129, 7, None])
def test_ids_are_printable_ascii_strings(value: Any) -> None:
    obj = _result_obj()
    obj["trial_id"] = value
    _refused(json.dumps(obj), "malformed", "trial_id")


@pytest.mark.parametrize("value", [0, 1765800000.0, "yesterday", "2026-12-15T12:00:00"])
def test_timestamps_are_iso_strings_with_offset(value: Any) -> None:
    obj = _result_obj()
    obj["started_at"] = value
    _refused(json.dumps(obj), "malformed", "started_at")


@pytest.mark.parametrize("value", ["yes", "true", 1, 0, None])
def test_has_ground_truth_is_a_json_bool(value: Any) -> None:
    obj = {
        "version": 1,
        "kind": "job_request",
        "agent": "a",
        "capabilities": {
            "systems": ["sim"],
            "contexts": {"sim": ["DN"]},
            "has_ground_truth": value,
        },
    }
    with pytest.raises(wire.ProtocolError) as err:
        wire.decode_job_request(json.dumps(obj))
    assert err.value.code == "malformed" and "has_ground_truth" in err.value.message


def test_error_message_never_echoes_a_long_input() -> None:
    obj = _result_obj()
    obj["kind"] = "x" * 100_000
    with pytest.raises(wire.ProtocolError) as err:
        wire.decode_execution_result(json.dumps(obj))
    assert len(err.value.message) < 200


def test_backend_values_with_numpy_types_become_metrics() -> None:
    np = pytest.importorskip("numpy")
    m = wire.Metrics.from_values(
        {
            "sse": np.nan,
            "ape": np.float64(0.2),
            "sol": np.float64(-5.0),
            "aol": np.nan,
            "n_obs": np.int64(50),
        }
    )
    assert m.sse is None and m.n_obs == 50 and m.aol == pytest.approx(-0.1)
    with pytest.raises(ValueError):
        wire.Metrics.from_values({"ape": -1.0, "sol": 0.0, "n_obs": 0})
    with pytest.raises(ValueError):
        wire.Metrics.from_values({"ape": 0.1, "sol": 0.0, "n_obs": 2.5})


# -- fuzz: the decoder raises ProtocolError and nothing else -----------------------------------

_json_leaf = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=False, allow_infinity=False),
    st.text(max_size=20),
)
_json = st.recursive(
    _json_leaf,
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=10), inner, max_size=4)
    ),
    max_leaves=30,
)
_fields = st.sampled_from(
    [
        "version",
        "kind",
        "job_id",
        "trial_id",
        "index",
        "metrics",
        "agent",
        "started_at",
        "finished_at",
        "capabilities",
        "job",
        "retry_after",
        "status",
        "code",
        "message",
    ]
)
_kinds = st.sampled_from(["job_request", "job_reply", "execution_result", "result_ack", "error"])


@st.composite
def _near_messages(draw: st.DrawFn) -> bytes:
    """A valid message with some fields replaced by arbitrary JSON: reaches the validators."""
    obj = _result_obj()
    obj["kind"] = draw(_kinds)
    for _ in range(draw(st.integers(0, 3))):
        obj[draw(_fields)] = draw(_json)
    if draw(st.booleans()) and isinstance(obj["metrics"], dict):
        obj["metrics"] = {
            k: draw(_json) if draw(st.booleans()) else v for k, v in obj["metrics"].items()
        }
    return json.dumps(obj).encode()


_decoders = [
    wire.decode_job_request,
    wire.decode_job_reply,
    wire.decode_execution_result,
    wire.decode_result_ack,
    wire.decode_error_reply,
    wire.decode_any,
]


def _only_protocol_errors(data: Any) -> None:
    for decode in _decoders:
        try:
            decode(data)
        except wire.ProtocolError as exc:
            assert exc.code in wire.RETRYABLE and not wire.RETRYABLE[exc.code]
            assert len(exc.message) <= 2000


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=512))
def test_fuzz_arbitrary_bytes(data: bytes) -> None:
    _only_protocol_errors(data)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.text(max_size=256))
def test_fuzz_arbitrary_text(data: str) -> None:
    _only_protocol_errors(data)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_json)
def test_fuzz_arbitrary_json(obj: Any) -> None:
    _only_protocol_errors(json.dumps(obj))


@settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_near_messages())
def test_fuzz_near_valid_messages(data: bytes) -> None:
    _only_protocol_errors(data)


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.sampled_from(list('[]{}",:1ea\\ ') + ["NaN", "true", "\\ud800"]), max_size=200))
def test_fuzz_json_like_noise(tokens: list[str]) -> None:
    _only_protocol_errors("".join(tokens))


# -- failed executions and lease renewal ------------------------------------------------------


def _failure_obj(**failure: Any) -> dict[str, Any]:
    obj = _result_obj()
    del obj["metrics"]
    obj["failure"] = {"code": "timeout", "reason": "did not finish within 600 s",
                      "output_tail": "step 41\nstep 42\n", **failure}
    return obj


def test_a_failure_decodes_without_metrics() -> None:
    r = wire.decode_execution_result(json.dumps(_failure_obj()))
    assert r.failed and r.metrics is None and r.failure.code == "timeout"
    assert r.failure.output_tail == "step 41\nstep 42\n"
    # It round-trips, and a v1 result with metrics still decodes as before.
    assert wire.decode_execution_result(wire.encode(r)) == r
    assert not wire.decode_execution_result(json.dumps(_result_obj())).failed


@pytest.mark.parametrize("failure, code", [
    ({"code": "gremlins"}, "malformed"),
    ({"code": None}, "malformed"),
    ({"reason": 42}, "malformed"),
    ({"reason": "two\nlines"}, "invalid"),
    ({"reason": "tab\there"}, "invalid"),
    ({"reason": "x" * (wire.MAX_REASON_CHARS + 1)}, "invalid"),
    ({"reason": " "}, "invalid"),
    ({"output_tail": "y" * (wire.TAIL_BYTES + 1)}, "invalid"),
    ({"output_tail": "\u20ac" * (wire.TAIL_BYTES // 3 + 1)}, "invalid"),  # bytes, not chars
    ({"output_tail": "bell\x07"}, "invalid"),
    ({"output_tail": ["a"]}, "malformed"),
])
def test_bad_failures_are_refused(failure: dict, code: str) -> None:
    with pytest.raises(wire.ProtocolError) as info:
        wire.decode_execution_result(json.dumps(_failure_obj(**failure)))
    assert info.value.code == code and not wire.RETRYABLE[code]


def test_exactly_one_of_metrics_and_failure() -> None:
    both = {**_failure_obj(), "metrics": _result_obj()["metrics"]}
    neither = {k: v for k, v in _result_obj().items() if k != "metrics"}
    for obj in (both, neither, {**_result_obj(), "failure": None, "metrics": None}):
        with pytest.raises(wire.ProtocolError) as info:
            wire.decode_execution_result(json.dumps(obj))
        assert info.value.code == "invalid" and "exactly one" in info.value.message


def test_one_line_and_clip_tail_make_any_text_fit() -> None:
    assert wire.one_line("a\n\tb\x00c" + "z" * 900) == "a b c" + "z" * 495
    assert wire.one_line("\n\n") == "no reason given"
    tail = wire.clip_tail("\x00" + "\u20ac" * 2000 + "end\n")
    assert len(tail.encode()) <= wire.TAIL_BYTES and tail.endswith("\u20acend\n")
    assert wire.clip_tail("ok\r\n\tfine") == "ok\r\n\tfine"
    assert wire.clip_tail("nul\x00") == "nul\ufffd"
    # Whatever they are given, the result is accepted by the contract.
    wire.Failure(code="exit", reason=wire.one_line("\x00" * 3),
                 output_tail=wire.clip_tail("\udcff" * 5000))


def test_lease_messages_round_trip() -> None:
    renew = wire.LeaseRenew(job_id="abc", agent="robot-1")
    assert wire.decode_lease_renew(wire.encode(renew)) == renew
    state = wire.LeaseState(job_id="abc", active=False, expires_at=NOW)
    assert wire.decode_lease_state(wire.encode(state)) == state
    with pytest.raises(wire.ProtocolError) as info:
        wire.decode_lease_state(json.dumps({"version": 1, "kind": "lease_state",
                                            "job_id": "abc", "active": 1,
                                            "expires_at": NOW.isoformat()}))
    assert info.value.code == "malformed"
    assert wire.KEYS.jobs_renew == "apetune/v1/jobs/renew"


def test_a_failure_built_from_any_text_can_be_sent() -> None:
    failure = wire.Failure(code="internal", reason=wire.one_line("bad \udcff name"),
                           output_tail=wire.clip_tail("file \udcff\n"))
    result = wire.ExecutionResult(job_id="a", trial_id="1", index=0, failure=failure,
                                  agent="robot-1", started_at=NOW, finished_at=NOW)
    assert wire.decode_execution_result(wire.encode(result)).failure == failure
# -- the optional consistency diagnostics ---------------------------------------------------


def test_diagnostics_travel_as_optional_metrics() -> None:
    diag = {"nis_ratio": 1.1, "nis_p": 0.3, "rho1": -0.2, "ljung_box_p": 1.0,
            "gap_ape_share": 0.0, "longest_gap_s": 0.05, "n_innovations": 30}
    msg = wire.decode_execution_result(json.dumps(_result_obj(**diag)))
    floats = msg.metrics.as_floats()
    assert {k: floats[k] for k in diag} == pytest.approx(diag)
    # null or omitted: not computed, left out of the stored map and of the encoding
    msg = wire.decode_execution_result(json.dumps(_result_obj(nis_ratio=None)))
    assert "nis_ratio" not in msg.metrics.as_floats()
    assert "nis_ratio" not in json.loads(wire.encode(msg))["metrics"]
    # a registered name the server does not know yet is ignored, as any unknown field
    assert "nis_ratio_v2" not in wire.decode_execution_result(
        json.dumps(_result_obj(nis_ratio_v2=3.0))).metrics.as_floats()


@pytest.mark.parametrize(
    ("metrics", "fragment"),
    [
        ({"nis_ratio": -0.5}, "nis_ratio must be >= 0"),
        ({"nis_mean": -1e-9}, "nis_mean must be >= 0"),
        ({"nis_p": 1.5}, "nis_p must be <= 1"),
        ({"ljung_box_p": -0.1}, "ljung_box_p must be >= 0"),
        ({"rho1": 1.01}, "rho1 must be <= 1"),
        ({"rho_max": -0.2}, "rho_max must be >= 0"),
        ({"gap_ape_share": 2.0}, "gap_ape_share must be <= 1"),
        ({"silent_ape_share": -1.0}, "silent_ape_share must be >= 0"),
        ({"longest_gap_s": -3.0}, "longest_gap_s must be >= 0"),
        ({"n_innovations": -1}, "n_innovations must be >= 0"),
        ({"variance_ratio": 1e13}, "within"),
    ],
)
def test_diagnostics_outside_their_domain_are_invalid(metrics: dict, fragment: str) -> None:
    _refused(json.dumps(_result_obj(**metrics)), "invalid", fragment)


@pytest.mark.parametrize("value", ["0.5", True, [0.5], {"v": 1}])
def test_diagnostics_must_be_json_numbers(value: Any) -> None:
    _refused(json.dumps(_result_obj(nis_p=value)), "malformed", "nis_p")


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity", "1e400"])
def test_non_finite_diagnostics_are_malformed(literal: str) -> None:
    text = json.dumps(_result_obj(nis_ratio=0.123456)).replace("0.123456", literal)
    assert literal in text
    _refused(text, "malformed", "JSON" if literal != "1e400" else "overflows")


def test_a_counting_diagnostic_takes_an_integer_only() -> None:
    _refused(json.dumps(_result_obj(n_innovations=2.5)), "malformed", "n_innovations")
    _refused(json.dumps(_result_obj(n_innovations=2.0)), "malformed", "n_innovations")


def test_job_preset_and_capability_filters_are_checked() -> None:
    caps = wire.Capabilities(systems=["sim"], contexts={"sim": ["*"]})
    assert caps.filters == ["default"] and not caps.can_run("sim", "DN", akf="paper")
    both = wire.Capabilities(systems=["sim"], contexts={"sim": ["*"]},
                             filters=["default", "paper"])
    assert both.can_run("sim", "DN", akf="paper") and both.can_run("sim", "DN")
    for bad in ([], ["has space"], "paper", [1]):
        with pytest.raises(ValueError):
            wire.Capabilities(systems=["sim"], contexts={"sim": ["*"]}, filters=bad)
