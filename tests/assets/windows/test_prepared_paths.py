"""PreparedData finds its datasets after the prepared folder moved (an object store's cache elsewhere)."""

import json

from assets.windows.prepared import PreparedData


def _report(root, path):
    (root / "synced").mkdir(parents=True, exist_ok=True)
    (root / "synced" / "ingest_report.json").write_text(json.dumps({"datasets": {"panda": {"path": str(path)}}}))


def test_dataset_dirs_follow_a_moved_prepared_folder(tmp_path):
    here = tmp_path / "here"
    (here / "synced" / "lerobot" / "panda").mkdir(parents=True)
    _report(here, tmp_path / "elsewhere" / "synced" / "lerobot" / "panda")  # written on another machine
    assert PreparedData(here).dataset_dirs() == [here / "synced" / "lerobot" / "panda"]
    # Where the recorded path exists it is used as written; a folder that is in neither place stays as recorded.
    recorded = tmp_path / "elsewhere" / "synced" / "lerobot" / "panda"
    recorded.mkdir(parents=True)
    assert PreparedData(here).dataset_dirs() == [recorded]
    bare = tmp_path / "bare"
    _report(bare, tmp_path / "gone")
    assert PreparedData(bare).dataset_dirs() == [tmp_path / "gone"]


def test_a_union_report_names_its_datasets_relative_to_the_prepared_folder(tmp_path):
    here = tmp_path / "here"
    (here / "synced").mkdir(parents=True)
    datasets = {
        "ur5:ur5": {"robot": "ur5", "path": "/elsewhere/ur5", "rel": "synced/parts/ur5/lerobot/ur5"},
        "inbox/k:ur5": {"robot": "ur5", "path": "/elsewhere/k", "rel": "inbox/k/lerobot/ur5"},
    }
    (here / "synced" / "ingest_report.json").write_text(json.dumps({"datasets": datasets}))
    prepared = PreparedData(here)
    assert prepared.datasets() == [
        ("ur5", here / "synced/parts/ur5/lerobot/ur5"),
        ("ur5", here / "inbox/k/lerobot/ur5"),
    ]  # one robot, two datasets, wherever the folder was written
    assert prepared.dataset_dirs() == [d for _, d in prepared.datasets()]
