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
