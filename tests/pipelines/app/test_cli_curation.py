"""``dataset_dirs``: where ``xembody query``, ``serve-judge`` and the curation benchmarks find datasets."""

from __future__ import annotations

import pytest

from pipelines.app.cli_curation import dataset_dirs


def _dataset(path):
    (path / "meta").mkdir(parents=True)
    (path / "meta" / "info.json").write_text("{}")
    return path


def test_dataset_dirs_finds_a_dataset_itself_and_up_to_four_levels_below(tmp_path):
    one = _dataset(tmp_path / "flat" / "panda")
    assert dataset_dirs(one) == [one]
    assert dataset_dirs(tmp_path / "flat") == [one]
    # a partitioned synced_episodes store: parts/<robot>/lerobot/<robot>, four levels below
    parts = [_dataset(tmp_path / "synced" / "parts" / r / "lerobot" / r) for r in ("ur5", "panda")]
    assert dataset_dirs(tmp_path / "synced") == sorted(parts)
    _dataset(tmp_path / "deep" / "a" / "b" / "c" / "d" / "e")  # five levels below: not searched
    with pytest.raises(FileNotFoundError, match="deep: no LeRobot dataset .* up to four levels below"):
        dataset_dirs(tmp_path / "deep")
    with pytest.raises(FileNotFoundError, match="no such dataset folder"):
        dataset_dirs(tmp_path / "missing")
