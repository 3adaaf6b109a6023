"""`xembody compare` reads Tables 1 and 2 from a real MLflow store and writes them with the plot."""

from pathlib import Path

import numpy as np
import pytest

from assets.readers.ros2_mapping import load_mapping
from models.experiment import tracking as T
from models.experiment.comparison import run_compare

REPO = Path(__file__).resolve().parents[3]


def test_compare_prints_tables_and_writes_plot(tmp_path, capsys):
    cfg = T.TrackingConfig(tmp_path / "mlflow")
    cl = T.client(cfg)
    exp = T.experiment_id(cl, "xembody", cfg)
    parent = cl.create_run(exp, tags={T.POLICY_TAG: "parent"}).info.run_id
    rng = np.random.default_rng(1)
    for method, table, base in (
        ("Retrieval + Retargeting (no training)", "both", 0.5),
        ("w/o Compatibility Gate", "ablations", 0.6),
    ):
        for seed in range(5):
            r = cl.create_run(
                exp,
                tags={
                    T.POLICY_TAG: "policy",
                    T.METHOD_TAG: method,
                    T.TABLE_TAG: table,
                    T.SEED_TAG: str(seed),
                    "mlflow.parentRunId": parent,
                },
            ).info.run_id
            for k, v in {
                "target/ape": base + 0.01 * rng.normal(),
                "target/ceg": 0.1,
                "target/rcs": 0.3,
                "drake/executable_rate": 1.0,
                "target/pepper_arm/ape": base,
            }.items():
                cl.log_metric(r, k, v)
    assert run_compare("xembody", str(tmp_path / "out"), str(tmp_path / "mlflow")) == 0
    out = capsys.readouterr().out
    assert "Table 1." in out and "Table 2." in out and "w/o Compatibility Gate" in out
    abl = (tmp_path / "out/ablations.txt").read_text()
    gate_row = next(line for line in abl.splitlines() if line.startswith("w/o Compatibility Gate"))
    assert "(p=" in gate_row and "0.6" in gate_row  # paired t-test against the full baseline
    assert (tmp_path / "out/ape_per_target_robot.png").stat().st_size > 1000


def test_documented_ros2_mapping_loads():
    m = load_mapping(REPO / "docs/examples/ros2_mapping.yaml")
    assert m.robot == "panda" and {t.feature for t in m.topics} >= {"observation.state", "action", "ee_pose"}


def test_mean_band_matches_a_hand_computed_t_interval():
    from models.experiment.comparison import mean_band

    # step 0: 1, 2, 3 -> mean 2, sd 1, t(0.975, 2) = 4.302653, half = 4.302653 / sqrt(3) = 2.484138
    # step 1: three equal values -> no spread; step 2: two seeds 1, 3 -> sd sqrt 2, half = t(0.975, 1) = 12.706205
    # step 3: one seed only -> a mean, no band
    b = mean_band([{0: 1.0, 1: 0.5, 2: 1.0, 3: 7.0}, {0: 2.0, 1: 0.5, 2: 3.0}, {0: 3.0, 1: 0.5}])
    assert b.steps.tolist() == [0, 1, 2, 3] and b.n.tolist() == [3, 3, 2, 1]
    assert np.allclose(b.mean, [2.0, 0.5, 2.0, 7.0])
    assert np.allclose(b.hi[:3] - b.mean[:3], [2.484138, 0.0, 12.706205], atol=1e-6)
    assert np.allclose(b.mean[:3] - b.lo[:3], b.hi[:3] - b.mean[:3])
    assert np.isnan(b.lo[3]) and np.isnan(b.hi[3])
    with pytest.raises(ValueError, match="level must lie in"):
        mean_band([{0: 1.0}], level=95)


def _policy_run(cl, exp, parent, method, table, seed, val=None):
    tags = {T.POLICY_TAG: "policy", T.METHOD_TAG: method, T.TABLE_TAG: table, T.SEED_TAG: str(seed)}
    with T.tracked_run(cl, exp, f"{method} / seed {seed}", tags, parent) as rid:
        for step, v in enumerate(val or []):
            T.log_metrics(cl, rid, {"train/loss": 2 * v, "val/loss": v}, step=step)
        T.log_metrics(cl, rid, {"target/ape": 0.5 + 0.01 * seed, "target/pepper_arm/ape": 0.5})
    return rid


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """One real local MLflow store for the loss-plot tests (each uses its own experiment)."""
    cfg = T.TrackingConfig(tmp_path_factory.mktemp("mlflow"))
    return cfg, T.client(cfg)


@pytest.mark.slow
def test_val_loss_plot_reads_histories_from_mlflow_and_is_written(tmp_path, store):
    import matplotlib.pyplot as plt

    from models.experiment.comparison import mean_band, val_loss_plot, write_report

    cfg, cl = store
    exp = T.experiment_id(cl, "xembody", cfg)
    rng = np.random.default_rng(0)
    curves = {
        method: [list(scale * np.exp(-0.3 * np.arange(6)) * (1 + 0.1 * rng.random(6))) for _ in range(3)]
        for method, scale in ((T.PROPOSED, 1.0), ("BC-VLA", 40.0))
    }
    with T.tracked_run(cl, exp, "policies", {T.POLICY_TAG: "parent"}) as parent:
        for method, runs in curves.items():
            for seed, val in enumerate(runs):
                _policy_run(cl, exp, parent, method, "both" if method == T.PROPOSED else "baselines", seed, val)
        _policy_run(cl, exp, parent, "Retrieval + Retargeting (no training)", "both", 0)  # no val/loss at all

    fig = val_loss_plot(cl, "xembody")
    ax = fig.axes[0]
    lines = {ln.get_label().split(" (n=")[0]: ln for ln in ax.get_lines()}
    assert set(lines) == set(curves)  # the training-free method has no curve
    for method, runs in curves.items():
        arr = np.array(runs)
        assert np.allclose(lines[method].get_ydata(), arr.mean(0))
        assert lines[method].get_label().endswith("(n=3)")
        want = mean_band([dict(enumerate(r)) for r in runs])
        assert np.allclose(want.hi - want.mean, 4.302653 * arr.std(0, ddof=1) / np.sqrt(3), atol=1e-5)
    assert ax.get_yscale() == "log"  # the curves span more than a factor 10
    plt.close(fig)

    files = write_report(cl, "xembody", tmp_path / "report")
    assert tmp_path / "report/val_loss.png" in files
    assert (tmp_path / "report/val_loss.png").stat().st_size > 1000


def test_report_without_val_loss_skips_the_plot(tmp_path, store):
    from models.experiment.comparison import val_loss_plot, write_report

    cfg, cl = store
    exp = T.experiment_id(cl, "training-free", cfg)
    with T.tracked_run(cl, exp, "policies", {T.POLICY_TAG: "parent"}) as parent:
        for seed in range(2):
            _policy_run(cl, exp, parent, "Retrieval + Retargeting (no training)", "both", seed)
    assert val_loss_plot(cl, "training-free") is None
    files = write_report(cl, "training-free", tmp_path / "report")
    assert not (tmp_path / "report/val_loss.png").exists()
    assert tmp_path / "report/ape_per_target_robot.png" in files
