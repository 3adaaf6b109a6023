"""The champion alias and the comparison tables, on a real MLflow sqlite store."""

import numpy as np
import pytest

from models.experiment import tracking as T
from models.experiment.reports import comparison_table, paired_p, strongest


@pytest.fixture(scope="module")
def mlflow_store(tmp_path_factory):
    cfg = T.TrackingConfig(tmp_path_factory.mktemp("mlflow"))
    return cfg, T.client(cfg)  # creating the sqlite schema is the slow part: once per module


@pytest.fixture()
def store(mlflow_store, request):
    cfg, cl = mlflow_store
    name = request.node.name
    return cfg, cl, T.experiment_id(cl, name, cfg)


def _run(cl, exp, ape: float, method="m", seed=0, table="baselines") -> str:
    r = cl.create_run(
        exp, tags={T.POLICY_TAG: "policy", T.METHOD_TAG: method, T.SEED_TAG: str(seed), T.TABLE_TAG: table}
    )
    cl.log_metric(r.info.run_id, "target/ape", ape)
    T.log_json_artifact(cl, r.info.run_id, {"ape": ape}, "policy.json", "policy")
    return r.info.run_id


def test_champion_moves_only_on_a_pass_and_stays_when_worse(store):
    _, cl, exp = store
    first = _run(cl, exp, 0.30)
    d = T.promote_if_better(cl, "pol", first, executable_rate=0.95, min_executable_rate=0.8)
    assert d.promoted and cl.get_model_version_by_alias("pol", T.CHAMPION).run_id == first
    # Better APE but not executable enough: no move.
    risky = _run(cl, exp, 0.10)
    d = T.promote_if_better(cl, "pol", risky, executable_rate=0.5, min_executable_rate=0.8)
    assert not d.promoted and "0.500 < required 0.800" in d.reason
    assert cl.get_model_version_by_alias("pol", T.CHAMPION).run_id == first
    # Executable but worse: no move.
    worse = _run(cl, exp, 0.40)
    d = T.promote_if_better(cl, "pol", worse, executable_rate=1.0, min_executable_rate=0.8)
    assert not d.promoted and "does not beat champion" in d.reason
    assert cl.get_model_version_by_alias("pol", T.CHAMPION).run_id == first
    # Executable and better: moves.
    better = _run(cl, exp, 0.20)
    d = T.promote_if_better(cl, "pol", better, executable_rate=0.9, min_executable_rate=0.8)
    assert d.promoted and str(d.previous) == "1"
    assert cl.get_model_version_by_alias("pol", T.CHAMPION).run_id == better
    # NaN executable rate never promotes.
    assert not T.promote_if_better(cl, "pol", _run(cl, exp, 0.01), float("nan"), 0.8).promoted


def test_tables_from_mlflow_with_paired_t_tests(store):
    _, cl, exp = store
    rng = np.random.default_rng(0)
    for seed in range(5):
        _run(cl, exp, 0.18 + 0.01 * rng.normal(), "BC-VLA", seed)
        _run(cl, exp, 0.13 + 0.01 * rng.normal(), "Proposed Method", seed)
    runs = cl.search_runs([exp])
    values = T.policy_metric_values(
        cl, "test_tables_from_mlflow_with_paired_t_tests", ["target/ape"], run_ids=[r.info.run_id for r in runs]
    )
    rows = values["baselines"]
    assert set(rows) == {"BC-VLA", "Proposed Method"} and len(rows["BC-VLA"]["target/ape"]) == 5
    ref = strongest(rows, "target/ape", exclude=["Proposed Method"])
    assert ref == "BC-VLA"
    header, body, cells = comparison_table(rows, ["target/ape"], reference=ref)
    assert header == ["Method", "APE ↓"]
    prop = cells["Proposed Method"]["target/ape"]
    assert prop.n == 5 and 0.12 < prop.mean < 0.14 and prop.p is not None and prop.p < 0.01
    assert "±" in body[0][1]


def test_paired_p_matches_scipy():
    from scipy import stats

    a = {0: 1.0, 1: 2.0, 2: 3.5, 3: 4.0}
    b = {0: 1.5, 1: 2.1, 2: 3.9, 3: 5.0, 9: 7.0}  # seed 9 has no pair
    assert paired_p(a, b) == pytest.approx(stats.ttest_rel([1, 2, 3.5, 4], [1.5, 2.1, 3.9, 5.0]).pvalue)
    assert paired_p({0: 1.0}, {0: 2.0}) is None
