"""Champion selection on its boundaries: which run is the candidate (ties, equal APE, non-finite APE,
deployable runs first), the executable-rate gate exactly at its threshold, and whether the alias moves
(a tie with the champion, no current champion, a champion without the metric, either direction)."""

import math

import pytest

from models.experiment.champion import RAW_RATE, AliasVerdict, alias_verdict, gate_passes, pick_candidate


def _run(rid: str, ape: float, has_model: bool = True) -> dict:
    return {"run_id": rid, "method": "m", "seed": 0, "ape": ape, "has_model": has_model}


# --- the candidate ------------------------------------------------------------------------------
def test_the_lowest_ape_is_the_candidate():
    assert pick_candidate([_run("a", 0.5), _run("b", 0.4999), _run("c", 0.6)])["run_id"] == "b"


def test_equal_ape_goes_to_the_first_listed():
    assert pick_candidate([_run("a", 0.4), _run("b", 0.4)])["run_id"] == "a"
    assert pick_candidate([_run("b", 0.4), _run("a", 0.4)])["run_id"] == "b"


def test_only_runs_with_a_model_compete_when_there_are_any():
    runs = [_run("cheap", 0.1, has_model=False), _run("deployable", 0.9)]
    assert pick_candidate(runs)["run_id"] == "deployable"
    # None logged a model: every run competes.
    runs = [_run("a", 0.3, has_model=False), _run("b", 0.2, has_model=False)]
    assert pick_candidate(runs)["run_id"] == "b"
    assert pick_candidate([{"run_id": "x", "ape": 0.2}])["run_id"] == "x"  # no has_model key: no model


def test_a_non_finite_ape_ranks_last_but_is_chosen_when_alone():
    assert pick_candidate([_run("nan", math.nan), _run("inf", math.inf), _run("ok", 7.0)])["run_id"] == "ok"
    assert pick_candidate([_run("nan", math.nan), _run("inf", math.inf)])["run_id"] == "nan"  # a tie at inf
    assert pick_candidate([_run("neg", -math.inf), _run("ok", 0.0)])["run_id"] == "ok"  # -inf is not finite


def test_no_run_is_an_error():
    with pytest.raises(ValueError, match="no policy run"):
        pick_candidate([])


def test_references_and_bounds_are_never_the_candidate():
    runs = [
        {**_run("hold", 0.01), "reference": "reference"},
        {**_run("tool_ik", 0.0), "reference": "bound"},
        _run("policy", 0.5),
        _run("other", 0.6),
    ]
    assert pick_candidate(runs)["run_id"] == "policy"
    # a reference without a model does not make the model-less policies compete either
    runs = [{**_run("ridge", 0.0, has_model=False), "reference": "reference"}, _run("p", 0.9, has_model=False)]
    assert pick_candidate(runs)["run_id"] == "p"
    # a falsy reference marks an ordinary run
    for falsy in (None, "", False):
        assert pick_candidate([{**_run("a", 0.3), "reference": falsy}, _run("b", 0.4)])["run_id"] == "a"


def test_only_references_is_an_error():
    runs = [{**_run("hold", 0.1), "reference": "reference"}, {**_run("mean", 0.05), "reference": "bound"}]
    with pytest.raises(ValueError, match=r"no policy run to choose a champion candidate from \(references are not"):
        pick_candidate(runs)


# --- the gate -------------------------------------------------------------------------------------
def test_the_gate_passes_exactly_at_the_threshold():
    assert gate_passes(0.8, 0.8)
    assert not gate_passes(0.7999999, 0.8)
    assert gate_passes(0.8000001, 0.8)
    assert gate_passes(0.0, 0.0)
    for bad in (math.nan, math.inf, -math.inf):
        assert not gate_passes(bad, 0.0)


# --- whether the alias moves ----------------------------------------------------------------------
def test_no_current_champion_is_replaced_by_a_candidate_that_passes():
    v = alias_verdict("r1", 0.8, 0.8, 0.3)
    assert v == AliasVerdict(True, "target/ape 0.3000, executable rate 0.800")


def test_a_rate_below_the_threshold_never_moves_the_alias_whatever_the_metric():
    v = alias_verdict("r1", 0.79, 0.8, 0.0001, rate_name=RAW_RATE)
    assert v == AliasVerdict(False, "drake/raw_executable_rate 0.790 < required 0.800")
    assert not alias_verdict("r1", math.nan, 0.0, 0.1).move


def test_a_candidate_without_a_finite_metric_is_turned_away():
    for mine in (None, math.nan, math.inf, -math.inf):
        v = alias_verdict("r9", 1.0, 0.5, mine)
        assert v == AliasVerdict(False, "run r9 has no finite 'target/ape' metric")


def test_equal_ape_with_the_champion_keeps_the_champion():
    v = alias_verdict("r2", 1.0, 0.5, 0.25, champion_version="3", theirs=0.25)
    assert v == AliasVerdict(False, "target/ape 0.2500 does not beat champion v3 (0.2500)")
    assert alias_verdict("r2", 1.0, 0.5, 0.2499, champion_version="3", theirs=0.25).move
    assert not alias_verdict("r2", 1.0, 0.5, 0.2501, champion_version="3", theirs=0.25).move


def test_higher_is_better_flips_the_comparison_and_a_tie_still_keeps_the_champion():
    kw = {"champion_version": "1", "theirs": 0.4, "metric": "target/rcs", "lower_is_better": False}
    assert alias_verdict("r", 1.0, 0.5, 0.5, **kw).move
    assert not alias_verdict("r", 1.0, 0.5, 0.3, **kw).move
    assert not alias_verdict("r", 1.0, 0.5, 0.4, **kw).move


def test_a_champion_without_the_metric_is_replaced():
    assert alias_verdict("r", 1.0, 0.5, 9.0, champion_version="1", theirs=None).move


def test_a_champion_with_a_non_finite_metric_is_replaced():
    """NaN compares false both ways: a NaN champion would never be beaten."""
    for theirs in (float("nan"), float("inf"), float("-inf")):
        v = alias_verdict("r", 1.0, 0.5, 0.3, champion_version="1", theirs=theirs)
        assert v == AliasVerdict(True, "target/ape 0.3000, executable rate 1.000"), theirs
    assert not alias_verdict("r", 1.0, 0.5, float("nan"), champion_version="1", theirs=float("nan")).move
