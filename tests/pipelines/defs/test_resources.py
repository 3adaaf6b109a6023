"""Resources take their settings from dg.EnvVar where the variables are set, and from run config."""

import importlib

from dagster import EnvVar

from pipelines.defs.resources import DatasetResource, MlflowResource, ProjectResource, StorageResource


def test_default_resources_bind_environment_variables(monkeypatch, tmp_path):
    import pipelines.definitions as D

    monkeypatch.setenv("XEMBODY_DATA", str(tmp_path))
    monkeypatch.setenv("XEMBODY_PROFILE", "tiny")
    monkeypatch.delenv("XEMBODY_MLFLOW", raising=False)
    res = D.default_resources()
    # storage and dataset are configured at launch (their own keys in the Launchpad); project nests them.
    assert res["storage"].data["root"] == EnvVar("XEMBODY_DATA")
    assert res["dataset"].data["profile"] == EnvVar("XEMBODY_PROFILE")
    assert res["project"].storage is res["storage"] and res["project"].dataset is res["dataset"]
    assert res["mlflow"].root == str(tmp_path / "mlflow")
    monkeypatch.delenv("XEMBODY_DATA")
    monkeypatch.delenv("XEMBODY_PROFILE")
    res = D.default_resources()
    assert res["storage"].data == {} and res["dataset"].data == {}  # the fields' defaults: data/, small
    importlib.reload(D)  # module state as the other tests expect it


def test_storage_paths_and_prepared_reader(tmp_path):
    storage, dataset = StorageResource(root=str(tmp_path)), DatasetResource(profile="tiny")
    assert storage.path("a", "b") == tmp_path / "a" / "b"
    data = ProjectResource(storage=storage, dataset=dataset).prepared()
    assert data.root == tmp_path / "prepared" / "tiny"
    try:
        data.splits()
    except FileNotFoundError as exc:
        assert "splits.json" in str(exc) and "dataset_splits" in str(exc)
    else:
        raise AssertionError("a missing splits.json must name the asset to materialize")
    sha = data.write_json("x.json", {"b": 1, "a": 2})
    assert (data.root / "x.json").read_text() == '{\n "a": 2,\n "b": 1\n}' and len(sha) == 16
    assert MlflowResource(root=str(tmp_path / "m")).config().root == tmp_path / "m"


def test_project_sees_the_storage_and_dataset_a_run_configures(monkeypatch, tmp_path):
    """A UI user (or the demo) configures ``storage`` and ``dataset`` under their own keys; the ``project``
    resource that the assets take nests exactly those."""
    from dagster import asset, materialize

    from pipelines.definitions import resources_for
    from pipelines.defs.resources import project_resources

    @asset
    def where(project: ProjectResource) -> str:
        return f"{project.prepared().root}|{project.profile().name}"

    monkeypatch.delenv("XEMBODY_DATA", raising=False)
    run_config = {
        "resources": {"storage": {"config": {"root": str(tmp_path)}}, "dataset": {"config": {"profile": "tiny"}}}
    }
    result = materialize([where], resources=project_resources(), run_config=run_config)
    assert result.output_for_node("where") == f"{tmp_path / 'prepared' / 'tiny'}|tiny"
    result = materialize([where], resources=project_resources({"root": str(tmp_path / "d")}, {"profile": "tiny"}))
    assert result.output_for_node("where") == f"{tmp_path / 'd' / 'prepared' / 'tiny'}|tiny"
    # resources_for: an overridden storage or dataset is the one project nests.
    over = resources_for(tmp_path / "x", "small", dataset=DatasetResource(profile="tiny"))
    assert (
        materialize([where], resources=over).output_for_node("where") == f"{tmp_path / 'x' / 'prepared' / 'tiny'}|tiny"
    )


def test_the_dataset_keeps_the_profiles_own_seed_unless_told():
    """small-b is small drawn with seed 1: the resource must not reset it to 0 (it regenerated small)."""
    assert DatasetResource(profile="small-b").register_robots_and_load_profile().seed == 1
    assert DatasetResource(profile="small").register_robots_and_load_profile().seed == 0
    assert DatasetResource(profile="small-b", seed=3).register_robots_and_load_profile().seed == 3
