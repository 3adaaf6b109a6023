import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from dagster import DagsterInstance, Definitions, materialize

from assets.generator.build import verify_manifest
from pipelines.definitions import MAIN_JOB, defs, resources_for
from pipelines.defs.ingest import raw_recordings, recordings_match_manifest, robot_partitions
from sim_eval.robots.registry import robot_names

REPO = Path(__file__).resolve().parents[2]


def test_definitions_load_and_validate():
    Definitions.validate_loadable(defs)
    repo = defs.get_repository_def()
    keys = {k.to_user_string() for k in repo.asset_graph.get_all_asset_keys()}
    assert "raw_recordings" in keys
    assert set(robot_partitions.get_partition_keys()) == set(robot_names())
    assert defs.resolve_job_def(MAIN_JOB) is not None


def test_raw_recordings_partition_materializes_with_counts(tmp_path):
    resources = resources_for(tmp_path, "tiny")
    with DagsterInstance.ephemeral() as instance:
        result = materialize(
            [raw_recordings, recordings_match_manifest],
            partition_key="pepper_arm",
            resources=resources,
            instance=instance,
        )
        assert result.success
        md = result.asset_materializations_for_node("raw_recordings")[0].metadata
        assert md["episodes"].value == 5
        assert md["by_task"].value == {f: 1 for f in ("pick_place", "relocate", "push", "pull", "tool_use")}
        assert sum(md["by_defect"].value.values()) >= 5
        checks = result.get_asset_check_evaluations()
        assert checks and all(c.passed for c in checks)
        # Re-materializing unchanged inputs does no work.
        again = materialize([raw_recordings], partition_key="pepper_arm", resources=resources, instance=instance)
        assert again.asset_materializations_for_node("raw_recordings")[0].metadata["up_to_date"].value is True
    # What the blocking check computes: a tampered file is reported by name.
    folder = tmp_path / "recordings/tiny/pepper_arm"
    victim = sorted(folder.glob("*.mcap"))[0]
    victim.write_bytes(b"x")
    n, problems = verify_manifest(folder)
    assert n == 5 and problems == [f"{victim.name}: sha256 differs from the manifest"]


def _xembody() -> list[str]:
    exe = shutil.which("xembody", path=str(Path(sys.executable).parent))
    return [exe] if exe else [sys.executable, "-m", "pipelines.app.cli"]


@pytest.mark.slow
def test_cli_generate_tiny(tmp_path):
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    out = subprocess.run(
        _xembody() + ["generate", "--profile", "tiny", "--out", str(tmp_path), "--only", "pepper_arm", "--quiet"],
        capture_output=True,
        text=True,
        env=env,
        cwd=REPO,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert summary["episodes"] == 5 and summary["robots"]["pepper_arm"]["episodes"] == 5
    assert len(list((tmp_path / "tiny/pepper_arm").glob("*.mcap"))) == 5


@pytest.mark.slow
def test_cli_errors_are_clear(tmp_path):
    for args, needle in [
        (["generate", "--profile", "huge"], "unknown profile 'huge'"),
        (["generate", "--only", "robby"], "unknown robot 'robby'"),
        (["generate", "--profile", "tiny", "--only", "panda"], "robot 'panda' is not part of profile 'tiny'"),
    ]:
        out = subprocess.run(
            _xembody() + args + ["--out", str(tmp_path)], capture_output=True, text=True, cwd=REPO, timeout=120
        )
        assert out.returncode == 2
        assert needle in out.stderr and "Traceback" not in out.stderr


@pytest.mark.slow
def test_main_job_on_tiny_profile_end_to_end(tmp_path, capsys):
    from pipelines.defs.closed_loop import closed_loop_eval, closed_loop_references
    from pipelines.defs.curate import CURATION_ASSETS, CURATION_CHECKS
    from pipelines.defs.ingest import source_conservation, source_episodes, synced_conservation, synced_episodes
    from pipelines.defs.policy import (
        ChampionGateResource,
        frame_features,
        kinematic_validation,
        memory_bank,
        memory_bank_no_leakage,
        policies,
        policy_metrics_finite,
    )
    from pipelines.defs.prepare import (
        dataset_splits,
        episode_windows,
        normalization_stats,
        splits_disjoint,
        stats_from_train_only,
        windows_normalize_finite,
    )
    from pipelines.defs.report import experiment_report
    from pipelines.defs.validate import recorded_validation

    resources = resources_for(tmp_path, "tiny", champion=ChampionGateResource(min_executable_rate=0.0))
    methods = ["BC-VLA", "Proposed Method", "Retrieval + Retargeting (no training)", "Few-shot ridge (target data)"]
    policy_config = {
        "seeds": [0, 1],
        "methods": methods,
        "epochs": 2,
        "fine_tune_epochs": 1,
        "gate_label_pairs": 10,
        "rcs_windows_per_robot": 2,
        "decoded_per_robot": 4,
    }
    # tiny's labelled share (2 episodes) is too small to train the success head: curate by the
    # deterministic calibration verdict, evaluate at one frame count.
    run_config = {
        "ops": {
            "policies": {"config": policy_config},
            "semantic_scores": {"config": {"query": "calibration_correct"}},
            "curation_evaluation": {"config": {"frames": [4], "layouts": ["tile"], "baselines": False}},
            "closed_loop_eval": {"config": {"scenes_per_robot": 2, "videos_per_robot": 1}},
        }
    }
    main = [
        synced_episodes,
        dataset_splits,
        *CURATION_ASSETS,
        *CURATION_CHECKS,
        normalization_stats,
        episode_windows,
        synced_conservation,
        splits_disjoint,
        stats_from_train_only,
        windows_normalize_finite,
        recorded_validation,
        frame_features,
        memory_bank,
        memory_bank_no_leakage,
        policies,
        policy_metrics_finite,
        kinematic_validation,
        experiment_report,
        closed_loop_eval,
        closed_loop_references,
    ]
    with DagsterInstance.ephemeral() as instance:
        for robot in ("pepper_arm", "xarm7", "ur5"):
            part = [raw_recordings, source_episodes, source_conservation]
            assert materialize(part, partition_key=robot, resources=resources, instance=instance).success
        first = materialize(main, resources=resources, instance=instance, run_config=run_config)
        assert first.success
        checks = first.get_asset_check_evaluations()
        assert len(checks) == 10 and all(c.passed for c in checks)
        from pipelines.app.demo import _summarize

        capsys.readouterr()
        assert _summarize(first, 1.0, "main")  # what `xembody demo` prints for a run: a few lines
        shown = capsys.readouterr().out.splitlines()
        assert len(shown) <= 12 and "ok, 14 asset(s), 10 check(s) passed" in shown[0]
        assert any("synced_episodes: " in line and "kept=" in line for line in shown)
        md = {
            n: first.asset_materializations_for_node(n)[0].metadata
            for n in ("synced_episodes", "dataset_splits", "normalization_stats", "episode_windows")
        }
        assert md["synced_episodes"]["inputs"].value == 15
        assert list(tmp_path.rglob("observation.images.rgb/chunk-000/file-000.mp4"))  # the streaming video writer
        assert md["synced_episodes"]["kept"].value + md["synced_episodes"]["quarantined"].value == 15
        assert md["episode_windows"]["windows"].value > 0
        rv = first.asset_materializations_for_node("recorded_validation")[0].metadata
        assert 0.0 <= rv["executable_rate"].value <= 1.0 and rv["chunks"].value > 0
        pm = first.asset_materializations_for_node("policies")[0].metadata
        assert pm["runs"].value == 8  # 4 methods x 2 seeds
        assert pm["preset"].value == "demo" and pm["epochs"].value == 2  # the preset, with the run's override
        mb = first.asset_materializations_for_node("memory_bank")[0].metadata
        assert mb["items"].value > 0 and set(mb["robots"].value) == {"xarm7", "ur5"}  # sources only
        ff = first.asset_materializations_for_node("frame_features")[0].metadata
        assert ff["frames"].value > 0 and ff["newly_encoded"].value > 0
        kv = [c for c in checks if c.check_name == "kinematic_validation"][0]
        assert kv.metadata["champion_moved"].value is True
        assert (tmp_path / "reports/tiny/baselines.txt").read_text().count("±") >= 3
        assert (tmp_path / "reports/tiny/ape_per_target_robot.png").stat().st_size > 1000
        from models.experiment.tracking import TrackingConfig, client

        cl = client(TrackingConfig(tmp_path / "mlflow"))
        champ = cl.get_model_version_by_alias("xembody-policy", "champion")
        m = cl.get_run(champ.run_id).data.metrics
        assert "drake/executable_rate" in m and "target/ape" in m and "drake/pepper_arm/executable_rate" in m
        # closed loop: the champion, the expert and hold on 2 unseen pepper_arm scenes, with a GIF each
        cle = json.loads((tmp_path / "prepared/tiny/closed_loop.json").read_text())
        by_method = {m["method"]: m for m in cle["methods"]}
        assert by_method["Scripted expert"]["rates"]["pepper_arm"]["rate"] == 1.0
        assert by_method["Hold (no motion)"]["rates"]["pepper_arm"]["rate"] == 0.0
        assert by_method["Few-shot ridge (target data)"]["rates"]["pepper_arm"]["n"] == 2  # its logged target fit
        champ_cl = [m for m in cle["methods"] if m["policy_run"] == champ.run_id]
        assert len(champ_cl) == 1 and champ_cl[0]["rates"]["pepper_arm"]["n"] == 2
        assert "closed_loop/success_rate/pepper_arm" in m and "closed_loop/ci_high/pepper_arm" in m
        gifs = cl.list_artifacts(champ_cl[0]["run_id"], "rollouts")
        assert len(gifs) == 1 and gifs[0].path.endswith(".gif")
        cur = first.asset_materializations_for_node("curated_episodes")[0].metadata
        assert cur["kept"].value + cur["filtered"].value == md["synced_episodes"]["kept"].value
        mask = json.loads((tmp_path / "prepared/tiny/curated_episodes.json").read_text())
        filtered = {u for u, e in mask["episodes"].items() if e["status"] == "filtered"}
        windows_eps = set(pq.read_table(tmp_path / "prepared/tiny/windows.parquet").column("uid").to_pylist())
        assert not filtered & windows_eps  # what curation filtered never reaches the windows
        again = {"ops": {k: v for k, v in run_config["ops"].items() if k not in ("policies", "closed_loop_eval")}}
        second = materialize(main[:14], resources=resources, instance=instance, run_config=again)
        sc = second.asset_materializations_for_node("semantic_scores")[0].metadata
        assert sc["backend_calls"].value == 0  # unchanged query and data: answers come from the cache
        md2 = {
            n: second.asset_materializations_for_node(n)[0].metadata
            for n in ("dataset_splits", "normalization_stats", "episode_windows")
        }
        assert second.asset_materializations_for_node("synced_episodes")[0].metadata["up_to_date"].value is True
        for n in md2:  # unchanged inputs -> identical outputs
            assert md2[n]["sha"].value == md[n]["sha"].value
    stats = json.loads((tmp_path / "prepared/tiny/normalization_stats.json").read_text())
    splits = json.loads((tmp_path / "prepared/tiny/splits.json").read_text())["episodes"]
    for g in stats["groups"].values():
        assert all(splits[u]["split"] == "train" for u in g["episodes"])


@pytest.mark.slow
def test_cli_validate_reports_violations_and_bad_input(tmp_path):
    import numpy as np

    from sim_eval.robots.plant import load_robot

    robot = load_robot("xarm7")
    ok = np.column_stack([np.tile(robot.home, (8, 1)), np.ones(8)])
    bad = ok.copy()
    bad[5, 1] = robot.limits.upper[1] + 0.3  # joint 2 past its upper limit at step 5
    np.savez(tmp_path / "chunks.npz", actions=np.stack([ok, bad]), q_start=np.stack([robot.home, robot.home]))
    out = subprocess.run(
        _xembody() + ["validate", "xarm7", str(tmp_path / "chunks.npz")],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
    )
    assert out.returncode == 1, out.stderr
    doc = json.loads(out.stdout)
    assert doc["executable_rate"] == 0.5 and doc["results"][0]["executable"]
    kinds = {(v["kind"], v["step"]) for v in doc["results"][1]["violations"]}
    assert ("joint_position", 5) in kinds
    np.save(tmp_path / "wide.npy", np.zeros((4, 3)))
    out = subprocess.run(
        _xembody() + ["validate", "xarm7", str(tmp_path / "wide.npy")],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
    )
    assert out.returncode == 2 and "xarm7" in out.stderr and "8" in out.stderr and "Traceback" not in out.stderr
    out = subprocess.run(
        _xembody() + ["validate", "robby", str(tmp_path / "wide.npy")],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
    )
    assert out.returncode == 2 and "unknown robot 'robby'" in out.stderr
