"""The built-in cross-embodiment dataset: scripted Drake experts with labelled defects, as MCAP.

One episode = (robot, task family, index). Its random stream is seeded from
``(seed, robot, family, index)`` alone, so any subset of episodes (one robot partition, one
worker) regenerates byte-identical files.
"""

from __future__ import annotations

import dataclasses
import io
import json
import time
import zlib
from dataclasses import asdict, dataclass, field

import numpy as np
from mcap.writer import CompressionType, Writer
from PIL import Image
from pydrake.math import RigidTransform, RollPitchYaw

from assets.core import mcap_schema as S
from assets.generator.expert import Plan, Rollout, UnreachableTargetError, evaluate_plan, plan_waypoints, tick_times
from assets.generator.outcome import outcome, wrong_goal
from assets.generator.profiles import DefectRates, Profile
from assets.generator.scene import CUBE_SIZE, scene_for
from assets.generator.tasks import TASK_FAMILIES, Layout, sample_layout, waypoints_for
from sim_eval.robots.descriptor import descriptor_for, intrinsic_matrix, look_at, pose_to_list
from sim_eval.robots.plant import Robot, load_robot
from sim_eval.robots.registry import RobotSpec, builtin_robot_names, get_spec

GENERATOR_VERSION = "3"  # 3: decidable failure labels (assets/generator/outcome.py)
MAX_LAYOUT_TRIES = 25
EPOCH_NS = 1_767_225_600_000_000_000  # 2026-01-01T00:00:00Z: recordings get absolute log times
JPEG_QUALITY = 90


@dataclass
class EpisodeLabels:
    """Ground truth for one episode. Written to the labels record and ``labels.jsonl`` only."""

    episode_id: str
    robot: str
    task_family: str
    instruction: str
    success: bool
    failure: str | None  # missed_grasp | wrong_place | stall
    defects: list[str]  # every injected defect, failures included
    details: dict = field(default_factory=dict)


@dataclass
class Episode:
    episode_id: str
    robot: str
    family: str
    layout: Layout
    t: np.ndarray  # control ticks [s]
    q: np.ndarray  # recorded joint positions (NaN where corrupted)
    qd: np.ndarray
    gripper: np.ndarray
    ee: list[RigidTransform]
    action: np.ndarray
    objects: list[dict[str, list[float]]]  # per tick: name -> [x y z qw qx qy qz]
    attached: list[str | None]
    frame_times: np.ndarray  # camera times [s] (after dropped frames)
    frames: list[np.ndarray]
    frame_index: np.ndarray  # index of each kept frame in the camera's own sequence
    tick_offset_ns: np.ndarray  # per tick clock offset (clock-jump defect), added to log times
    frame_offset_ns: np.ndarray
    X_BC_true: RigidTransform
    X_BC_recorded: RigidTransform
    labels: EpisodeLabels
    truncate_fraction: float | None = None
    n_frames_expected: int = 0
    render_seconds: float = 0.0


def episode_id(robot: str, family: str, index: int) -> str:
    return f"{robot}-{family}-{index:04d}"


def _rng(seed: int, robot: str, family: str, index: int) -> np.random.Generator:
    r = builtin_robot_names().index(robot)
    f = TASK_FAMILIES.index(family)
    return np.random.default_rng([seed, r, f, index])


def _center_angle(robot: Robot) -> float:
    # A right arm works on its right side; the others straight ahead.
    return -0.35 if robot.name == "pepper_arm" else 0.0


def _hover(reach: float) -> float:
    return float(np.clip(0.18 * reach, 0.06, 0.15))


def plan_episode(robot: Robot, family: str, rng: np.random.Generator, rates: DefectRates):
    """Sample a layout the expert can execute; resample unreachable ones."""
    desc = descriptor_for(robot.name)
    reach = desc.workspace["p95_reach"]
    hover = _hover(reach)
    last_error: UnreachableTargetError | None = None
    for _ in range(MAX_LAYOUT_TRIES):
        layout = sample_layout(family, rng, reach, _center_angle(robot))
        failure = None
        if rng.random() < rates.task_failure:
            options = ["stall", "wrong_place"] + (
                ["missed_grasp"] if family in ("pick_place", "relocate", "tool_use") else []
            )
            failure = str(rng.choice(options))
        grasp_offset = None
        expert_layout = layout
        if failure == "missed_grasp":
            a = rng.uniform(0, 2 * np.pi)
            grasp_offset = (CUBE_SIZE / 2 + rng.uniform(0.025, 0.04)) * np.array([np.cos(a), np.sin(a)])
        elif failure == "wrong_place":  # decidable from the recording (assets/generator/outcome.py)
            wrong = wrong_goal(rng, layout.obj_xy, layout.goal_xy, layout.goal_xy if layout.target else None)
            expert_layout = dataclasses.replace(layout, goal_xy=wrong)
        try:
            wps = waypoints_for(expert_layout, hover, grasp_offset if family != "tool_use" else None)
            if family == "tool_use":
                # Waypoints hold the tool's grasp point; the missed-grasp offset applies to the tool.
                if grasp_offset is not None:
                    for w in wps[:2]:
                        w.position[:2] += grasp_offset
            plan = plan_waypoints(robot, wps, robot.home)
        except UnreachableTargetError as exc:
            last_error = exc
            continue
        hit = _self_collision(robot, plan)
        if hit is not None:  # an expert never drives the arm through itself: resample
            last_error = UnreachableTargetError(
                robot.name, layout.obj_xy.tolist() + [0.0], what=f"object without self-collision ({hit})"
            )
            continue
        return layout, expert_layout, plan, failure, grasp_offset
    assert last_error is not None
    raise last_error


def _self_collision(robot: Robot, plan: Plan) -> str | None:
    """The first colliding link pair along the plan (sampled at the control rate), or None."""
    from sim_eval.validation import check_collisions, kinematics_for

    roll = evaluate_plan(plan, tick_times(plan, robot.spec.control_rate_hz))
    hits, _ = check_collisions(kinematics_for(robot.name), roll.q, roll.gripper, 0.0)
    return f"{hits[0].detail} at tick {hits[0].step}" if hits else None


def _object_tracks(robot: Robot, plan: Plan, times: np.ndarray, layout: Layout, stall_at: float | None):
    """Kinematic object motion: attached objects follow the tool, pushed ones slide on the table.

    ``p_WG`` is the tool point of every sample, ``p_WO`` the current position of every object O."""
    eval_t = times if stall_at is None else np.minimum(times, stall_at)
    roll = evaluate_plan(plan, eval_t)
    p_WG = np.array([robot.fk_position(q) for q in roll.q])
    p_WO: dict[str, np.ndarray] = {layout.obj: np.array([*layout.obj_xy, CUBE_SIZE / 2])}
    if layout.target:
        p_WO[layout.target] = np.array([*layout.goal_xy, 0.002])
    if layout.tool_xy is not None:
        p_WO["tool"] = np.array([*layout.tool_xy, 0.01])
    attached: str | None = None
    attach_offset = np.zeros(3)
    pushed: str | None = None
    push_offset = np.zeros(2)
    prev_seg = -1
    out_pos, out_att = [], []
    segs = plan.segments
    for k in range(len(times)):
        seg = int(roll.segment[k])
        if seg != prev_seg:
            # Events at the end of the segments we just left.
            for i in range(max(prev_seg, 0), seg):
                if i >= len(segs) or prev_seg < 0:
                    break
                s = segs[i]
                dwell = np.array_equal(s.q0, s.q1)
                if dwell and s.waypoint.attach and attached is None:
                    name = s.waypoint.attach
                    if name in p_WO and np.linalg.norm(p_WO[name][:2] - p_WG[k][:2]) < CUBE_SIZE * 0.6:
                        attached, attach_offset = name, p_WO[name] - p_WG[k]
                if dwell and s.waypoint.detach and attached is not None:
                    p_WO[attached][2] = CUBE_SIZE / 2 if attached.startswith("cube") else 0.01
                    attached = None
                if s.waypoint.push and pushed == s.waypoint.push:
                    pushed = None
            if seg < len(segs) and segs[seg].waypoint.push and not np.array_equal(segs[seg].q0, segs[seg].q1):
                name = segs[seg].waypoint.push
                # Only an object in reach of the tool (or the held stick) is pushed.
                contact = p_WG[k][:2] if attached != "tool" else p_WO["tool"][:2]
                reach = 0.08 if attached != "tool" else 0.2
                if name in p_WO and np.linalg.norm(p_WO[name][:2] - contact) < reach:
                    pushed, push_offset = name, p_WO[name][:2] - p_WG[k][:2]
            prev_seg = seg
        if attached is not None:
            p_WO[attached] = p_WG[k] + attach_offset
        if pushed is not None:
            p_WO[pushed][:2] = p_WG[k][:2] + push_offset
        out_pos.append({n: [*map(float, p.round(6)), 1.0, 0.0, 0.0, 0.0] for n, p in p_WO.items()})
        out_att.append(attached)
    return roll, p_WG, out_pos, out_att


def _ee_actions(robot: Robot, q: np.ndarray, g: np.ndarray, convention: str) -> tuple[np.ndarray, list[RigidTransform]]:
    """Row k of the actions commands tick k+1 (the last row repeats the last tick); with the
    tool poses X_WG of every tick."""
    X_WG = [robot.fk(qk) for qk in q]
    q_next = np.vstack([q[1:], q[-1:]])
    g_next = np.concatenate([g[1:], g[-1:]])
    if convention == "joint_position":
        return np.column_stack([q_next, g_next]), X_WG
    rows = []
    for k in range(len(X_WG)):
        X_WG_now, X_WG_next = X_WG[k], X_WG[min(k + 1, len(X_WG) - 1)]
        p_delta = X_WG_next.translation() - X_WG_now.translation()
        R_delta = X_WG_next.rotation().multiply(X_WG_now.rotation().inverse())
        aa = R_delta.ToAngleAxis()
        rows.append([*p_delta, *(aa.axis() * aa.angle()), g_next[k]])
    return np.asarray(rows), X_WG


def _failure_details(
    failure: str | None, rng: np.random.Generator, plan: Plan, expert_layout: Layout, grasp_offset: np.ndarray | None
) -> tuple[float | None, dict]:
    """When a stall starts (None: no stall) and the label details of a task failure."""
    stall_at = None
    details: dict = {}
    if failure == "stall":
        stall_at = float(rng.uniform(0.35, 0.6) * plan.duration)
        details["stall_at_s"] = round(stall_at, 4)
    if failure == "wrong_place":
        details["placed_at_xy"] = expert_layout.goal_xy.round(4).tolist()
    if failure == "missed_grasp":
        details["grasp_offset_xy"] = grasp_offset.round(4).tolist()
    return stall_at, details


def _camera_calibration(
    spec: RobotSpec, rng: np.random.Generator, rates: DefectRates, defects: list[str], details: dict
) -> tuple[RigidTransform, RigidTransform]:
    """(true, recorded) camera pose X_BC; the recorded one is off by a few degrees and cm when
    the miscalibration defect is drawn."""
    X_BC = look_at(np.array(spec.camera.eye), np.array(spec.camera.target))
    X_BC_recorded = X_BC
    if rng.random() < rates.miscalibration:
        rpy = rng.uniform(2.0, 5.0, 3) * rng.choice([-1, 1], 3) * np.pi / 180
        dxyz = rng.uniform(0.02, 0.05, 3) * rng.choice([-1, 1], 3)
        X_BC_recorded = X_BC @ RigidTransform(RollPitchYaw(rpy), dxyz)
        defects.append("miscalibration")
        details["calibration_offset"] = {"rpy_rad": rpy.round(5).tolist(), "xyz_m": dxyz.round(5).tolist()}
    return X_BC, X_BC_recorded


def _render_frames(
    robot_name: str, roll: Rollout, objects: list[dict], cam_i: np.ndarray
) -> tuple[list[np.ndarray], float]:
    """The camera frames at the samples ``cam_i`` of the rollout, and the seconds spent rendering."""
    scene = scene_for(robot_name)
    frames = []
    t_render = time.perf_counter()
    for i in cam_i:
        X_WO = {n: RigidTransform(np.asarray(v[:3])) for n, v in objects[i].items()}
        frames.append(scene.render(roll.q[i], roll.gripper[i], X_WO))
    return frames, time.perf_counter() - t_render


@dataclass
class _RecordingDefects:
    """What the recorder corrupts: joint states, frames, clock and the end of the file."""

    q: np.ndarray  # recorded joint positions (NaN where corrupted)
    frames: list[np.ndarray]
    frame_index: np.ndarray
    tick_offset_ns: np.ndarray
    frame_offset_ns: np.ndarray
    truncate_fraction: float | None


def _recording_defects(
    spec: RobotSpec,
    rng: np.random.Generator,
    rates: DefectRates,
    t: np.ndarray,
    cam_t: np.ndarray,
    q: np.ndarray,
    frames: list[np.ndarray],
    defects: list[str],
    details: dict,
) -> _RecordingDefects:
    """Draw the recording defects in a fixed order (NaN states, dropped frames, clock jump,
    truncation), so the random stream, and with it the file, depends on the seed alone."""
    n_cam = len(cam_t)
    q_rec = q.copy()
    if rng.random() < rates.nan_state:
        start = int(rng.integers(len(t) // 4, max(len(t) // 4 + 1, len(t) - 8)))
        span = int(rng.integers(3, 9))
        q_rec[start : start + span, : max(1, spec.dof // 2)] = np.nan
        defects.append("nan_state")
        details["nan_ticks"] = [start, min(start + span, len(t))]
    frame_index = np.arange(n_cam)
    if rng.random() < rates.dropped_frames and n_cam > 6:
        start = int(rng.integers(1, n_cam // 2))
        span = int(max(2, rng.uniform(0.2, 0.4) * n_cam))
        keep = np.ones(n_cam, bool)
        keep[start : start + span] = False
        frames = [f for f, k in zip(frames, keep) if k]
        frame_index = frame_index[keep]
        defects.append("dropped_frames")
        details["dropped_frames"] = [start, min(start + span, n_cam)]
    tick_off = np.zeros(len(t), dtype=np.int64)
    frame_off = np.zeros(len(frame_index), dtype=np.int64)
    if rng.random() < rates.clock_jump:
        jump_t = float(rng.uniform(0.3, 0.7) * float(t[-1]))
        jump_ns = int(rng.uniform(0.5, 3.0) * 1e9)
        tick_off[t >= jump_t] = jump_ns
        frame_off[cam_t[frame_index] >= jump_t] = jump_ns
        defects.append("clock_jump")
        details["clock_jump"] = {"at_s": round(jump_t, 4), "jump_ns": jump_ns}
    truncate = None
    if rng.random() < rates.truncated:
        truncate = float(rng.uniform(0.4, 0.8))
        defects.append("truncated")
        details["truncated_fraction"] = round(truncate, 4)
    return _RecordingDefects(q_rec, frames, frame_index, tick_off, frame_off, truncate)


def generate_episode(robot_name: str, family: str, index: int, profile: Profile) -> Episode:
    spec = get_spec(robot_name)
    robot = load_robot(robot_name)
    rates = profile.defects
    rng = _rng(profile.seed, robot_name, family, index)
    layout, expert_layout, plan, failure, grasp_offset = plan_episode(robot, family, rng, rates)
    defects: list[str] = [failure] if failure else []

    t = tick_times(plan, spec.control_rate_hz)
    n_cam = int(np.floor(float(t[-1]) * spec.camera.rate_hz)) + 1
    cam_t = np.arange(n_cam) / spec.camera.rate_hz
    stall_at, details = _failure_details(failure, rng, plan, expert_layout, grasp_offset)

    all_t = np.union1d(t, cam_t)
    roll, _, obj_all, att_all = _object_tracks(robot, plan, all_t, layout, stall_at)
    tick_i = np.searchsorted(all_t, t)
    cam_i = np.searchsorted(all_t, cam_t)
    q, qd, g = roll.q[tick_i], roll.qd[tick_i], roll.gripper[tick_i]
    if stall_at is not None:
        qd = np.where((t >= stall_at)[:, None], 0.0, qd)
    action, X_WG = _ee_actions(robot, q, g, spec.action_convention)
    final_obj = np.array(obj_all[-1][layout.obj][:2])
    seen = outcome(layout.obj_xy, layout.goal_xy, final_obj, layout.goal_xy if layout.target else None)
    details["outcome"] = seen.as_dict()
    # the visible outcome decides success; a missed grasp or a stall is a failure whatever the object did
    success = seen.success and failure not in ("missed_grasp", "stall")
    if not success and failure is None:
        failure = "wrong_place"  # the expert itself left the object where a person sees a failure
        defects.insert(0, failure)
    if success and failure == "wrong_place":  # cannot happen with outcome.wrong_goal's margins; if it
        failure = None  # did, the label would follow what the recording shows
        defects.remove("wrong_place")
    details["final_object_xy"] = final_obj.round(4).tolist()
    details["goal_xy"] = np.asarray(layout.goal_xy).round(4).tolist()

    X_BC, X_BC_recorded = _camera_calibration(spec, rng, rates, defects, details)
    frames, render_seconds = _render_frames(robot_name, roll, obj_all, cam_i)
    rec = _recording_defects(spec, rng, rates, t, cam_t, q, frames, defects, details)

    eid = episode_id(robot_name, family, index)
    labels = EpisodeLabels(eid, robot_name, family, layout.instruction, bool(success), failure, defects, details)
    return Episode(
        episode_id=eid,
        robot=robot_name,
        family=family,
        layout=layout,
        t=t,
        q=rec.q,
        qd=qd,
        gripper=g,
        ee=X_WG,
        action=action,
        objects=[obj_all[i] for i in tick_i],
        attached=[att_all[i] for i in tick_i],
        frame_times=cam_t[rec.frame_index],
        frames=rec.frames,
        frame_index=rec.frame_index,
        tick_offset_ns=rec.tick_offset_ns,
        frame_offset_ns=rec.frame_offset_ns,
        X_BC_true=X_BC,
        X_BC_recorded=X_BC_recorded,
        labels=labels,
        truncate_fraction=rec.truncate_fraction,
        n_frames_expected=n_cam,
        render_seconds=render_seconds,
    )


def _jpeg(img: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG", quality=JPEG_QUALITY)
    return buf.getvalue()


def _f(x) -> list:
    return [None if not np.isfinite(v) else round(float(v), 7) for v in np.asarray(x, dtype=float)]


def _open_writer(buf: io.BytesIO, spec: RobotSpec) -> tuple[Writer, dict[str, int]]:
    """A started MCAP writer with every schema and channel of ``mcap_schema`` registered."""
    w = Writer(buf, compression=CompressionType.ZSTD, chunk_size=256 * 1024)
    w.start(profile=S.PROFILE, library=f"xembody-generator/{GENERATOR_VERSION}")
    schema_ids = {
        name: w.register_schema(name=name, encoding="jsonschema", data=json.dumps(body).encode())
        for name, body in S.SCHEMAS.items()
    }
    ch = {
        topic: w.register_channel(topic=topic, message_encoding="json", schema_id=schema_ids[sname])
        for topic, sname in S.TOPIC_SCHEMAS.items()
    }
    cam_schema = w.register_schema(name="xembody.JpegFrame", encoding="", data=b"")
    ch[S.TOPIC_CAMERA] = w.register_channel(
        topic=S.TOPIC_CAMERA,
        message_encoding=S.JPEG_ENCODING,
        schema_id=cam_schema,
        metadata={
            "rate_hz": str(spec.camera.rate_hz),
            "width": str(spec.camera.width),
            "height": str(spec.camera.height),
        },
    )
    return w, ch


def _write_episode_header(
    w: Writer, ch: dict[str, int], ep: Episode, profile: Profile, spec: RobotSpec, start_ns: int
) -> None:
    """Episode and label metadata, then the embodiment, instruction and calibration messages at t = 0."""
    w.add_metadata(
        S.METADATA_EPISODE,
        {
            "schema": S.SCHEMA_VERSION,
            "episode_id": ep.episode_id,
            "robot": ep.robot,
            "task_family": ep.family,
            "profile": profile.name,
            "seed": str(profile.seed),
            "generator_version": GENERATOR_VERSION,
            "control_rate_hz": str(spec.control_rate_hz),
            "camera_rate_hz": str(spec.camera.rate_hz),
            "n_ticks": str(len(ep.t)),
            "n_frames": str(ep.n_frames_expected),
            "action_convention": spec.action_convention,
            "action_dim": str(spec.action_dim),
            "start_ns": str(start_ns),
        },
    )
    labels = asdict(ep.labels)
    w.add_metadata(S.METADATA_LABELS, {k: json.dumps(v) for k, v in labels.items()})
    t0 = start_ns
    K = intrinsic_matrix(spec.camera)
    w.add_message(
        ch[S.TOPIC_EMBODIMENT], log_time=t0, publish_time=t0, data=descriptor_for(ep.robot).to_json().encode()
    )
    w.add_message(
        ch[S.TOPIC_INSTRUCTION],
        log_time=t0,
        publish_time=t0,
        data=S.encode_json({"text": ep.layout.instruction, "task_family": ep.family}),
    )
    w.add_message(
        ch[S.TOPIC_CALIBRATION],
        log_time=t0,
        publish_time=t0,
        data=S.encode_json(
            {
                "width": spec.camera.width,
                "height": spec.camera.height,
                "K": K.round(6).tolist(),
                "X_BC": [round(v, 7) for v in pose_to_list(ep.X_BC_recorded)],
                "convention": "drake camera: +z forward, +x right, +y down",
            }
        ),
    )


def _write_tick(w: Writer, ch: dict[str, int], ep: Episode, convention: str, i: int, stamp: int) -> None:
    """Joint state, tool pose, object poses and action of control tick ``i``."""
    X_WG = ep.ee[i]
    quat = X_WG.rotation().ToQuaternion()
    messages = {
        S.TOPIC_JOINT_STATE: {
            "position": _f(ep.q[i]),
            "velocity": _f(ep.qd[i]),
            "gripper": round(float(ep.gripper[i]), 6),
        },
        S.TOPIC_EE_POSE: {
            "position": _f(X_WG.translation()),
            "quaternion_wxyz": _f([quat.w(), quat.x(), quat.y(), quat.z()]),
        },
        S.TOPIC_OBJECTS: {"objects": ep.objects[i], "attached": ep.attached[i]},
        S.TOPIC_ACTION: {"convention": convention, "action": _f(ep.action[i])},
    }
    for topic, fields in messages.items():  # one JSON message per topic, stamped with the tick
        data = S.encode_json({"tick": i, "stamp_ns": stamp, **fields})
        w.add_message(ch[topic], log_time=stamp, publish_time=stamp, sequence=i, data=data)


def _write_frame(w: Writer, ch: dict[str, int], ep: Episode, i: int, stamp: int) -> None:
    """Kept camera frame ``i`` as a JPEG with its JSON header."""
    fi = int(ep.frame_index[i])
    img = ep.frames[i]
    header = {
        "frame_index": fi,
        "stamp_ns": stamp,
        "width": int(img.shape[1]),
        "height": int(img.shape[0]),
        "format": "jpeg",
    }
    w.add_message(
        ch[S.TOPIC_CAMERA], log_time=stamp, publish_time=stamp, sequence=fi, data=S.encode_frame(header, _jpeg(img))
    )


def episode_to_mcap(ep: Episode, profile: Profile) -> bytes:
    """Serialize an episode to MCAP bytes (zstd chunks, the schema of ``mcap_schema``)."""
    spec = get_spec(ep.robot)
    buf = io.BytesIO()
    w, ch = _open_writer(buf, spec)
    base = EPOCH_NS + int(zlib.crc32(ep.episode_id.encode())) * 1_000_000_000

    def ns(t: float) -> int:
        return base + int(round(t * 1e9))

    _write_episode_header(w, ch, ep, profile, spec, ns(0.0))
    # Interleave by time so the file is in log-time order.
    events = [(float(t_tick), 0, k) for k, t_tick in enumerate(ep.t)] + [
        (float(t_frame), 1, j) for j, t_frame in enumerate(ep.frame_times)
    ]
    events.sort()
    for t_event, kind, i in events:
        if kind == 0:
            _write_tick(w, ch, ep, spec.action_convention, i, ns(t_event) + int(ep.tick_offset_ns[i]))
        else:
            _write_frame(w, ch, ep, i, ns(t_event) + int(ep.frame_offset_ns[i]))
    w.finish()
    data = buf.getvalue()
    if ep.truncate_fraction is not None:
        data = data[: int(len(data) * ep.truncate_fraction)]  # a logger that died mid-write
    return data
