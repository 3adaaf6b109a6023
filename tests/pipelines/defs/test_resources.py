"""Resources take their settings from dg.EnvVar where the variables are set, and from run config."""

import importlib

from dagster import EnvVar

from pipelines.defs.resources import DatasetResource, MlflowResource, StorageResource, prepared


def test_default_resources_bind_environment_variables(monkeypatch, tmp_path):
    import pipelines.definitions as D

    monkeypatch.setenv("XEMBODY_DATA", str(tmp_path))
    monkeypatch.setenv("XEMBODY_PROFILE", "tiny")
    monkeypatch.delenv("XEMBODY_MLFLOW", raising=False)
    res = D.default_resources()
    assert res["storage"].root == EnvVar("XEMBODY_DATA")
    assert res["dataset"].profile == EnvVar("XEMBODY_PROFILE")
    assert res["mlflow"].root == str(tmp_path / "mlflow")
    monkeypatch.delenv("XEMBODY_DATA")
    monkeypatch.delenv("XEMBODY_PROFILE")
    res = D.default_resources()
    assert res["storage"].root == "data" and res["dataset"].profile == "small"
    importlib.reload(D)  # module state as the other tests expect it


def test_storage_paths_and_prepared_reader(tmp_path):
    storage, dataset = StorageResource(root=str(tmp_path)), DatasetResource(profile="tiny")
    assert storage.path("a", "b") == tmp_path / "a" / "b"
    data = prepared(storage, dataset)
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
