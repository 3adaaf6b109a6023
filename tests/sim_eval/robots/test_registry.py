import json
import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from sim_eval.robots.descriptor import VECTOR_DIM, EmbodimentDescriptor, descriptor_for
from sim_eval.robots.dh import dh_forward
from sim_eval.robots.plant import UNBOUNDED_JOINT_LIMIT, load_robot
from sim_eval.robots.registry import (
    UnknownRobotError,
    get_spec,
    robot_names,
)

ALL = robot_names()
PEPPER_DH = get_spec("pepper_arm").dh_rows
PEPPER_BASE_TO_FRAME0 = get_spec("pepper_arm").dh_base


def test_registry_has_diverse_robots():
    specs = [get_spec(n) for n in ALL]
    assert len(specs) >= 6
    assert {s.dof for s in specs} >= {5, 6, 7}
    assert len({s.control_rate_hz for s in specs}) >= 5
    assert {s.gripper.type for s in specs} == {"parallel", "jaw", "hand"}
    assert {s.action_convention for s in specs} == {"joint_position", "ee_delta"}
    assert all(10.0 <= s.control_rate_hz <= 30.0 for s in specs)
    assert any(s.source == "dh" for s in specs)


def test_unknown_robot_is_named():
    with pytest.raises(UnknownRobotError, match="unknown robot 'robby'.*panda"):
        get_spec("robby")


def _urdf_limits(spec):
    root = ET.parse(spec.urdf).getroot()
    out = {}
    for j in root.findall("joint"):
        if j.get("name") in spec.arm_joints:
            lim = j.find("limit")
            lo, hi = float(lim.get("lower", "nan")), float(lim.get("upper", "nan"))
            if j.get("type") == "continuous":
                lo, hi = -UNBOUNDED_JOINT_LIMIT, UNBOUNDED_JOINT_LIMIT
            out[j.get("name")] = (lo, hi, float(lim.get("velocity")))
    return out


@pytest.mark.parametrize("name", [n for n in ALL if get_spec(n).source == "urdf"])
def test_descriptor_matches_urdf_limits(name):
    spec, d = get_spec(name), descriptor_for(name)
    urdf = _urdf_limits(spec)
    assert d.joint_names == list(spec.arm_joints)
    for j, lo, hi, v in zip(d.joint_names, d.joint_lower, d.joint_upper, d.joint_velocity):
        ulo, uhi, uv = urdf[j]
        assert lo == pytest.approx(ulo, abs=1e-5), j
        assert hi == pytest.approx(uhi, abs=1e-5), j
        assert v == pytest.approx(uv, abs=1e-5), j


def test_dh_arm_limits_and_fk_match_the_table():
    robot, d = load_robot("pepper_arm"), descriptor_for("pepper_arm")
    assert d.joint_lower == pytest.approx([r.lower for r in PEPPER_DH])
    assert d.joint_upper == pytest.approx([r.upper for r in PEPPER_DH])
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.uniform(robot.limits.lower, robot.limits.upper)
        closed_form = dh_forward(list(PEPPER_DH), q, PEPPER_BASE_TO_FRAME0).translation()
        np.testing.assert_allclose(robot.fk_position(q), closed_form, atol=1e-5)  # URDF origins carry 6 decimals
    # Straight arm: the tool sits upper arm + forearm = 0.4007 m from the shoulder.
    shoulder = np.asarray(PEPPER_BASE_TO_FRAME0.xyz)
    q0 = np.array([0.0, 0.0, 0.0, 0.0087, 0.0])
    assert np.linalg.norm(robot.fk_position(q0) - shoulder) == pytest.approx(0.1812 + 0.2195, abs=2e-3)


@pytest.mark.parametrize("name", ALL)
def test_fk_ik_round_trip(name):
    robot = load_robot(name)
    rng = np.random.default_rng(7)
    solved = 0
    for _ in range(6):
        # A configuration near home gives a target the robot certainly reaches.
        q = np.clip(robot.home + rng.normal(0, 0.25, robot.dof), robot.limits.lower, robot.limits.upper)
        X = robot.fk(q)
        sol = robot.ik(X.translation(), seed=robot.home, target_rotation=X.rotation(), rotation_tolerance_rad=0.02)
        if sol is None:
            continue
        solved += 1
        assert robot.within_limits(sol)
        X2 = robot.fk(sol)
        assert np.linalg.norm(X2.translation() - X.translation()) < 0.01
        assert X2.rotation().inverse().multiply(X.rotation()).ToAngleAxis().angle() < 0.03
    assert solved >= 4, f"{name}: IK solved only {solved}/6 round trips"


def test_ik_reports_unreachable_target():
    robot = load_robot("so101")
    assert robot.ik(np.array([2.0, 0.0, 0.1])) is None


@pytest.mark.parametrize("name", ["panda", "pepper_arm", "so101"])
def test_descriptor_serializations(name):
    d = descriptor_for(name)
    again = EmbodimentDescriptor.from_json(d.to_json())
    assert again == d
    v = d.to_vector()
    assert v.shape == (VECTOR_DIM,) and v.dtype == np.float32 and np.all(np.isfinite(v))
    prompt = d.to_prompt()
    assert prompt.startswith(f"single {d.dof}-DoF arm")
    assert f"{d.control_rate_hz:g} Hz" in prompt
    assert json.loads(d.to_json())["workspace"]["samples"] == 10_000


def test_descriptor_vectors_distinguish_robots():
    vs = np.stack([descriptor_for(n).to_vector() for n in ALL])
    dists = np.linalg.norm(vs[:, None] - vs[None], axis=-1)
    assert np.all(dists[~np.eye(len(ALL), dtype=bool)] > 0.1)


def test_workspace_monte_carlo_is_seeded_and_plausible():
    from sim_eval.robots.workspace import estimate_workspace

    robot = load_robot("pepper_arm")
    a, b = estimate_workspace(robot, 10_000, seed=1), estimate_workspace(robot, 10_000, seed=1)
    np.testing.assert_array_equal(a.lower, b.lower)
    # Shoulder at 0.35 m with a 0.40 m arm: nothing is farther than 0.35 + 0.40 from the base.
    assert a.reach <= math.hypot(0.35, 0.0) + 0.1812 + 0.2195 + 1e-6
    assert a.reach > 0.6
    for name in ("so101", "panda"):
        ws = descriptor_for(name).workspace
        assert ws["samples"] == 10_000
    assert descriptor_for("so101").workspace["reach"] < descriptor_for("panda").workspace["reach"]
