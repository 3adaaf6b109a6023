"""Real robot logs through the graph: BridgeData V2 (a real WidowX 250) reaches recorded_validation.

Needs ../shared (the Bridge RLDS sample and the Interbotix URDF); skipped cleanly without it.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from dagster import DagsterInstance, materialize

from pipelines.definitions import resources_for
from pipelines.defs.ingest import synced_conservation, synced_episodes
from pipelines.defs.resources import DatasetResource
from pipelines.defs.validate import recorded_validation
from sim_eval.robots.registry import extra_robots, robot_names

REPO = Path(__file__).resolve().parents[3]
ROBOTS_FILE = REPO / "docs" / "examples" / "robots_widowx.yaml"
BRIDGE = ("bridge_widowx_rlds", "bridge_dataset-train.tfrecord-00000-of-00001")

pytestmark = [pytest.mark.shared, pytest.mark.slow]


def _run(tmp_path: Path, bridge: Path, robots: list[str], extra=()):
    (tmp_path / "recordings" / "tiny").mkdir(parents=True)  # no built-in recordings: the real log alone
    resources = resources_for(tmp_path, "tiny", dataset=DatasetResource(profile="tiny", robots=robots))
    run_config = {"ops": {"synced_episodes": {"config": {"extra_sources": [str(bridge)], "control_rate_hz": 5.0}}}}
    with DagsterInstance.ephemeral() as instance:
        result = materialize(
            [synced_episodes, synced_conservation, recorded_validation, *extra],
            resources=resources,
            instance=instance,
            run_config=run_config,
        )
    assert result.success
    meta = {
        e.asset_key.path[-1]: {k: v.value for k, v in e.materialization.metadata.items()}
        for e in result.get_asset_materialization_events()
    }
    report = json.loads((tmp_path / "prepared" / "tiny" / "recorded_validation.json").read_text())
    return result, meta, report


def test_bridge_sample_is_replayed_in_drake_on_a_robot_registered_from_yaml(tmp_path, shared_data, shared_robots):
    bridge = shared_data(*BRIDGE)
    shared_robots("interbotix_xsarm_descriptions")  # the URDF the robots file names
    with extra_robots(ROBOTS_FILE):
        result, meta, report = _run(tmp_path, bridge, [str(ROBOTS_FILE)])
    assert "widowx_250" not in robot_names()
    assert meta["synced_episodes"]["kept"] == 25 and meta["synced_episodes"]["quarantined"] == 0
    assert all(c.passed for c in result.get_asset_check_evaluations())
    rv = meta["recorded_validation"]
    assert rv["skipped"] == {} and set(rv["per_robot"]) == {"widowx_250"}
    replay = rv["replay"]
    assert replay["drake/widowx_250/replay_ticks"] == 250.0  # 25 episodes x 10 steps
    # Measured: every recorded tool position is reachable; 86 % of the full poses (roll-pitch-yaw
    # read as Drake's RollPitchYaw of the gripper link) are, and within the joint speed limits.
    assert replay["drake/widowx_250/replay_reachable_position"] == 1.0
    assert 0.8 <= replay["drake/widowx_250/replay_reachable_pose"] < 1.0
    assert replay["drake/widowx_250/replay_within_limits"] <= replay["drake/widowx_250/replay_reachable_pose"]
    assert len(report["episodes"]) == 25 and all("replay" in e for e in report["episodes"].values())


def test_an_unregistered_robot_is_ingested_flagged_and_skipped_by_drake(tmp_path, shared_data):
    bridge = shared_data(*BRIDGE)
    assert "widowx_250" not in robot_names()
    from pipelines.defs.prepare import dataset_splits

    result, meta, report = _run(tmp_path, bridge, [], extra=[dataset_splits])
    assert meta["synced_episodes"]["kept"] == 25
    ingest = json.loads((tmp_path / "prepared" / "tiny" / "synced" / "ingest_report.json").read_text())
    assert all(any(f.startswith("unregistered_robot") for f in k["flags"]) for k in ingest["kept"])
    rv = meta["recorded_validation"]
    assert rv["chunks"] == 0 and len(rv["skipped"]) == 25
    assert all(r.startswith("unregistered_robot: robot 'widowx_250'") for r in rv["skipped"].values())
    assert report["skipped"] == rv["skipped"]
    # The learning stages need each robot's descriptor: they leave the unregistered robot out.
    from assets.windows.prepared import PreparedData

    data = PreparedData(tmp_path / "prepared" / "tiny")
    assert len(data.episodes()) == 25 and data.registered_episodes() == []
