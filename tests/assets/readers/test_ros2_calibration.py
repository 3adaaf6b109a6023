"""ROS 2 camera calibration: CameraInfo intrinsics, extrinsics from the mapping or /tf_static."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from reader_encoders import STANDARD_MSGDEFS

from assets.readers.ros2_mapping import MappingError, parse_mapping
from assets.readers.ros2_mcap import read_ros2_mcap
from assets.readers.sources import read_source


def _stamp(t_ns: int) -> dict:
    return {"sec": t_ns // 1_000_000_000, "nanosec": t_ns % 1_000_000_000}


def _jpeg(seed: int, size: int = 16) -> bytes:
    img = np.random.default_rng(seed).integers(0, 255, (size, size, 3), dtype=np.uint8)
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG", quality=90)
    return buf.getvalue()


K_CAM = [80.0, 0.0, 63.5, 0.0, 81.0, 47.5, 0.0, 0.0, 1.0]
X_BASE_MOUNT = ([0.5, -0.2, 0.6], [0.0, 0.0, 0.3826834, 0.9238795])  # xyz, quaternion xyzw (45 deg about z)
X_MOUNT_OPTICAL = ([0.02, 0.0, 0.0], [-0.5, 0.5, -0.5, 0.5])  # ROS optical frame: z forward, x right, y down


def _transform(parent: str, child: str, xyz, quat_xyzw, t_ns: int) -> dict:
    return {
        "header": {"stamp": _stamp(t_ns), "frame_id": parent},
        "child_frame_id": child,
        "transform": {
            "translation": dict(zip("xyz", xyz)),
            "rotation": dict(zip("xyzw", quat_xyzw)),
        },
    }


def _write_calibrated_ros2(path: Path, k=K_CAM) -> Path:
    """Joint states, a 5 Hz camera with its CameraInfo (frame cam_optical) and a /tf_static chain
    base_link -> cam_mount -> cam_optical."""
    from mcap_ros2.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        sch = {n: w.register_msgdef(n, STANDARD_MSGDEFS[n]) for n in STANDARD_MSGDEFS}
        t0 = 1_700_000_000_000_000_000
        w.write_message(
            "/tf_static",
            sch["tf2_msgs/msg/TFMessage"],
            {
                "transforms": [
                    _transform("base_link", "cam_mount", *X_BASE_MOUNT, t0),
                    _transform("cam_mount", "cam_optical", *X_MOUNT_OPTICAL, t0),
                    _transform("base_link", "elsewhere", [1.0, 1.0, 1.0], [0.0, 0.0, 0.0, 1.0], t0),
                ]
            },
            log_time=t0,
        )
        for i in range(12):
            t = t0 + i * 100_000_000
            hdr = {"stamp": _stamp(t), "frame_id": "base_link"}
            w.write_message(
                "/joint_states",
                sch["sensor_msgs/msg/JointState"],
                {"header": hdr, "name": ["j1", "j2"], "position": [0.1 * i, 0.2], "velocity": [], "effort": []},
                log_time=t,
            )
            if i % 2 == 0:
                cam_hdr = {"stamp": _stamp(t), "frame_id": "cam_optical"}
                w.write_message(
                    "/cam/image/compressed",
                    sch["sensor_msgs/msg/CompressedImage"],
                    {"header": cam_hdr, "format": "jpeg", "data": _jpeg(i)},
                    log_time=t,
                )
                w.write_message(
                    "/cam/camera_info",
                    sch["sensor_msgs/msg/CameraInfo"],
                    {
                        "header": cam_hdr,
                        "height": 96,
                        "width": 128,
                        "distortion_model": "plumb_bob",
                        "d": [0.0] * 5,
                        "k": list(k),
                        "r": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
                        "p": [0.0] * 12,
                        "binning_x": 0,
                        "binning_y": 0,
                        "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
                    },
                    log_time=t,
                )
        w.finish()
    return path


def _camera_mapping(**camera) -> dict:
    return {
        "robot": "xarm7",
        "topics": {
            "/joint_states": {"feature": "observation.state"},
            "/cam/image/compressed": {"feature": "observation.images.cam", "camera_info": "/cam/camera_info", **camera},
        },
    }


def test_ros2_camera_info_and_extrinsics_become_the_calibration(tmp_path):
    from scipy.spatial.transform import Rotation

    path = _write_calibrated_ros2(tmp_path / "cal.mcap")
    # Intrinsics only: the pose is unknown.
    (e,) = read_ros2_mcap(path, _camera_mapping()).episodes
    cal = e.calibration["cam"]
    assert (cal["width"], cal["height"], cal["source"]) == (128, 96, "camera_info")
    np.testing.assert_allclose(cal["K"], np.reshape(K_CAM, (3, 3)))
    assert cal["X_BC"] is None and cal["X_BC_source"] is None
    assert cal["convention"] == "drake camera: +z forward, +x right, +y down"
    # A fixed pose in the mapping (quaternion normalized).
    fixed = {"xyz": [0.5, 0.0, 0.6], "quat_wxyz": [0.0, 2.0, 0.0, 0.0]}
    (e,) = read_ros2_mcap(path, _camera_mapping(extrinsics=fixed)).episodes
    assert e.calibration["cam"]["X_BC"] == [0.5, 0.0, 0.6, 0.0, 1.0, 0.0, 0.0]
    assert e.calibration["cam"]["X_BC_source"] == "mapping"
    # The /tf_static chain base_link -> cam_mount -> cam_optical (the CameraInfo's frame_id).
    res = read_source(path, mapping=_camera_mapping(extrinsics={"tf": "/tf_static", "base_frame": "base_link"}))
    assert res.problems == []
    cal = res.episodes[0].calibration["cam"]
    assert cal["X_BC_source"] == "tf:/tf_static"
    r1, r2 = Rotation.from_quat(X_BASE_MOUNT[1]), Rotation.from_quat(X_MOUNT_OPTICAL[1])
    np.testing.assert_allclose(cal["X_BC"][:3], np.add(X_BASE_MOUNT[0], r1.apply(X_MOUNT_OPTICAL[0])), atol=1e-6)
    q = cal["X_BC"][3:]
    expected = (r1 * r2).as_quat()  # xyzw
    assert abs(abs(np.dot([q[1], q[2], q[3], q[0]], expected)) - 1.0) < 1e-6
    # Camera +z (optical axis) points along the mount's +x, rotated 45 degrees about z.
    z_axis = Rotation.from_quat([q[1], q[2], q[3], q[0]]).apply([0.0, 0.0, 1.0])
    np.testing.assert_allclose(z_axis, [np.sqrt(0.5), np.sqrt(0.5), 0.0], atol=1e-6)
    # A frame the TF topic does not connect: intrinsics kept, pose unknown, a note names the frames.
    lost = {"tf": "/tf_static", "base_frame": "base_link", "camera_frame": "nowhere"}
    (e,) = read_ros2_mcap(path, _camera_mapping(extrinsics=lost)).episodes
    assert e.calibration["cam"]["X_BC"] is None
    assert any("no transform chain from 'base_link' to 'nowhere'" in n for n in e.problems)


def test_ros2_uncalibrated_or_missing_camera_info_is_a_note(tmp_path):
    path = _write_calibrated_ros2(tmp_path / "zero.mcap", k=[0.0] * 9)
    (e,) = read_ros2_mcap(path, _camera_mapping()).episodes
    assert e.calibration == {} and any("uncalibrated camera" in n for n in e.problems)
    mapping = _camera_mapping()
    mapping["topics"]["/cam/image/compressed"]["camera_info"] = "/nope/camera_info"
    (e,) = read_ros2_mcap(path, mapping).episodes
    assert e.calibration == {} and len(e.images["cam"].frames) == 6
    assert any("/nope/camera_info" in n and "not in the file" in n for n in e.problems)
    mapping["topics"]["/cam/image/compressed"]["camera_info"] = "/joint_states"  # not a CameraInfo
    (e,) = read_ros2_mcap(path, mapping).episodes
    assert e.calibration == {} and any("must be a sensor_msgs/msg/CameraInfo" in n for n in e.problems)


@pytest.mark.parametrize(
    "camera, message",
    [
        ({"camera_info": None, "extrinsics": {"xyz": [0, 0, 0], "quat_wxyz": [1, 0, 0, 0]}}, "needs 'camera_info'"),
        ({"extrinsics": {"xyz": [0, 0], "quat_wxyz": [1, 0, 0, 0]}}, "'xyz' must be a list of 3 numbers"),
        ({"extrinsics": {"xyz": [0, 0, 0], "quat_wxyz": [0, 0, 0, 0]}}, "zero quaternion"),
        ({"extrinsics": {"xyz": [0, 0, 0]}}, "extrinsics need ['quat_wxyz']"),
        ({"extrinsics": {"tf": "/tf_static"}}, "extrinsics 'base_frame' must be a string"),
        ({"extrinsics": {"tf": "/tf", "base_frame": "b", "frame": "c"}}, "unknown key(s) ['frame']"),
    ],
)
def test_bad_camera_calibration_mappings_name_the_topic_and_key(camera, message):
    mapping = _camera_mapping(**camera)
    with pytest.raises(MappingError) as exc:
        parse_mapping(mapping, origin="map.yaml")
    assert message in str(exc.value) and "/cam/image/compressed" in str(exc.value)


def test_camera_info_only_on_cameras():
    with pytest.raises(MappingError, match="belong to camera features only"):
        parse_mapping({"topics": {"/joint_states": {"feature": "observation.state", "camera_info": "/ci"}}})
