"""End to end: built-in MCAP recordings -> quality gate -> LeRobot v3.0 datasets, for real."""

import json
from pathlib import Path

import numpy as np
import pytest

from assets.episodes.ingest import IngestConfig, ingest
from assets.generator.generator import episode_to_mcap, generate_episode
from assets.generator.profiles import DefectRates, Profile

CLEAN = DefectRates(0, 0, 0, 0, 0, 0)


@pytest.fixture(scope="module")
def ingested(tiny_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("ingest")
    rep = ingest([tiny_dataset], out)
    return tiny_dataset, out, rep


def test_every_input_episode_is_kept_or_quarantined_with_the_right_reason(ingested, tiny_labels):
    src, out, rep = ingested
    assert rep.episodes_in == 15 and rep.conserved
    labels = tiny_labels
    quarantined = {Path(q["source"]).stem: q for q in rep.quarantined}
    kept = {k["episode"] for k in rep.kept}
    assert len(kept) + len(quarantined) == 15 and not kept & set(quarantined)
    for eid, lab in labels.items():
        d = set(lab["defects"])
        if "truncated" in d:
            assert quarantined[eid]["reason"] == "truncated_mcap"
            assert eid in quarantined[eid]["detail"]
        elif d & {"nan_state", "clock_jump", "dropped_frames"}:
            assert quarantined[eid]["reason"] in {"nan_state", "clock_jump", "count_mismatch"}, (eid, d)
        else:  # task failures and miscalibration are semantic: the gate keeps them
            assert eid in kept, (eid, d, quarantined.get(eid))
    report = json.loads((out / "ingest_report.json").read_text())
    assert report["episodes_kept"] == len(kept) and report["frames"] == rep.frames


def test_datasets_load_unmodified_in_lerobot(ingested):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    _, out, rep = ingested
    for robot, info in rep.datasets.items():
        ds = LeRobotDataset(f"xembody/{robot}", root=info["path"], video_backend="pyav")
        assert ds.meta.info.codebase_version == "v3.0"
        assert ds.meta.total_episodes == info["episodes"] and len(ds) == info["frames"]
        item = ds[len(ds) // 2]
        assert tuple(item["observation.images.rgb"].shape)[0] == 3
        assert (
            item["action"].shape[0]
            == json.loads((Path(info["path"]) / "meta/info.json").read_text())["features"]["action"]["shape"][0]
        )
        meta = [json.loads(x) for x in (Path(info["path"]) / "meta/xembody_episodes.jsonl").read_text().splitlines()]
        assert all(len(m["source_sha256"]) == 64 and m["embodiment"]["robot"] == robot for m in meta)
        labels = (Path(info["path"]) / "meta/xembody_labels.jsonl").read_text()
        assert "defects" in labels and "defects" not in (Path(info["path"]) / "meta/info.json").read_text()


def test_sidecar_carries_the_recorded_calibration_not_the_nominal_camera(ingested, tiny_labels):
    """A miscalibrated episode's sidecar holds the shifted pose the recording carries (nominal pose
    composed with the labelled offset), keyed by the dataset's camera feature key."""
    from pydrake.math import RigidTransform, RollPitchYaw

    from sim_eval.robots.descriptor import intrinsic_matrix, look_at, pose_from_list
    from sim_eval.robots.registry import get_spec

    _, out, rep = ingested
    seen = {"miscalibrated": 0, "nominal": 0}
    for robot, info in rep.datasets.items():
        features = json.loads((Path(info["path"]) / "meta/info.json").read_text())["features"]
        cam = get_spec(robot).camera
        X_nominal = look_at(cam.eye, cam.target)
        for meta in map(json.loads, (Path(info["path"]) / "meta/xembody_episodes.jsonl").read_text().splitlines()):
            cal = meta["calibration"]["observation.images.rgb"]
            assert "observation.images.rgb" in features and cal["source"] == "recording"
            assert (cal["width"], cal["height"]) == (cam.width, cam.height)
            np.testing.assert_allclose(cal["K"], intrinsic_matrix(cam), atol=1e-5)
            offset = tiny_labels[meta["episode_key"]]["details"].get("calibration_offset")
            X_recorded = pose_from_list(cal["X_BC"])
            if offset is None:
                expected = X_nominal
                seen["nominal"] += 1
            else:
                expected = X_nominal @ RigidTransform(RollPitchYaw(offset["rpy_rad"]), offset["xyz_m"])
                assert np.linalg.norm(X_recorded.translation() - X_nominal.translation()) > 0.02
                seen["miscalibrated"] += 1
            np.testing.assert_allclose(X_recorded.GetAsMatrix4(), expected.GetAsMatrix4(), atol=2e-5)
    assert seen["miscalibrated"] >= 1 and seen["nominal"] >= 1, seen


def test_reingest_is_idempotent_and_skips_work(ingested):
    src, out, rep = ingested
    again = ingest([src], out)
    assert again.skipped and again.fingerprint == rep.fingerprint
    assert again.kept == rep.kept


def test_killed_write_leaves_no_partial_dataset(tiny_dataset, tmp_path, monkeypatch):
    from assets.episodes import lerobot_writer

    calls = {"n": 0}
    real = lerobot_writer._publish

    def dying_publish(tmp, final):
        calls["n"] += 1
        raise KeyboardInterrupt("killed mid-write")

    monkeypatch.setattr(lerobot_writer, "_publish", dying_publish)
    with pytest.raises(KeyboardInterrupt):
        ingest([tiny_dataset / "ur5"], tmp_path)
    assert calls["n"] == 1
    root = tmp_path / "lerobot"
    assert not (root / "ur5").exists() and not list(root.glob(".*"))  # temp folders are cleaned up
    assert not (tmp_path / "ingest_report.json").exists()
    monkeypatch.setattr(lerobot_writer, "_publish", real)
    rep = ingest([tiny_dataset / "ur5"], tmp_path)
    assert (root / "ur5" / "meta" / "info.json").is_file() and rep.conserved


def _write_episode(path: Path, mutate=None, robot="xarm7", family="push"):
    prof = Profile("bad", (robot,), (family,), 1, seed=2, defects=CLEAN)
    ep = generate_episode(robot, family, 0, prof)
    if mutate:
        mutate(ep)
    path.write_bytes(episode_to_mcap(ep, prof))
    return path


def test_bad_inputs_get_named_reasons(tmp_path, monkeypatch):
    d = tmp_path / "in"
    d.mkdir()
    good = _write_episode(d / "good.mcap")
    (d / "empty.mcap").write_bytes(b"")
    (d / "notmcap.mcap").write_bytes(b"this is not an mcap file at all" * 10)
    data = bytearray(good.read_bytes())
    (d / "truncated.mcap").write_bytes(bytes(data[: len(data) // 2]))
    flipped = bytearray(data)
    flipped[len(data) // 3] ^= 0xFF
    (d / "badcrc.mcap").write_bytes(bytes(flipped))

    def const_state(ep):
        ep.q[:] = ep.q[0]
        ep.action[:] = ep.action[0]

    _write_episode(d / "constant.mcap", const_state)
    rep = ingest([d], tmp_path / "out")
    reasons = {Path(q["source"]).name: q["reason"] for q in rep.quarantined}
    assert reasons["empty.mcap"] == "empty_file"
    assert reasons["truncated.mcap"] in {"truncated_mcap", "bad_crc"}
    assert reasons["badcrc.mcap"] in {"bad_crc", "truncated_mcap"}
    assert reasons["notmcap.mcap"] in {"not_mcap", "unknown_format"}
    assert reasons["constant.mcap"] in {"constant_state", "constant_action"}
    assert {k["source"] for k in rep.kept} == {str(good)}
    for q in rep.quarantined:
        assert Path(q["source"]).name in q["detail"]  # every message names its file
    assert rep.conserved


def test_undecodable_frames_are_quarantined_not_crashed_on(tmp_path, monkeypatch):
    d = tmp_path / "in"
    d.mkdir()
    _write_episode(d / "a.mcap")
    _write_episode(d / "b.mcap", family="pull")
    from assets.readers import sources as readers

    real = readers.read_source

    def corrupt(path, mapping=None, **kw):
        res = real(path, mapping, **kw)
        if Path(path).name == "b.mcap":
            for ep in res.episodes:
                ep.images["rgb"].frames[3] = b"\xff\xd8garbage"
        return res

    monkeypatch.setattr(readers, "read_source", corrupt)
    rep = ingest([d], tmp_path / "out")
    assert [q["reason"] for q in rep.quarantined] == ["undecodable_image"]
    assert "b.mcap" in rep.quarantined[0]["detail"] and "frame 3" in rep.quarantined[0]["detail"]
    assert len(rep.kept) == 1 and rep.conserved


@pytest.mark.shared
@pytest.mark.slow
def test_real_bridge_rlds_ingests_to_lerobot_and_lerobot_edits_it(tmp_path, shared_data):
    import subprocess
    import sys

    src = shared_data("bridge_widowx_rlds", "bridge_dataset-train.tfrecord-00000-of-00001")
    rep = ingest([src], tmp_path / "out", IngestConfig(control_rate_hz=5.0))  # Bridge records no rate
    assert rep.episodes_in == 25 and len(rep.kept) == 25 and rep.frames == 250
    # WidowX 250 is not a registry robot: kept and flagged, like every reader's unregistered robots.
    assert rep.to_dict()["flag_counts"]["unregistered_robot"] == 25
    info = rep.datasets["widowx_250"]
    meta = json.loads((Path(info["path"]) / "meta/info.json").read_text())
    assert meta["codebase_version"] == "v3.0" and meta["total_episodes"] == 25 and meta["fps"] == 5
    assert sum(k.startswith("observation.images.") for k in meta["features"]) == 4
    # LeRobot's own editing tool accepts the dataset unmodified.
    exe = Path(sys.executable).parent / "lerobot-edit-dataset"
    out = subprocess.run(
        [
            str(exe),
            "--repo_id",
            "xembody/widowx_250",
            "--root",
            info["path"],
            "--new_repo_id",
            "xembody/widowx_250_edit",
            "--new_root",
            str(tmp_path / "edited"),
            "--operation.type",
            "delete_episodes",
            "--operation.episode_indices",
            "[0, 2]",
        ],
        capture_output=True,
        text=True,
        timeout=300,
        env={**__import__("os").environ, "HF_HUB_OFFLINE": "1"},
    )
    assert out.returncode == 0, out.stderr[-2000:]
    edited = json.loads((tmp_path / "edited/meta/info.json").read_text())
    assert edited["total_episodes"] == 23 and edited["total_frames"] == 230


@pytest.mark.slow
def test_a_real_kill_mid_write_leaves_nothing_visible_and_the_next_run_completes(tiny_dataset, tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "out"
    code = (
        "import sys; from assets.episodes.ingest import ingest; "
        f"ingest([{str(tiny_dataset)!r}], {str(out)!r}, progress=lambda m: print(m, flush=True))"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code],
        cwd=Path(__file__).resolve().parents[3],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        env={**os.environ, "HF_HUB_OFFLINE": "1"},
    )
    try:
        for line in proc.stdout:  # kill it once it has written an episode, i.e. mid-dataset
            if ": wrote episode" in line:
                break
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    root = out / "lerobot"
    assert proc.returncode == -signal.SIGKILL
    assert list(root.glob(".*.tmp-*")), "the kill should have left an unfinished build folder"
    assert not [d for d in root.iterdir() if not d.name.startswith(".")]  # no dataset visible
    assert not (out / "ingest_report.json").exists()
    t0 = time.perf_counter()
    rep = ingest([tiny_dataset], out)
    assert rep.conserved and not rep.skipped and rep.datasets and time.perf_counter() - t0 < 300
    assert not list(root.glob(".*.tmp-*"))  # the interrupted run's leftovers are gone
    for info in rep.datasets.values():
        assert (Path(info["path"]) / "meta" / "info.json").is_file()


def test_two_ingests_into_one_folder_do_not_interleave(tiny_dataset, tmp_path):
    import fcntl

    from assets.episodes.ingest import LOCK_FILE, IngestBusyError

    out = tmp_path / "out"
    out.mkdir()
    with open(out / LOCK_FILE, "a+") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)  # as another process's ingest would hold it
        with pytest.raises(IngestBusyError, match="another ingest"):
            ingest([tiny_dataset / "ur5"], out)
