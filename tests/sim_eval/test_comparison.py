"""`xembody compare` reads Tables 1 and 2 from a real MLflow store and writes them with the plot."""

from pathlib import Path

import numpy as np

from assets.readers.ros2_mapping import load_mapping
from sim_eval import tracking as T
from sim_eval.comparison import run_compare

REPO = Path(__file__).resolve().parents[2]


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
