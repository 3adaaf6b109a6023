"""The curation comparison (seed 002 Table IV): the arms differ exactly by the filtered source-train
episodes, evaluate on the same windows, are tested pairwise over seeds, logged with their arm tag and
rendered as Table 4."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from assets.windows.prepare import build_stats
from models.experiment import tracking as T
from models.experiment.comparison import CURATION_FILE, build_curation_table, write_report
from models.experiment.curation_payoff import (
    CURATED,
    EVAL_ROLES,
    MIXED,
    arm_inputs,
    curation_arms,
    payoff_experiment,
    payoff_method,
    run_curation_payoff,
    source_train,
)
from models.experiment.policy_experiment import Budgets, build_memory_bank, policy_roles, prepare_experiment
from models.experiment.reports import curation_table, format_table
from models.ravla.compatibility import CompatibilityOracle
from models.ravla.configuration_ravla import RAVLAConfig
from models.ravla.windows import Features, WindowSampling, episode_tensors

CFG = RAVLAConfig(chunk_size=4, d_model=16, d_item=16, top_k=3, epochs=1, dropout=0.0)
SAMPLING = WindowSampling(feature_stride=2, train_stride=2, memory_stride=4, eval_stride=8)
BUDGETS = Budgets(gate_label_pairs=0, rcs_windows_per_robot=1, decoded_per_robot=1)
# panda/ep1 is a source-train episode the mask filtered; so101/ep2 a filtered target-test episode, which
# neither arm may evaluate on (evaluation is on the curated sets).
FILTERED = {"panda/ep1", "so101/ep2"}


def _curated_roles(synthetic, filtered: set[str]):
    """The curated roles as ``policy_data`` builds them: kept episodes only, statistics of their train split."""
    kept = [e for e in synthetic["episodes"] if e.uid not in filtered]
    splits = {u: s for u, s in synthetic["splits"].items() if u not in filtered}
    stats = build_stats(kept, splits, "v0")
    return policy_roles(kept, splits, stats, synthetic["info"], "v0")


@pytest.fixture(scope="module")
def arms(synthetic):
    return curation_arms(_curated_roles(synthetic, FILTERED), synthetic["episodes"], synthetic["splits"])


@pytest.fixture(scope="module")
def inputs(synthetic, arms):
    data = arms.curated
    tensors = [episode_tensors(e, data.info, data.stats, CFG) for e in data.memory]
    bank = build_memory_bank(tensors, SAMPLING.memory_stride, synthetic["features"], CFG)
    p = prepare_experiment(data, synthetic["features"], bank, CFG, SAMPLING, CompatibilityOracle(CFG.chunk_size))
    return arm_inputs(p, arms, synthetic["features"], SAMPLING)


def _uids(ws) -> set[str]:
    return {ws.episodes[i].uid for i in ws.episode}


# --- the arms' data --------------------------------------------------------------------------------
def test_arms_differ_exactly_by_the_filtered_source_train_episodes(arms, synthetic):
    curated = {e.uid for e in arms.curated.memory}
    mixed = {e.uid for e in arms.mixed.memory}
    every_source_train = {e.uid for e in source_train(synthetic["episodes"], synthetic["splits"])}
    assert mixed == every_source_train and curated < mixed
    assert mixed - curated == {"panda/ep1"} == {e.uid for e in arms.added}
    # Every other role, the statistics and the body clock are the curated arm's own objects.
    for role in ("val", "few_shot", "targets", "source_test", "stats", "info"):
        assert getattr(arms.mixed, role) is getattr(arms.curated, role), role
    assert "so101/ep2" not in {e.uid for e in arms.curated.targets}  # filtered targets stay out of evaluation


def test_a_filtered_robot_without_statistics_is_left_out_with_the_reason(synthetic):
    # Both ur5 train episodes filtered: the curated statistics have no ur5 group, so the mixed arm cannot
    # normalize them and says so instead of training on unnormalized actions.
    filtered = {"ur5/ep0", "ur5/ep1"}
    arms = curation_arms(_curated_roles(synthetic, filtered), synthetic["episodes"], synthetic["splits"])
    assert arms.added == []
    assert set(arms.mixed.left_out) >= filtered
    assert arms.mixed.left_out["ur5/ep0"].startswith("no normalization statistics for ur5")


def test_arms_need_every_ingested_episode(arms, synthetic):
    some = [e for e in synthetic["episodes"] if e.uid != "panda/ep0"]
    with pytest.raises(ValueError, match=r"panda/ep0\) are not among the ingested episodes"):
        curation_arms(arms.curated, some, synthetic["splits"])


def test_only_learned_methods_without_target_data_are_compared():
    assert payoff_method("BC-VLA").learned
    for name in ("VLA + Target Fine-tuning", "Hold (no motion)", "nope"):
        with pytest.raises(ValueError, match="learned and see no target data; got"):
            payoff_method(name)


# --- the arms' windows -----------------------------------------------------------------------------
def test_evaluation_windows_are_identical_and_the_mixed_arm_trains_on_the_filtered_windows(inputs, arms):
    cur, mix = inputs[CURATED], inputs[MIXED]
    for role in EVAL_ROLES:
        a, b = getattr(cur, role), getattr(mix, role)
        assert a is b, role
        np.testing.assert_array_equal(a.start, b.start)
        for k in a.arrays:
            np.testing.assert_array_equal(a.arrays[k], b.arrays[k])
    assert mix.stats is cur.stats and mix.base == cur.base
    assert _uids(mix.train) - _uids(cur.train) == {"panda/ep1"}
    filtered_ticks = next(e for e in arms.added).n_ticks
    assert len(mix.train) == len(cur.train) + len(range(0, filtered_ticks, SAMPLING.train_stride))


def test_missing_features_of_a_filtered_episode_name_the_preset_field(inputs, arms, synthetic):
    f = synthetic["features"]
    without = Features({u: v for u, v in f.visual.items() if u != "panda/ep1"}, f.text, f.scene)
    with pytest.raises(KeyError, match="panda/ep1.*preset field curation_payoff"):
        arm_inputs(inputs[CURATED], arms, without, SAMPLING)


# --- the paired test and the table -----------------------------------------------------------------
def _values(curated: dict[int, float], mixed: dict[int, float]) -> dict:
    return {
        CURATED: {"target/ape": curated, "source/ape": curated, "train/episodes": dict.fromkeys(curated, 10.0)},
        MIXED: {"target/ape": mixed, "source/ape": mixed, "train/episodes": dict.fromkeys(mixed, 12.0)},
    }


def test_the_p_value_pairs_the_seeds():
    from scipy import stats

    # Seeds spread far apart, the mixed arm always a little worse: unpaired, the gap drowns in the spread
    # between seeds; paired, it is the whole signal.
    cur = {0: 0.30, 1: 0.50, 2: 0.70, 3: 0.90}
    mix = {s: v + 0.01 + 0.001 * s for s, v in cur.items()}
    _, _, rows, cells = curation_table("BC-VLA", _values(cur, mix))
    p = cells[MIXED]["target/ape"].p
    assert p == pytest.approx(stats.ttest_rel(list(mix.values()), list(cur.values())).pvalue)
    assert p < 0.001 < 0.5 < stats.ttest_ind(list(mix.values()), list(cur.values())).pvalue
    assert rows[0][4] == "ref." and rows[1][4] == "< 0.001"


def test_the_p_value_boundaries_identical_arms_one_seed_and_unshared_seeds():
    same = {0: 0.4, 1: 0.5, 2: 0.6}
    assert curation_table("BC-VLA", _values(same, dict(same)))[3][MIXED]["target/ape"].p == 1.0
    one = curation_table("BC-VLA", _values({0: 0.4}, {0: 0.5}))
    assert one[3][MIXED]["target/ape"].p is None and one[2][1][4] == "n/a" and "no verdict" in one[0]
    # A seed only one arm ran is not paired: the test is over seeds 0 and 1 only.
    cur, mix = {0: 0.4, 1: 0.6, 2: 0.9}, {0: 0.5, 1: 0.62, 3: 0.1}
    p = curation_table("BC-VLA", _values(cur, mix))[3][MIXED]["target/ape"].p
    from models.experiment.reports import paired_p

    assert p == paired_p({0: 0.5, 1: 0.62}, {0: 0.4, 1: 0.6})


def test_table_columns_counts_and_verdict():
    cur = {0: 0.40, 1: 0.42, 2: 0.41}
    title, header, rows, _ = curation_table("BC-VLA", _values(cur, {s: v + 0.05 for s, v in cur.items()}))
    assert header[0] == "Arm" and "Target APE ↓" in header and "Source APE ↓" in header and "p (target)" in header
    assert [r[0] for r in rows] == [CURATED, MIXED] and rows[0][1] == "10" and rows[1][1] == "12"
    assert rows[0][3] == "0.410 ± 0.010" and rows[1][3] == "0.460 ± 0.010"
    assert (
        "Curation pays off?" in title and "seeds 0, 1, 2" in title and "yes: mixed − curated target APE +0.050" in title
    )
    worse = curation_table("BC-VLA", _values(cur, {s: v - 0.05 + 0.001 * s for s, v in cur.items()}))[0]
    assert "no, the mixed arm is better" in worse


# --- MLflow and the report -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def logged(inputs, arms, tmp_path_factory):
    root = tmp_path_factory.mktemp("mlflow")
    cfg = T.TrackingConfig(root)
    cl = T.client(cfg)
    exp = T.experiment_id(cl, "payoff", cfg)
    with T.tracked_run(cl, exp, "policies", {T.POLICY_TAG: "parent"}) as top:
        pass
    res = run_curation_payoff(cl, exp, inputs, arms, [0, 1], {"xembody.dataset_version": "v0"}, "BC-VLA", BUDGETS, top)
    return cl, exp, top, res


def test_every_arm_run_carries_its_arm_and_seed_under_the_comparison_run(logged):
    cl, _, top, res = logged
    parent = cl.get_run(res.parent_run)
    assert parent.data.tags[T.POLICY_TAG] == T.CURATION_PARENT and parent.data.tags["mlflow.parentRunId"] == top
    assert sorted((r.arm, r.seed) for r in res.runs) == [(CURATED, 0), (CURATED, 1), (MIXED, 0), (MIXED, 1)]
    for r in res.runs:
        run = cl.get_run(r.run_id)
        assert run.info.status == "FINISHED"
        assert run.data.tags[T.CURATION_ARM_TAG] == r.arm and run.data.tags[T.SEED_TAG] == str(r.seed)
        assert run.data.tags[T.POLICY_TAG] == T.CURATION_RUN and run.data.tags[T.METHOD_TAG] == "BC-VLA"
        assert run.data.tags["mlflow.parentRunId"] == res.parent_run
        assert math.isfinite(run.data.metrics["target/ape"]) and math.isfinite(run.data.metrics["source/ape"])
    windows = {r.arm: r.windows for r in res.runs}
    assert windows[MIXED] > windows[CURATED]  # the mixed arm trained on the filtered episode's windows too
    assert "curation/target_ape_p" in parent.data.metrics and "curated/target/ape" in parent.data.metrics


def test_arm_runs_stay_out_of_the_policy_tables(logged):
    cl, _, _, _ = logged
    assert T.policy_runs(cl, "payoff") == []


def test_mlflow_and_the_report_show_the_same_table(logged, tmp_path):
    cl, _, _, res = logged
    artifact = cl.download_artifacts(res.parent_run, f"report/{CURATION_FILE}", str(tmp_path))
    assert open(artifact).read() == res.text + "\n"
    title, header, rows = build_curation_table(cl, "payoff", [r.run_id for r in res.runs])
    assert format_table(header, rows, title) == res.text
    files = write_report(cl, "payoff", tmp_path / "report", curation_runs=[r.run_id for r in res.runs])
    text = (tmp_path / "report" / CURATION_FILE).read_text()
    assert tmp_path / "report" / CURATION_FILE in files and text == res.text + "\n"
    assert "Curation pays off?" in text and text.count("\n") >= 4
    # Given the policy runs only (as experiment_report does for a preset without the comparison), no stale
    # comparison is shown; its note is.
    write_report(cl, "payoff", tmp_path / "quiet", run_ids=[], curation_note="not run: off in demo")
    assert (tmp_path / "quiet" / CURATION_FILE).read_text() == "Table 4. Curation pays off? not run: off in demo\n"
    assert build_curation_table(cl, "payoff", []) is None


def test_the_arms_must_share_their_evaluation_sets(inputs, arms, logged):
    cl, exp, _, _ = logged
    other = dict(inputs)
    other[MIXED] = replace(inputs[MIXED], targets=inputs[MIXED].targets.subset(np.arange(2)))
    with pytest.raises(ValueError, match=r"evaluation sets differ \(targets\)"):
        run_curation_payoff(cl, exp, other, arms, [0], {}, "BC-VLA", BUDGETS)


class _PreparedStub:
    """What ``payoff_experiment`` reads of ``PreparedData``: every ingested episode and split, and the kept ones."""

    def __init__(self, synthetic, filtered: set[str]):
        self.synthetic, self.filtered = synthetic, filtered

    def registered_episodes(self, curated: bool = True):
        return [e for e in self.synthetic["episodes"] if not curated or e.uid not in self.filtered]

    def splits(self, curated: bool = True):
        return {u: s for u, s in self.synthetic["splits"].items() if not curated or u not in self.filtered}


def test_payoff_experiment_records_the_runs_or_why_it_did_not_run(synthetic, inputs, logged):
    import json

    cl, exp, top, _ = logged
    p = inputs[CURATED]
    args = (synthetic["features"], SAMPLING, [0], {}, "BC-VLA", BUDGETS, top)
    # Only a target episode filtered: both arms would train on the same windows, so nothing runs.
    only_target = {"so101/ep2"}
    data = _curated_roles(synthetic, only_target)
    skipped = payoff_experiment(cl, exp, _PreparedStub(synthetic, only_target), data, p, *args)
    assert "filtered no source-train episode" in skipped["skipped"] and "runs" not in skipped
    record = payoff_experiment(
        cl, exp, _PreparedStub(synthetic, FILTERED), _curated_roles(synthetic, FILTERED), p, *args
    )
    assert sorted(r["arm"] for r in record["runs"]) == [CURATED, MIXED] and record["p_target"] is None  # one seed
    assert "Curation pays off?" in record["table"] and record["left_out"] == {}
    json.dumps(record, allow_nan=True)  # what policies.json stores
