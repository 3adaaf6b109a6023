"""Scale-out for real: storage behind a URI (a real S3-compatible server on 127.0.0.1), and the example
Kubernetes / Celery configuration of docs/scale-out.md validated by Dagster against the real jobs."""

from __future__ import annotations

import hashlib
import shutil
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
import yaml

from pipelines.app.ui import free_port, group_alive, stop_groups
from pipelines.defs.resources import MlflowResource, StorageResource

REPO = Path(__file__).resolve().parents[3]
EXAMPLES = REPO / "docs" / "examples"
BUCKET = "xembody-test"


def _tree(folder: Path) -> dict[str, str]:
    """{relative path: sha256} of every file under ``folder``."""
    return {
        p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def test_a_local_root_is_unchanged_and_has_no_cache(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    storage = StorageResource(root=str(tmp_path / "data"))
    assert storage.path("recordings", "tiny") == tmp_path / "data" / "recordings" / "tiny"
    assert storage.pull("recordings", "tiny") == tmp_path / "data" / "recordings" / "tiny"
    with storage.synced("prepared", "tiny") as out:
        assert out == tmp_path / "data" / "prepared" / "tiny"
    assert storage.push("prepared", "tiny").uploaded == 0
    assert storage.uri("a") == str(tmp_path / "data" / "a")
    assert not (tmp_path / ".xembody").exists() and not (tmp_path / "data").exists()  # nothing written
    remote = StorageResource(root="s3://bucket/prefix")
    assert remote.path("prepared") == tmp_path / ".xembody" / "cache" / "s3" / "bucket" / "prefix" / "prepared"
    assert remote.uri("prepared", "tiny") == "s3://bucket/prefix/prepared/tiny"
    with pytest.raises(ValueError, match="mlflow.root 's3://b/mlflow' is a URI"):
        MlflowResource(root="s3://b/mlflow").config()


# -- a real S3-compatible server: moto's, as its own process on a free loopback port ----------------------
def _stop(proc: subprocess.Popen) -> None:
    """End the server's whole process group, then check that no process of it is left."""
    stop_groups([proc], timeout_s=30)
    assert not group_alive(proc.pid), f"process group {proc.pid} outlived its server"


@pytest.fixture(scope="module")
def s3_options(tmp_path_factory):
    """storage_options of a bucket on a real S3-compatible server (moto) on 127.0.0.1."""
    port = free_port()
    log = tmp_path_factory.mktemp("s3") / "moto.log"
    server = str(Path(sys.executable).with_name("moto_server"))
    with open(log, "w") as out:
        proc = subprocess.Popen(
            [server, "-H", "127.0.0.1", "-p", str(port)], stdout=out, stderr=subprocess.STDOUT, start_new_session=True
        )
    try:
        deadline = time.monotonic() + 90
        while True:
            try:
                urllib.request.urlopen(f"http://127.0.0.1:{port}/moto-api/", timeout=2).close()
                break
            except OSError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(f"moto_server did not start: {log.read_text()[-2000:]}") from None
                time.sleep(0.1)
        opts = {"key": "testing", "secret": "testing", "endpoint_url": f"http://127.0.0.1:{port}"}
        import s3fs

        s3fs.S3FileSystem(**opts).mkdir(BUCKET)
        yield opts
    finally:
        _stop(proc)


@pytest.mark.slow
def test_recordings_through_s3_then_ingested_and_the_datasets_pushed_back(
    s3_options, tiny_dataset, tmp_path, monkeypatch
):
    from assets.episodes.ingest import IngestConfig, fingerprint_inputs, ingest

    def machine(name: str) -> StorageResource:
        return StorageResource(root=f"s3://{BUCKET}/xembody", cache=str(tmp_path / name), storage_options=s3_options)

    # Machine A (where the recordings were made) pushes them.
    a = machine("a")
    shutil.copytree(tiny_dataset, a.path("recordings", "tiny"))
    t0 = time.perf_counter()
    pushed = a.push("recordings", "tiny")
    push_s = time.perf_counter() - t0
    want = _tree(a.path("recordings", "tiny"))
    assert pushed.uploaded == len(want) > 10
    # The bytes are on the server, read back with a client of its own.
    import s3fs

    fs = s3fs.S3FileSystem(**s3_options)
    some = sorted(want)[:3]
    for rel in some:
        assert hashlib.sha256(fs.cat_file(f"{BUCKET}/xembody/recordings/tiny/{rel}")).hexdigest() == want[rel]
    assert fs.exists(f"{BUCKET}/xembody/.xembody/manifests/recordings/tiny.json")

    # Machine B (an ingestion worker) pulls them, byte for byte, and ingests what it pulled.
    b = machine("b")
    t0 = time.perf_counter()
    src = b.pull("recordings", "tiny")
    pull_s = time.perf_counter() - t0
    assert src == tmp_path / "b" / "recordings" / "tiny" and _tree(src) == want
    assert b.store().pull_result("recordings", "tiny").fetched == 0
    cfg = IngestConfig()
    assert fingerprint_inputs([src], cfg) == fingerprint_inputs([tiny_dataset], cfg)  # same content, same version
    with b.synced("prepared", "tiny", "synced", pull=False) as out:
        rep = ingest([src], out, cfg)
    n_files = sum(1 for p in tiny_dataset.rglob("*.mcap"))
    assert rep.episodes_in == n_files and len(rep.kept) + len(rep.quarantined) == n_files and rep.kept

    # Machine C (a later stage) pulls the LeRobot datasets that B pushed, configured by the environment
    # alone (as the pods of docs/examples/dagster_k8s_instance.yaml are): no storage_options.
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", s3_options["key"])
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", s3_options["secret"])
    monkeypatch.setenv("AWS_ENDPOINT_URL", s3_options["endpoint_url"])
    c = StorageResource(root=f"s3://{BUCKET}/xembody", cache=str(tmp_path / "c"))
    assert _tree(c.pull("prepared", "tiny", "synced")) == _tree(b.path("prepared", "tiny", "synced"))
    print(f"\ns3 round trip of {len(want)} files: push {push_s:.2f} s, pull {pull_s:.2f} s")


@pytest.mark.slow
def test_the_graph_runs_on_an_object_store_root_one_machine_per_stage(s3_options, tmp_path):
    """Each stage on its own empty cache: what it reads comes from the S3 server, what it writes goes back."""
    import json

    import s3fs
    from dagster import DagsterInstance, materialize

    from pipelines.definitions import resources_for
    from pipelines.defs.ingest import raw_recordings, source_episodes, synced_conservation, synced_episodes
    from pipelines.defs.prepare import dataset_splits, splits_disjoint
    from pipelines.defs.validate import recorded_validation

    root = f"s3://{BUCKET}/graph"

    def machine(name: str) -> dict:
        storage = StorageResource(root=root, cache=str(tmp_path / name), storage_options=s3_options)
        return resources_for(root, "tiny", storage=storage, mlflow=MlflowResource(root=str(tmp_path / "mlflow")))

    with DagsterInstance.ephemeral() as instance:
        for robot in ("pepper_arm", "xarm7"):
            run = materialize(  # one machine per robot: its recordings generated and ingested there
                [raw_recordings, source_episodes],
                partition_key=robot,
                resources=machine(f"gen-{robot}"),
                instance=instance,
            )
            assert run.success
        prep = materialize(
            [synced_episodes, synced_conservation, dataset_splits, splits_disjoint],
            resources=machine("prepare"),
            instance=instance,
        )
        assert prep.success and all(c.passed for c in prep.get_asset_check_evaluations())
        shutil.rmtree(tmp_path / "prepare")  # the preparing machine is gone: only the store has its outputs
        val = materialize([recorded_validation], resources=machine("validate"), instance=instance)
        assert val.success
    fs = s3fs.S3FileSystem(**s3_options)
    base = f"{BUCKET}/graph"
    for robot in ("pepper_arm", "xarm7"):  # each generator pushed its own partition
        assert any(p.endswith(".mcap") for p in fs.find(f"{base}/recordings/tiny/{robot}"))
    report = json.loads(fs.cat_file(f"{base}/prepared/tiny/synced/ingest_report.json"))
    assert {d["robot"] for d in report["datasets"].values()} == {"pepper_arm", "xarm7"} and report["kept"]
    splits = json.loads(fs.cat_file(f"{base}/prepared/tiny/splits.json"))
    validation = json.loads(fs.cat_file(f"{base}/prepared/tiny/recorded_validation.json"))
    # The validating machine started empty: it read the datasets the preparing machine pushed.
    assert set(validation["episodes"]) == {k["robot"] + "/" + k["episode"] for k in report["kept"]}
    assert (tmp_path / "validate" / "prepared" / "tiny" / "synced" / "parts" / "xarm7" / "lerobot" / "xarm7").is_dir()
    assert len(splits["episodes"]) == len(report["kept"])


# -- executors: the example configuration, validated by Dagster against the real jobs ------------------
def _job(job_name: str, executor):
    """The code location's job ``job_name`` with ``executor``: the same assets, checks and resources."""
    import dagster as dg

    import pipelines.definitions as D

    job = {j.name: j for j in D.defs.jobs}[job_name]
    defs = dg.Definitions(
        assets=list(D.defs.assets),
        asset_checks=list(D.defs.asset_checks),
        jobs=[job],
        resources=dict(D.defs.resources),
        executor=executor,
    )
    return defs.resolve_job_def(job_name)


def _example(name: str) -> dict:
    return yaml.safe_load((EXAMPLES / name).read_text())


@pytest.mark.parametrize("kind", ["k8s", "celery"])
def test_example_run_config_validates_for_the_real_jobs(kind, monkeypatch):
    import dagster as dg
    from dagster._core.errors import DagsterInvalidConfigError

    from pipelines.defs.resources import executor_def

    monkeypatch.setenv("XEMBODY_CELERY_BROKER", "pyamqp://guest@127.0.0.1:5672//")
    monkeypatch.setenv("XEMBODY_CELERY_BACKEND", "rpc://")
    run_config = _example(f"dagster_{kind}.yaml")
    for job_name in ("xembody_recordings", "xembody_main"):
        job = _job(job_name, executor_def(kind))
        assert job.executor_def.name == kind
        resolved = dg.validate_run_config(job, run_config)
        assert resolved["resources"]["storage"]["config"]["root"] == "s3://xembody-data/xembody"
        without = {k: v for k, v in run_config.items() if k != "execution"}
        dg.validate_run_config(job, without)  # a backfill's runs: the executor's defaults
    assert _job("xembody_recordings", executor_def(kind)).partitions_def.get_partition_keys()[:2] == [
        "panda",
        "ur5",
    ]
    # The validation is real: a misspelt executor field fails it.
    bad = {**run_config, "execution": {"config": {**run_config["execution"]["config"], "max_concurent": 2}}}
    with pytest.raises(DagsterInvalidConfigError, match="max_concurent"):
        dg.validate_run_config(_job("xembody_recordings", executor_def(kind)), bad)


@pytest.mark.parametrize("kind", ["k8s", "celery"])
def test_example_instance_config_validates(kind, tmp_path, monkeypatch):
    from dagster._config import validate_config
    from dagster._core.instance.config import dagster_instance_config

    doc = _example(f"dagster_{kind}_instance.yaml")
    shutil.copy(EXAMPLES / f"dagster_{kind}_instance.yaml", tmp_path / "dagster.yaml")
    monkeypatch.setenv("DAGSTER_PG_PASSWORD", "secret")
    config, _ = dagster_instance_config(str(tmp_path))  # the instance schema (run queue, postgres storage)
    assert config["run_queue"]["max_concurrent_runs"] == 7
    assert config["storage"]["postgres"]["postgres_db"]["db_name"] == "dagster"
    if kind == "k8s":
        from dagster_k8s import K8sRunLauncher

        launcher = doc["run_launcher"]
        assert (launcher["module"], launcher["class"]) == ("dagster_k8s", "K8sRunLauncher")
        result = validate_config(K8sRunLauncher.config_type(), launcher["config"])
        assert result.success, result.errors
    else:  # the worker reads the executor block of the run config file the same way
        from dagster_celery.cli import get_validated_config

        monkeypatch.setenv("XEMBODY_CELERY_BROKER", "pyamqp://guest@127.0.0.1:5672//")
        monkeypatch.setenv("XEMBODY_CELERY_BACKEND", "rpc://")
        worker = get_validated_config(str(EXAMPLES / "dagster_celery.yaml"))
        assert worker["broker"] == "pyamqp://guest@127.0.0.1:5672//" and worker["config_source"]["task_acks_late"]


def test_executor_def_names_each_kind():
    import dagster as dg

    from pipelines.defs.resources import executor_def

    assert executor_def("") is None  # Dagster's default (multiprocess; in-process for execute_in_process)
    assert executor_def("multiprocess") is dg.multiprocess_executor
    with pytest.raises(ValueError, match="XEMBODY_EXECUTOR 'slurm'"):
        executor_def("slurm")


def test_the_dask_executor_names_each_task_by_its_run_and_takes_a_scheduler_address():
    import dagster as dg

    from pipelines.defs.dask_executor import run_scoped_dask_executor, task_key
    from pipelines.defs.resources import executor_def

    # Two runs of one job on one cluster: distinct dask keys (one key would be one task, run once).
    assert task_key("xembody_recordings", "run-a", "source_episodes") != task_key(
        "xembody_recordings", "run-b", "source_episodes"
    )
    assert executor_def("dask") is run_scoped_dask_executor
    job = _job("xembody_recordings", executor_def("dask", "tcp://127.0.0.1:8786"))
    assert job.executor_def.name == "dask"
    dg.validate_run_config(job, {})  # the address is configured: a run needs no execution block
    local = {"execution": {"config": {"cluster": {"local": {"n_workers": 2}}}}}
    dg.validate_run_config(_job("xembody_recordings", executor_def("dask")), local)
