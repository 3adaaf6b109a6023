"""The inbox sensor, asset and schedule on a real Dagster instance with real recordings: new files are
registered and ingested once, a bad one is quarantined, accepted ones reach synced_episodes, and
the main job retrains once per batch of ``retrain_threshold`` kept episodes."""

import importlib
import json
import shutil
import uuid
from pathlib import Path

import pytest
from dagster import (
    AssetMaterialization,
    DagsterRun,
    DagsterRunStatus,
    DefaultScheduleStatus,
    DefaultSensorStatus,
    build_schedule_context,
    build_sensor_context,
    evaluate_automation_conditions,
    instance_for_test,
    materialize,
)

from assets.episodes.inbox import QUARANTINE_DIR, InboxCursor, accepted_recordings
from pipelines.definitions import INBOX_JOB, MAIN_JOB, defs, resources_for
from pipelines.defs.inbox import ACCEPTED_CHECK, InboxResource, inbox_recordings
from pipelines.defs.ingest import source_episodes, synced_episodes

pytestmark = pytest.mark.slow

GOOD = ["ur5/ur5-relocate-0000.mcap", "xarm7/xarm7-pull-0000.mcap"]  # one clean episode each
BAD = "xarm7/xarm7-push-0000.mcap"  # NaN state: the quality gate quarantines its one episode


@pytest.fixture
def instance(tmp_path):
    (tmp_path / "dagster").mkdir()
    with instance_for_test(temp_dir=str(tmp_path / "dagster")) as inst:
        yield inst


def _resources(tmp_path, **inbox) -> dict:
    return resources_for(
        tmp_path / "data", "tiny", inbox=InboxResource(**{"settle_s": 0, "retrain_threshold": 2, **inbox})
    )


class Tick:
    """One evaluation of the real sensor, invoked directly (the daemon applies the partition
    requests before it validates the run requests; ``evaluate_tick`` would validate first)."""

    def __init__(self, result):
        self.run_requests = list(result.run_requests or [])
        self.skip_message = result.skip_reason.skip_message if result.skip_reason else None
        self.cursor = result.cursor
        self.dynamic_partitions_requests = list(result.dynamic_partitions_requests or [])


def _tick(instance, resources, cursor) -> Tick:
    with build_sensor_context(instance=instance, cursor=cursor, resources=resources, definitions=defs) as ctx:
        return Tick(defs.resolve_sensor_def("inbox_sensor")(ctx))


def test_sensor_ingests_new_recordings_once_quarantines_the_bad_one_and_retrains_per_batch(
    tmp_path, instance, tiny_dataset
):
    res = _resources(tmp_path)
    inbox = tmp_path / "data" / "inbox"
    inbox.mkdir(parents=True)
    for rel in [*GOOD, BAD]:
        shutil.copy(tiny_dataset / rel, inbox)
    # A recording still being copied: only its first half is there at the first tick.
    late = (tiny_dataset / "pepper_arm" / "pepper_arm-pull-0000.mcap").read_bytes()
    (inbox / "pepper_arm-pull-0000.mcap").write_bytes(late[: len(late) // 2])

    first = _tick(instance, res, None)
    assert not first.run_requests and "4 recording(s) settling" in first.skip_message
    (inbox / "pepper_arm-pull-0000.mcap").write_bytes(late)  # the copy completes

    second = _tick(instance, res, first.cursor)
    names = {r.tags["xembody/inbox_name"]: r for r in second.run_requests}
    assert set(names) == {Path(p).name for p in [*GOOD, BAD]}  # not the file that changed
    keys = [r.partition_key for r in second.run_requests]
    assert all(r.job_name == INBOX_JOB and r.run_key == r.partition_key for r in second.run_requests)
    (add,) = second.dynamic_partitions_requests
    assert add.partitions_def_name == "inbox" and sorted(add.partition_keys) == sorted(keys)

    # What the daemon does with the result: register the partitions, run each one.
    instance.add_dynamic_partitions("inbox", keys)
    md = {}
    for r in second.run_requests:
        result = materialize([inbox_recordings], partition_key=r.partition_key, resources=res, instance=instance)
        assert result.success
        md[r.tags["xembody/inbox_name"]] = result.asset_materializations_for_node("inbox_recordings")[0].metadata
        (check,) = result.get_asset_check_evaluations()
        assert check.check_name == ACCEPTED_CHECK and check.passed == (r.tags["xembody/inbox_name"] != Path(BAD).name)
    for rel in GOOD:
        m = md[Path(rel).name]
        assert (m["status"].value, m["kept"].value, m["quarantined"].value) == ("accepted", 1, 0)
        assert (inbox / Path(rel).name).is_file()  # accepted recordings stay where they are
    bad = md[Path(BAD).name]
    assert (bad["status"].value, bad["kept"].value, bad["quarantine_reasons"].value) == (
        "quarantined",
        0,
        {"nan_state": 1},
    )
    bad_key = names[Path(BAD).name].partition_key
    assert Path(bad["source"].value) == inbox / QUARANTINE_DIR / bad_key / Path(BAD).name
    assert (inbox / QUARANTINE_DIR / bad_key / "report.json").is_file() and not (inbox / Path(BAD).name).exists()

    # Next tick: the late file settles and is requested; the two kept episodes reach the
    # threshold (2): one retraining of the main job.
    third = _tick(instance, res, second.cursor)
    by_job = {}
    for r in third.run_requests:
        by_job.setdefault(r.job_name, []).append(r)
    assert [r.tags["xembody/inbox_name"] for r in by_job[INBOX_JOB]] == ["pepper_arm-pull-0000.mcap"]
    (retrain,) = by_job[MAIN_JOB]
    assert retrain.tags == {"xembody/trigger": "inbox", "xembody/preset": "demo", "xembody/inbox_episodes": "2"}
    assert retrain.run_config == {"resources": {"training": {"config": {"preset": "demo"}}}}  # the preset by name
    assert retrain.run_key.startswith("inbox-retrain-1-")
    cur = InboxCursor.from_json(third.cursor)
    assert cur.pending_episodes == 0 and cur.retrains == 1 and len(cur.requested) == 4

    # A restarted sensor (same cursor): nothing is requested again, no second retraining.
    fourth = _tick(instance, res, third.cursor)
    assert not fourth.run_requests and "0/2 episodes" in fourth.skip_message
    # A file with a requested key's name but other content is a new partition.
    shutil.copy(tiny_dataset / "ur5" / "ur5-pull-0000.mcap", inbox / Path(GOOD[0]).name)
    fifth = _tick(instance, res, _tick(instance, res, fourth.cursor).cursor)
    (new,) = fifth.run_requests
    assert new.partition_key.startswith("ur5-relocate-0000-") and new.partition_key not in keys
    instance.add_dynamic_partitions("inbox", [new.partition_key])
    assert materialize([inbox_recordings], partition_key=new.partition_key, resources=res, instance=instance).success
    # The path holds the new content only: training reads it once, under its new key.
    current = accepted_recordings(tmp_path / "data/prepared/tiny/inbox")
    assert [a.key for a in current] == sorted([new.partition_key, names["xarm7-pull-0000.mcap"].partition_key])

    # Accepted inbox recordings reach training: synced_episodes joins their ingested partitions as they are,
    # beside each robot's ingested recordings, and ingests nothing again.
    for robot in ("pepper_arm", "ur5", "xarm7"):
        shutil.copytree(tiny_dataset / robot, tmp_path / "data" / "recordings" / "tiny" / robot)
    union = materialize([synced_episodes], resources=res, instance=instance, raise_on_error=False)
    assert not union.success  # the robots' recordings are not ingested yet: the union says which part is missing
    for robot in ("pepper_arm", "ur5", "xarm7"):
        assert materialize([source_episodes], partition_key=robot, resources=res, instance=instance).success
    entries = {
        p: (p / "ingest_report.json").stat().st_mtime_ns for p in (tmp_path / "data/prepared/tiny/inbox").iterdir()
    }
    result = materialize([synced_episodes], resources=res, instance=instance)
    sm = result.asset_materializations_for_node("synced_episodes")[0].metadata
    assert sm["inbox_recordings"].value == 2 and sm["inputs"].value == 15 + 2 and sm["parts"].value == 3 + 2
    report = json.loads((tmp_path / "data/prepared/tiny/synced/ingest_report.json").read_text())
    for robot in ("ur5", "xarm7"):  # each robot's recordings and its one accepted inbox recording
        assert sm["kept_by_robot"].value[robot] == report["parts"][robot]["kept"] + 1
    assert {str(inbox / Path(p).name) for p in GOOD} <= set(report["inputs"])
    assert not any(QUARANTINE_DIR in s for s in report["inputs"])  # the quarantined one never
    assert {p: (p / "ingest_report.json").stat().st_mtime_ns for p in entries} == entries  # not ingested again
    ur5 = sorted(d["part"].split("/")[0] for d in report["datasets"].values() if d["robot"] == "ur5")
    assert ur5 == ["inbox", "ur5"]  # a robot with two datasets: its recordings and an inbox recording


def test_sensor_without_an_inbox_folder_says_where_it_looks(tmp_path, instance):
    tick = _tick(instance, _resources(tmp_path, folder=str(tmp_path / "nowhere")), None)
    assert not tick.run_requests and f"folder {tmp_path / 'nowhere'} does not exist" in tick.skip_message
    assert InboxCursor.from_json(tick.cursor) == InboxCursor()


def test_a_recording_that_changed_since_the_sensor_saw_it_fails_its_run_clearly(tmp_path, instance, tiny_dataset):
    res = _resources(tmp_path)
    inbox = tmp_path / "data" / "inbox"
    inbox.mkdir(parents=True)
    f = Path(shutil.copy(tiny_dataset / GOOD[0], inbox))
    (req,) = _tick(instance, res, _tick(instance, res, None).cursor).run_requests
    instance.add_dynamic_partitions("inbox", [req.partition_key])
    f.write_bytes(b"replaced before its run started")
    result = materialize(
        [inbox_recordings], partition_key=req.partition_key, resources=res, instance=instance, raise_on_error=False
    )
    assert not result.success
    (failure,) = [e for e in result.all_events if e.event_type_value == "STEP_FAILURE"]
    error = failure.event_specific_data.error.cause  # the user error under Dagster's step error
    assert error.cls_name == "RecordingNotFoundError"
    assert f"no recording has partition key '{req.partition_key}'" in error.message


def test_rebuild_schedule_skips_until_a_recording_arrives_after_the_last_main_run(tmp_path, instance, tiny_dataset):
    sched = defs.resolve_schedule_def("weekly_rebuild")
    assert sched.cron_schedule == "0 3 * * 1" and sched.default_status == DefaultScheduleStatus.RUNNING

    def tick():
        return sched.evaluate_tick(build_schedule_context(instance=instance))

    assert tick().skip_message == "no recordings have been materialized yet"
    res = _resources(tmp_path)
    inbox = tmp_path / "data" / "inbox"
    inbox.mkdir(parents=True)
    shutil.copy(tiny_dataset / GOOD[0], inbox)
    (req,) = _tick(instance, res, _tick(instance, res, None).cursor).run_requests
    instance.add_dynamic_partitions("inbox", [req.partition_key])
    assert materialize([inbox_recordings], partition_key=req.partition_key, resources=res, instance=instance).success
    (run,) = tick().run_requests
    assert run.tags["xembody/trigger"] == "schedule" and run.tags["xembody/preset"] == "full"
    instance.add_run(DagsterRun(job_name=MAIN_JOB, run_id=str(uuid.uuid4()), status=DagsterRunStatus.SUCCESS))
    assert tick().skip_message == "no recording arrived since the last rebuild"


def test_jobs_and_environment_settings(monkeypatch, tmp_path):
    import pipelines.definitions as D

    main = defs.resolve_job_def(MAIN_JOB)
    assert "inbox_recordings" not in {n.name for n in main.graph.nodes}
    assert main.tags["xembody/stage"] == "main"
    assert {n.name for n in defs.resolve_job_def(INBOX_JOB).graph.nodes} == {"inbox_recordings"}
    sensor = defs.resolve_sensor_def("inbox_sensor")
    assert sensor.default_status == DefaultSensorStatus.RUNNING and sensor.minimum_interval_seconds == 30
    try:
        monkeypatch.setenv("XEMBODY_REBUILD_CRON", "*/15 * * * *")
        monkeypatch.setenv("XEMBODY_REBUILD_SCHEDULE", "stopped")
        monkeypatch.setenv("XEMBODY_INBOX_INTERVAL_S", "2")
        monkeypatch.setenv("XEMBODY_INBOX", str(tmp_path / "in"))
        monkeypatch.setenv("XEMBODY_RETRAIN_THRESHOLD", "7")
        importlib.reload(D)
        s = D.defs.resolve_schedule_def("weekly_rebuild")
        assert s.cron_schedule == "*/15 * * * *" and s.default_status == DefaultScheduleStatus.STOPPED
        assert D.defs.resolve_sensor_def("inbox_sensor").minimum_interval_seconds == 2
        inbox = D.default_resources()["inbox"]
        assert inbox.folder.env_var_name == "XEMBODY_INBOX" and inbox.retrain_threshold.env_var_name == (
            "XEMBODY_RETRAIN_THRESHOLD"
        )
        monkeypatch.setenv("XEMBODY_INBOX_SENSOR", "paused")
        with pytest.raises(ValueError, match="XEMBODY_INBOX_SENSOR must be 'running' or 'stopped', got 'paused'"):
            importlib.reload(D)
        monkeypatch.setenv("XEMBODY_INBOX_SENSOR", "running")
        monkeypatch.setenv("XEMBODY_INBOX_INTERVAL_S", "0.5")
        with pytest.raises(ValueError, match="XEMBODY_INBOX_INTERVAL_S must be a whole number of seconds"):
            importlib.reload(D)
    finally:
        monkeypatch.undo()
        importlib.reload(D)  # module state as the other tests expect it


def test_inbox_recordings_do_not_trigger_synced_episodes_through_automation(instance):
    """Retraining on inbox data follows the sensor's threshold; new recordings partitions still
    trigger the eager graph as before: their ingestion, then the union."""
    start = evaluate_automation_conditions(defs=defs, instance=instance)  # nothing there yet
    robots = ("pepper_arm", "xarm7", "ur5", "panda", "kinova", "so101", "z1")
    for robot in robots:
        instance.report_runless_asset_event(AssetMaterialization("raw_recordings", partition=robot))
    first = evaluate_automation_conditions(defs=defs, instance=instance, cursor=start.cursor)
    assert _requested(first) == {"source_episodes"}
    for robot in robots:
        instance.report_runless_asset_event(AssetMaterialization("source_episodes", partition=robot))
    ingested = evaluate_automation_conditions(defs=defs, instance=instance, cursor=first.cursor)
    assert "synced_episodes" in _requested(ingested)
    instance.add_dynamic_partitions("inbox", ["a-0123456789abcdef"])
    instance.report_runless_asset_event(AssetMaterialization("inbox_recordings", partition="a-0123456789abcdef"))
    after_inbox = evaluate_automation_conditions(defs=defs, instance=instance, cursor=ingested.cursor)
    assert after_inbox.total_requested == 0
    instance.report_runless_asset_event(AssetMaterialization("raw_recordings", partition="ur5"))
    after_raw = evaluate_automation_conditions(defs=defs, instance=instance, cursor=after_inbox.cursor)
    assert [r.true_subset.size for r in after_raw.results if r.key.to_user_string() == "source_episodes"] == [1]
    instance.report_runless_asset_event(AssetMaterialization("source_episodes", partition="ur5"))
    after_part = evaluate_automation_conditions(defs=defs, instance=instance, cursor=after_raw.cursor)
    assert "synced_episodes" in _requested(after_part)


def _requested(result) -> set[str]:
    return {r.key.to_user_string() for r in result.results if r.true_subset.size}
