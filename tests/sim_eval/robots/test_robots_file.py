"""Robots as data: robots YAML files, their errors, and a robot that exists only in a file."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from sim_eval.robots.plant import RobotModelError, load_robot
from sim_eval.robots.registry import (
    BUILTIN_FILE,
    RobotsFileError,
    builtin_robot_names,
    extra_robots,
    get_spec,
    robot_names,
)
from sim_eval.robots.robots_file import read_robots_file
from sim_eval.validation import validate_chunk

UR3 = {
    "name": "my_ur3",
    "display": "UR3 from a user's robots file",
    "urdf": "package://example-robot-data/robots/ur_description/urdf/ur3_robot.urdf",
    "arm_joints": [
        "shoulder_pan_joint",
        "shoulder_lift_joint",
        "elbow_joint",
        "wrist_1_joint",
        "wrist_2_joint",
        "wrist_3_joint",
    ],
    "ee_link": "tool0",
    "ee_offset": [0, 0, 0.1],
    "gripper": {"type": "parallel", "max_opening_m": 0.085},
    "control_rate_hz": 12.5,
    "action_convention": "joint_position",
    "home_q": [0.0, -1.6, 1.6, -1.57, -1.57, 0.0],
}


def write(tmp_path: Path, *robots: dict, name: str = "robots.yaml") -> Path:
    p = tmp_path / name
    p.write_text(yaml.safe_dump({"robots": list(robots)}, sort_keys=False))
    return p


def test_builtin_robots_come_from_the_packaged_file():
    specs = read_robots_file(BUILTIN_FILE, builtin=True)
    assert [s.name for s in specs] == builtin_robot_names() == robot_names()[:7]
    assert builtin_robot_names() == ["panda", "ur5", "xarm7", "kinova", "so101", "z1", "pepper_arm"]
    pepper = get_spec("pepper_arm")
    assert pepper.source == "dh" and pepper.dh_rows[1].offset == pytest.approx(np.pi / 2)
    assert pepper.dh_base.rpy == pytest.approx((-np.pi / 2, 0.0, 0.0))
    assert all(get_spec(n).builtin for n in builtin_robot_names())


def test_a_robot_from_a_file_loads_validates_and_is_listed(tmp_path):
    f = write(tmp_path, UR3)
    assert "my_ur3" not in robot_names()
    with extra_robots(f) as names:
        assert names == ["my_ur3"] and robot_names()[-1] == "my_ur3"
        spec = get_spec("my_ur3")
        assert spec.defined_in == str(f.resolve()) and not spec.builtin
        assert spec.camera.rate_hz == 12.5  # no camera given: the default one at the control rate
        robot = load_robot("my_ur3")
        assert robot.dof == 6 and robot.home == pytest.approx(UR3["home_q"])
        q0 = np.array(UR3["home_q"])
        ok = validate_chunk("my_ur3", np.column_stack([q0 + np.linspace(0, 0.05, 8)[:, None], np.ones(8)]), q0)
        assert ok.executable, ok.summary()
        # 2 rad in one tick at 12.5 Hz is 25 rad/s: far above the UR3's limits
        fast = validate_chunk("my_ur3", np.column_stack([np.tile(q0 + 2.0, (2, 1)), np.ones(2)]), q0)
        assert not fast.executable and fast.counts["joint_velocity"] > 0
    assert "my_ur3" not in robot_names()


def test_loading_the_same_file_twice_is_a_no_op_and_a_taken_name_is_an_error(tmp_path):
    f = write(tmp_path, UR3)
    with extra_robots(f):
        with extra_robots(f) as again:
            assert again == ["my_ur3"] and robot_names().count("my_ur3") == 1
        other = write(tmp_path, {**UR3, "control_rate_hz": 30}, name="other.yaml")
        with pytest.raises(RobotsFileError, match=r"other\.yaml: robot 'my_ur3', key 'name': .*already defined in"):
            with extra_robots(other):
                pass
    with pytest.raises(RobotsFileError, match="robot 'panda', key 'name': a robot of that name is already built in"):
        with extra_robots(write(tmp_path, {**UR3, "name": "panda"}, name="panda.yaml")):
            pass


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"ee_lnk": "tool0"}, r"key 'ee_lnk': unknown key \(did you mean 'ee_link'\?\)"),
        ({"ee_link": "tool9"}, r"key 'ee_link': link 'tool9' is not in .*ur3_robot\.urdf \(did you mean 'tool0'\?\)"),
        (
            {"arm_joints": [*UR3["arm_joints"][:5], "wrist_9_joint"]},
            r"key 'arm_joints': joint 'wrist_9_joint' is not in",
        ),
        ({"urdf": "missing/arm.urdf"}, r"key 'urdf': file .*missing/arm\.urdf does not exist"),
        ({"urdf": "package://nowhere/arm.urdf"}, r"key 'urdf': unknown package 'nowhere'"),
        ({"action_convention": "torque"}, r"key 'action_convention': 'torque' is not one of joint_position, ee_delta"),
        ({"gripper": {"type": "suction", "max_opening_m": 0.1}}, r"key 'gripper.type': 'suction' is not one of"),
        ({"gripper": {"type": "jaw", "max_opening_m": 0.1, "joints": ["elbow_joint"]}}, r"key 'gripper.opened'"),
        ({"home_q": [0, 0, 0]}, r"key 'home_q': expected 6 numbers, got 3"),
        ({"control_rate_hz": 0}, r"key 'control_rate_hz': must be > 0, got 0"),
        ({"control_rate_hz": True}, r"key 'control_rate_hz': expected a number, got True"),
        ({"camera": {"width": 64, "heigth": 48}}, r"key 'camera.heigth': unknown key \(did you mean 'height'\?\)"),
        ({"dh": {"rows": []}}, r"key 'urdf': give exactly one of 'urdf'"),
    ],
)
def test_a_bad_entry_names_the_file_the_robot_and_the_key(tmp_path, change, message):
    f = write(tmp_path, {**UR3, **change})
    with pytest.raises(RobotsFileError, match=message) as err:
        read_robots_file(f)
    assert str(err.value).startswith(f"{f.resolve()}: robot 'my_ur3', ")


def test_missing_key_and_bad_documents(tmp_path):
    no_rate = {k: v for k, v in UR3.items() if k != "control_rate_hz"}
    with pytest.raises(RobotsFileError, match=r"robot 'my_ur3', key 'control_rate_hz': missing"):
        read_robots_file(write(tmp_path, no_rate))
    (tmp_path / "bad.yaml").write_text("robots: [ {name: x\n")
    with pytest.raises(RobotsFileError, match=r"bad\.yaml: not valid YAML"):
        read_robots_file(tmp_path / "bad.yaml")
    (tmp_path / "list.yaml").write_text(yaml.safe_dump([UR3]))
    with pytest.raises(RobotsFileError, match=r"list\.yaml: key '': expected a mapping, got list"):
        read_robots_file(tmp_path / "list.yaml")
    with pytest.raises(RobotsFileError, match=r"nothing\.yaml: robots file does not exist"):
        read_robots_file(tmp_path / "nothing.yaml")


def test_a_urdf_drake_cannot_parse_names_the_file_and_key(tmp_path):
    urdf = tmp_path / "broken.urdf"
    # Valid XML with the joint and link the file names, but a joint whose parent link does not exist.
    urdf.write_text(
        '<robot name="broken"><link name="base"/><link name="tip"/>'
        '<joint name="j1" type="revolute"><parent link="nowhere"/><child link="tip"/>'
        '<axis xyz="0 0 1"/><limit lower="-1" upper="1" velocity="1" effort="1"/></joint></robot>'
    )
    f = write(
        tmp_path,
        {
            "name": "broken_arm",
            "urdf": "broken.urdf",
            "arm_joints": ["j1"],
            "ee_link": "tip",
            "gripper": {"type": "hand", "max_opening_m": 0.05},
            "control_rate_hz": 10,
            "action_convention": "joint_position",
        },
    )
    with extra_robots(f):
        with pytest.raises(RobotModelError, match=r"robots\.yaml: robot 'broken_arm', key 'urdf': Drake cannot parse"):
            load_robot("broken_arm")


def test_a_dh_robot_from_a_file(tmp_path):
    rows = [
        {"name": "j1", "d": 0.1, "a": 0.0, "alpha": "pi/2", "offset": 0, "lower": -2, "upper": 2, "velocity": 2},
        {"name": "j2", "d": 0.0, "a": 0.3, "alpha": 0, "offset": 0, "lower": -2, "upper": 2, "velocity": 2},
    ]
    f = write(
        tmp_path,
        {
            "name": "planar2",
            "dh": {"rows": rows},
            "arm_joints": ["j1", "j2"],
            "ee_link": "tool",
            "gripper": {"type": "hand", "max_opening_m": 0.05},
            "control_rate_hz": 10,
            "action_convention": "joint_position",
        },
    )
    with extra_robots(f):
        robot = load_robot("planar2")
        assert robot.home == pytest.approx([0.0, 0.0])  # zero is inside the limits
        # j1 turns about base z; at q = 0 the 0.3 m link lies along x, 0.1 m up
        assert robot.fk_position(np.zeros(2)) == pytest.approx([0.3, 0.0, 0.1], abs=1e-9)


def _xembody(*args: str, env=None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "pipelines.app.cli", *args], capture_output=True, text=True, timeout=300, env=env
    )


@pytest.mark.slow
def test_cli_lists_checks_and_validates_a_robot_that_exists_only_in_a_file(tmp_path):
    f = write(tmp_path, UR3)
    listed = _xembody("robots", "--robots", str(f))
    assert listed.returncode == 0, listed.stderr
    assert listed.stdout.splitlines()[-1].startswith("my_ur3 ") and str(f) in listed.stdout

    checked = _xembody("robots", "check", str(f), "--out", str(tmp_path / "img"), "--json")
    assert checked.returncode == 0, checked.stderr
    (r,) = json.loads(checked.stdout)
    assert r["robot"] == "my_ur3" and r["dof"] == 6 and 0.6 < r["workspace"]["reach"] < 0.9
    img = (tmp_path / "img" / "my_ur3.png").read_bytes()
    assert img[:8] == b"\x89PNG\r\n\x1a\n"

    q0 = np.array(UR3["home_q"])
    np.savez(tmp_path / "a.npz", actions=np.column_stack([np.tile(q0, (4, 1)), np.ones(4)]), q_start=q0)
    ok = _xembody("validate", "my_ur3", str(tmp_path / "a.npz"), "--robots", str(f))
    assert ok.returncode == 0, ok.stdout + ok.stderr
    unknown = _xembody("validate", "my_ur3", str(tmp_path / "a.npz"))
    assert unknown.returncode == 2 and "unknown robot 'my_ur3'" in unknown.stderr
    via_env = _xembody("robots", "my_ur3", env={**os.environ, "XEMBODY_ROBOTS": str(f)})
    assert via_env.returncode == 0 and via_env.stdout.startswith("my_ur3 "), via_env.stderr
    bad = write(tmp_path, {**UR3, "ee_link": "tool9"}, name="bad.yaml")
    err = _xembody("robots", "--robots", str(bad))
    assert err.returncode == 2 and "key 'ee_link': link 'tool9'" in err.stderr and "Traceback" not in err.stderr


def test_an_unchanged_file_is_not_read_again_but_an_edited_one_is(tmp_path, monkeypatch):
    from sim_eval.robots import registry

    f = write(tmp_path, UR3)
    reads = []
    real = registry._read
    monkeypatch.setattr(registry, "_read", lambda p, builtin=False: reads.append(p) or real(p, builtin))
    with extra_robots(f):
        registry.register_robots_file(f)
        assert len(reads) == 1  # the second registration found it unchanged
        f.write_text(f.read_text().replace("control_rate_hz: 12.5", "control_rate_hz: 12.5\n  notes: edited"))
        with pytest.raises(RobotsFileError, match="already defined in"):  # re-read: now a different robot
            registry.register_robots_file(f)
        assert len(reads) == 2
