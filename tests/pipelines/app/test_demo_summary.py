"""`xembody demo`'s closing summary, built from the facts of real Dagster runs, and the demo's defaults."""

from dataclasses import replace

from dagster import DagsterInstance, materialize

from models.experiment.comparison import METRICS
from models.experiment.reports import comparison_table, format_table
from pipelines.app.cli import build_parser
from pipelines.app.demo import DemoReport, RunFacts, run_facts, summary_lines, table_1_cells
from pipelines.definitions import resources_for
from pipelines.defs.ingest import (
    raw_recordings,
    recordings_match_manifest,
    source_conservation,
    source_episodes,
    synced_conservation,
    synced_episodes,
)
from pipelines.defs.validate import recorded_validation


def test_demo_takes_profile_and_data_from_the_environment(monkeypatch):
    monkeypatch.setenv("XEMBODY_PROFILE", "tiny")
    monkeypatch.setenv("XEMBODY_DATA", "/somewhere/data")
    args = build_parser().parse_args(["demo"])
    assert (args.profile, args.data) == ("tiny", "/somewhere/data")
    args = build_parser().parse_args(["demo", "--profile", "small", "--data", "d"])
    assert (args.profile, args.data) == ("small", "d")


def _table_1() -> str:
    """Table 1 as experiment_report's metadata holds it, written by the report's own table code."""
    seeds = {
        "Proposed Method": [1.20, 1.22, 1.18],
        "BC-VLA": [1.50, 1.52, 1.49],
        "Retrieval + Retargeting (no training)": [1.90, 2.00, 1.95],
        "Hold (no motion)": [1.40, 1.40, 1.40],  # a reference: shown beside the rank, not ranked
        "Bound: true tool motion + IK (sees truth)": [0.01, 0.01, 0.01],  # a bound: never first
    }
    values = {
        m: {"target/ape": dict(enumerate(v)), "drake/executable_rate": {0: 1.0, 1: 1.0, 2: 1.0}}
        for m, v in seeds.items()
    }
    header, body, _ = comparison_table(values, METRICS, reference="BC-VLA")
    title = "Table 1. Comparison across baselines, mean ± SD over seeds\np: paired t-test over seeds against 'BC-VLA'"
    return f"```\n{format_table(header, body, title)}\n\n```"


def test_summary_from_real_runs(tmp_path):
    resources = resources_for(tmp_path / "data", "tiny")
    with DagsterInstance.ephemeral() as instance:
        rec = materialize(
            [raw_recordings, recordings_match_manifest, source_episodes, source_conservation],
            partition_key="pepper_arm",
            resources=resources,
            instance=instance,
        )
        main = materialize(
            [synced_episodes, synced_conservation, recorded_validation], resources=resources, instance=instance
        )
    assert rec.success and main.success
    f_rec, f_main = run_facts(rec, 2.0, "recordings[pepper_arm]"), run_facts(main, 30.0, "main")
    synced = f_main.assets["synced_episodes"]
    assert f_rec.assets["raw_recordings"]["episodes"] == 5
    assert synced["kept"] + synced["quarantined"] == 5 and synced["inputs"] == 5
    assert f_main.checks["synced_conservation"]["passed"] is True
    assert {"synced_episodes", "recorded_validation"} <= set(f_main.steps)
    assert all(s > 0 for s in f_main.steps.values())
    rv = f_main.assets["recorded_validation"]
    # The stages this short run leaves out, as their assets and checks report them.
    later = replace(
        f_main,
        assets={
            **f_main.assets,
            "curated_episodes": {"kept": synced["kept"] - 1, "filtered": 1, "reasons": {"score": 1}},
            "episode_windows": {"windows": 120, "by_split": {"train": 80, "val": 10, "test": 30}},
            "curation_evaluation": {"failure_f1": 0.8, "calibration_f1": 1.0, "episodes": 4},
            "policies": {"runs": 15},
            "experiment_report": {"table_1": _table_1()},
            "closed_loop_eval": {
                "scenes_per_robot": 10,
                "rates": {
                    "Scripted expert": {"so101": [1.0, 0.7225, 1.0]},
                    "Hold (no motion)": {"so101": [0.0, 0.0, 0.2775]},
                },
            },
        },
        checks={
            **f_main.checks,
            "kinematic_validation": {
                "passed": True,
                "candidate_method": "Proposed Method",
                "raw_executable_rate": 0.75,
                "repaired_executable_rate": 1.0,
                "threshold": 0.5,
                "champion_moved": True,
            },
        },
    )
    data = tmp_path / "data"
    report = DemoReport("tiny", data, tmp_path / ".xembody" / "dagster", data / "mlflow", 4.0, 40.0, [f_rec, later])
    assert report.ok
    lines = summary_lines(report, cwd=tmp_path)
    text = "\n".join(lines)
    assert len(lines) <= 15 and max(len(line) for line in lines[:-2]) < 200  # read in ten seconds
    assert lines[0].startswith("xembody demo: 2/2 runs ok in 40.0s (profile 'tiny'")
    assert f"5 recorded -> ingestion kept {synced['kept']}, quarantined {synced['quarantined']}" in text
    assert f"curation kept {synced['kept'] - 1}, filtered 1 (score 1)" in text
    assert "120 windows (train 80, test 30, val 10) -> 15 policy runs" in text
    assert "filter F1   failure 0.800, calibration error 1.000 (4 held-out episodes)" in text
    assert f"recorded actions {rv['executable_rate']:.3f} of {rv['chunks']} chunks" in text
    assert "Proposed Method 0.750 as decoded, 1.000 repaired (gate 0.5; champion moved to it)" in text
    assert "Proposed Method APE 1.200 ± 0.020 (p=" in text and "1 of 3 by APE" in text
    assert "strongest baseline BC-VLA 1.503 ± 0.015" in text and "[data/reports/tiny/baselines.txt]" in text
    assert "; Hold (no motion) 1.400 ± 0.000  [" in text
    assert "closed loop success on 10 unseen scenes per target robot (95 % CI):" in text
    assert "Scripted expert: so101 1.00 [0.72, 1.00]" in text and "Hold (no motion): so101 0.00 [0.00, 0.28]" in text
    assert "wall time   generate 4.0s, recordings 2.0s (1 run), main 30.0s" in text
    assert "main steps  synced_episodes " in text or "main steps  recorded_validation " in text
    assert "Open both UIs:  uv run xembody ui\n" in text + "\n"  # data is ./data of the working folder
    assert f"DAGSTER_HOME={tmp_path / '.xembody' / 'dagster'} XEMBODY_DATA={data} XEMBODY_PROFILE=tiny" in text
    assert f"mlflow ui --backend-store-uri sqlite:///{data / 'mlflow' / 'mlflow.db'}" in text
    elsewhere = summary_lines(report, cwd=tmp_path / "sub")
    assert f"uv run xembody ui --data {data}" in "\n".join(elsewhere)
    stages = report.stage_times()
    assert stages[0] == {"stage": "generate recordings", "kind": "generation", "seconds": 4.0}
    assert stages[1] == {"stage": "recordings[pepper_arm]", "kind": "run", "seconds": 2.0}
    assert stages[2]["stage"].startswith("recordings[pepper_arm] / ") and stages[2]["kind"] == "step"
    assert {r["kind"] for r in stages} == {"generation", "run", "step"}


def test_summary_says_what_did_not_run(tmp_path):
    failed = RunFacts("main", "r1", False, 3.0, {}, {}, {"synced_episodes": 2.5}, ("dataset_splits",))
    report = DemoReport("small", tmp_path / "data", tmp_path / "h", tmp_path / "data" / "mlflow", 1.0, 5.0, [failed])
    text = "\n".join(summary_lines(report, cwd=tmp_path))
    assert not report.ok and "0/1 runs ok" in text
    assert "not measured (curation_evaluation did not run)" in text
    assert "not validated (no Drake stage ran)" in text and "not produced (experiment_report did not run)" in text
    assert "main steps  synced_episodes 2.5s" in text
    assert "closed loop not run (closed_loop_eval did not run)" in text


def test_table_1_cells_read_the_report_table():
    ref, rows = table_1_cells(_table_1())
    assert ref == "BC-VLA" and set(rows) == {
        "Proposed Method",
        "BC-VLA",
        "Retrieval + Retargeting (no training)",
        "Hold (no motion)",
        "Bound: true tool motion + IK (sees truth)",
    }
    assert rows["BC-VLA"][0] == "1.503 ± 0.015" and rows["Proposed Method"][0].startswith("1.200 ± 0.020 (p=")
    assert table_1_cells("") == (None, {})
