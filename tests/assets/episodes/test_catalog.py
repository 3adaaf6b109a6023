"""The union of separately ingested parts (assets.episodes.catalog)."""

import json

import pytest

from assets.episodes.catalog import Part, PartMissingError, conservation_problems, union_report


def _part(root, name, robot, kept, quarantined=(), fingerprint="f0", extra_inputs=()):
    folder = root / name
    folder.mkdir(parents=True)
    rep = {
        "inputs": [f"{name}/{e}.mcap" for e in (*kept, *quarantined)] + list(extra_inputs),
        "episodes_in": len(kept) + len(quarantined),
        "kept": [{"source": f"{name}/{e}.mcap", "episode": e, "robot": robot, "frames": 10, "flags": []} for e in kept],
        "quarantined": [{"source": f"{name}/{e}.mcap", "episode": e, "reason": "dropped_frames"} for e in quarantined],
        "notes": [],
        "frames": 10 * len(kept),
        "datasets": {robot: {"episodes": len(kept), "path": f"/another/machine/{name}"}} if kept else {},
        "fingerprint": fingerprint,
    }
    (folder / "ingest_report.json").write_text(json.dumps(rep))
    return Part(name, folder)


def test_the_union_adds_up_the_parts_and_names_each_dataset_relative_to_the_root(tmp_path):
    a = _part(tmp_path, "synced/parts/ur5", "ur5", ["e0", "e1"], ["e2"])
    b = _part(tmp_path, "inbox/k1", "ur5", ["e9"])
    u = union_report([Part("ur5", a.folder), Part("inbox/k1", b.folder, "inbox_recordings")], tmp_path)
    assert (u["episodes_in"], len(u["kept"]), len(u["quarantined"]), u["frames"]) == (4, 3, 1, 30)
    assert u["datasets"] == {
        "inbox/k1:ur5": {
            "episodes": 1,
            "path": "/another/machine/inbox/k1",
            "robot": "ur5",
            "part": "inbox/k1",
            "rel": "inbox/k1/lerobot/ur5",
        },
        "ur5:ur5": {
            "episodes": 2,
            "path": "/another/machine/synced/parts/ur5",
            "robot": "ur5",
            "part": "ur5",
            "rel": "synced/parts/ur5/lerobot/ur5",
        },
    }
    assert {k["part"] for k in u["kept"]} == {"ur5", "inbox/k1"} and u["quarantined"][0]["part"] == "ur5"
    assert u["parts"]["ur5"] == {
        "fingerprint": "f0",
        "episodes_in": 3,
        "kept": 2,
        "quarantined": 1,
        "folder": "synced/parts/ur5",
    }
    assert u["quarantine_reasons"] == {"dropped_frames": 1} and u["episodes_kept"] == 3
    assert conservation_problems(u) == [] and u["duplicates"] == []


def test_the_fingerprint_follows_the_parts_not_their_order(tmp_path):
    a = _part(tmp_path, "a", "ur5", ["e0"])
    b = _part(tmp_path, "b", "xarm7", ["e0"], fingerprint="f1")
    fp = union_report([a, b], tmp_path)["fingerprint"]
    assert union_report([b, a], tmp_path)["fingerprint"] == fp
    rep = json.loads((b.folder / "ingest_report.json").read_text())
    (b.folder / "ingest_report.json").write_text(json.dumps({**rep, "fingerprint": "f2"}))  # b re-ingested
    assert union_report([a, b], tmp_path)["fingerprint"] != fp


def test_one_recording_kept_by_two_parts_breaks_conservation(tmp_path):
    a = _part(tmp_path, "a", "ur5", ["e0"])
    b = _part(tmp_path, "b", "ur5", ["e0"])  # the same episode key of the same robot
    u = union_report([a, b], tmp_path)
    assert u["duplicates"] == ["ur5/e0"]
    assert conservation_problems(u) == ["episode ur5/e0 kept by more than one part (the same recording ingested twice)"]


def test_conservation_names_what_does_not_add_up(tmp_path):
    a = _part(tmp_path, "a", "ur5", ["e0"], extra_inputs=["a/lost.mcap"])
    u = union_report([a], tmp_path)
    assert conservation_problems(u) == ["1 input file(s) with no kept or quarantined episode, e.g. a/lost.mcap"]
    u["episodes_in"] += 1  # on the boundary: one episode more in than out
    assert conservation_problems(u)[0] == "kept 1 + quarantined 0 != 2 input episodes"


def test_a_missing_part_names_its_report_and_the_asset_to_materialize(tmp_path):
    with pytest.raises(
        PartMissingError,
        match=r"ingest_report.json: part 'ur5' is not ingested yet; materialize 'source_episodes' first",
    ):
        union_report([Part("ur5", tmp_path / "synced/parts/ur5")], tmp_path)
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "ingest_report.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"bad.ingest_report.json: not a readable ingest report"):
        union_report([Part("bad", tmp_path / "bad")], tmp_path)


def test_parts_must_lie_under_the_root_and_have_distinct_names(tmp_path):
    a = _part(tmp_path / "elsewhere", "a", "ur5", ["e0"])
    with pytest.raises(ValueError, match="is not under the prepared folder"):
        union_report([a], tmp_path / "root")
    b = _part(tmp_path, "b", "ur5", ["e1"])
    with pytest.raises(ValueError, match="parts named twice: b"):
        union_report([b, b], tmp_path)


def test_a_part_ingested_from_other_files_than_its_folder_holds_is_stale(tmp_path):
    from assets.episodes.catalog import PartStaleError, check_current

    a = _part(tmp_path, "ur5", "ur5", ["e0", "e1"])
    check_current(a, [tmp_path / "elsewhere" / "e1.mcap", "e0.mcap"])  # the same names: current, wherever they are
    with pytest.raises(PartStaleError, match=r"1 new, e.g. e2.mcap\): materialize 'source_episodes' for it again"):
        check_current(a, ["e0.mcap", "e1.mcap", "e2.mcap"])
    with pytest.raises(PartStaleError, match=r"1 gone, e.g. e1.mcap"):
        check_current(a, ["e0.mcap"])
