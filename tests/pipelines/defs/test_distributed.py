"""A real distributed run: the robot partitions of the recordings job side by side on a dask.distributed cluster
(a scheduler and two worker processes on 127.0.0.1), each step on a worker, with the results of the one-process
run, and no process left afterwards."""

import json
import shutil
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from dagster import DagsterEventType, DagsterInstance, materialize

from pipelines.app.distributed import dask_cluster, group_alive, launch_runs
from pipelines.definitions import RECORDINGS_JOB, resources_for
from pipelines.defs.ingest import raw_recordings, source_conservation, source_episodes, synced_episodes

ROBOTS = ("pepper_arm", "ur5", "xarm7")  # the tiny profile


def _data(tmp_path: Path, name: str, tiny_dataset: Path) -> Path:
    data = tmp_path / name
    shutil.copytree(tiny_dataset, data / "recordings" / "tiny")  # generated once per session: found up to date
    return data


def _run_config(data: Path) -> dict:
    return {
        "resources": {
            "storage": {"config": {"root": str(data)}},
            "dataset": {"config": {"profile": "tiny"}},
            "mlflow": {"config": {"root": str(data / "mlflow")}},
        }
    }


def _part_tables(data: Path, robot: str) -> tuple[dict, list]:
    part = data / "prepared/tiny/synced/parts" / robot
    rep = json.loads((part / "ingest_report.json").read_text())
    tables = [pq.read_table(f).to_pylist() for f in sorted((part / "lerobot" / robot / "data").rglob("*.parquet"))]
    return rep, tables


@pytest.mark.slow
def test_robot_partitions_run_in_parallel_on_a_dask_cluster_with_the_one_process_results(tmp_path, tiny_dataset):
    # The reference: every partition in this process, one after the other, then their union.
    ref = _data(tmp_path, "one_process", tiny_dataset)
    resources = resources_for(ref, "tiny")
    with DagsterInstance.ephemeral() as instance:
        for robot in ROBOTS:
            part = [raw_recordings, source_episodes, source_conservation]
            assert materialize(part, partition_key=robot, resources=resources, instance=instance).success
        assert materialize([synced_episodes], resources=resources, instance=instance).success

    dist = _data(tmp_path, "dask", tiny_dataset)
    home = tmp_path / "dagster_home"
    home.mkdir()
    with dask_cluster(workers=2, log_dir=tmp_path) as cluster:
        pgids = [p.pid for p in cluster.processes]
        runs = launch_runs(RECORDINGS_JOB, ROBOTS, _run_config(dist), home, cluster.env, tmp_path / "runs")
        assert all(r.returncode == 0 for r in runs), [(r.partition, r.log.read_text()[-2000:]) for r in runs]
    assert not any(group_alive(g) for g in pgids)  # the scheduler, the nannies and the workers are gone

    with DagsterInstance.from_config(str(home)) as instance:
        runs_by_partition = {r.tags.get("dagster/partition"): r for r in instance.get_runs()}
        assert set(runs_by_partition) == set(ROBOTS) and all(r.is_success for r in runs_by_partition.values())
        steps, launchers = {}, set()
        for run in runs_by_partition.values():
            for entry in instance.all_logs(run.run_id):
                ev = entry.dagster_event
                if ev is None:
                    continue
                if ev.event_type == DagsterEventType.RUN_START:
                    launchers.add(ev.pid)
                elif ev.event_type in (DagsterEventType.STEP_START, DagsterEventType.STEP_SUCCESS):
                    steps.setdefault((run.run_id, ev.step_key), {})[ev.event_type] = entry
    ingest_steps = [v for (run, key), v in steps.items() if key == "source_episodes"]
    assert len(ingest_steps) == len(ROBOTS) and all(len(v) == 2 for v in ingest_steps)
    # Each step ran on a worker process of the cluster: two workers, two pids, none of them a run's launcher.
    worker_pids = {v[DagsterEventType.STEP_START].dagster_event.pid for v in steps.values()}
    assert len(worker_pids) == 2 and len(launchers) == len(ROBOTS) and not worker_pids & launchers
    # Side by side: some step of one partition started before a step of another partition had finished.
    spans = sorted(
        (v[DagsterEventType.STEP_START].timestamp, v[DagsterEventType.STEP_SUCCESS].timestamp, run)
        for (run, _), v in steps.items()
        if len(v) == 2
    )
    assert any(s2 < e1 and r1 != r2 for i, (s1, e1, r1) in enumerate(spans) for s2, _, r2 in spans[i + 1 :])

    # The results of the one-process run: each partition's report (content fingerprint, kept and quarantined
    # episodes) and its dataset's rows, and the union over them.
    for robot in ROBOTS:
        (a, ta), (b, tb) = _part_tables(dist, robot), _part_tables(ref, robot)
        assert a["fingerprint"] == b["fingerprint"]
        assert [(k["episode"], k["frames"], k["flags"]) for k in a["kept"]] == [
            (k["episode"], k["frames"], k["flags"]) for k in b["kept"]
        ]
        assert [(q["episode"], q["reason"]) for q in a["quarantined"]] == [
            (q["episode"], q["reason"]) for q in b["quarantined"]
        ]
        assert ta == tb
    with DagsterInstance.ephemeral() as instance:
        assert materialize([synced_episodes], resources=resources_for(dist, "tiny"), instance=instance).success
    ua, ub = (json.loads((d / "prepared/tiny/synced/ingest_report.json").read_text()) for d in (dist, ref))
    assert ua["fingerprint"] == ub["fingerprint"] and ua["episodes_kept"] == ub["episodes_kept"] > 0
