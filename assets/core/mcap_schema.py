"""The project's own MCAP schema for recordings (documented in docs/mcap_schema.md).

Structured topics are JSON (schema encoding ``jsonschema``); camera frames use a small binary
encoding: ``uint32 little-endian header length | JSON header | JPEG bytes``.
"""

from __future__ import annotations

import json
import struct

SCHEMA_VERSION = "xembody.recording/1"
PROFILE = "xembody"

TOPIC_JOINT_STATE = "/joint_states"
TOPIC_ACTION = "/action"
TOPIC_EE_POSE = "/ee_pose"
TOPIC_OBJECTS = "/objects"
TOPIC_CAMERA = "/camera/rgb"
TOPIC_CALIBRATION = "/camera/calibration"
TOPIC_EMBODIMENT = "/embodiment"
TOPIC_INSTRUCTION = "/instruction"

METADATA_EPISODE = "xembody.episode"
METADATA_LABELS = "xembody.labels"  # ground truth: never a model input

JPEG_ENCODING = "xembody-jpeg-v1"

SCHEMAS: dict[str, dict] = {
    "xembody.JointState": {
        "type": "object",
        "properties": {
            "tick": {"type": "integer"},
            "stamp_ns": {"type": "integer"},
            "position": {"type": "array", "items": {"type": ["number", "null"]}},
            "velocity": {"type": "array", "items": {"type": ["number", "null"]}},
            "gripper": {"type": "number", "description": "opening, 0 closed .. 1 open"},
        },
    },
    "xembody.Action": {
        "type": "object",
        "properties": {
            "tick": {"type": "integer"},
            "stamp_ns": {"type": "integer"},
            "convention": {"type": "string", "enum": ["joint_position", "ee_delta"]},
            "action": {"type": "array", "items": {"type": "number"}},
        },
    },
    "xembody.Pose": {
        "type": "object",
        "properties": {
            "tick": {"type": "integer"},
            "stamp_ns": {"type": "integer"},
            "position": {"type": "array", "items": {"type": "number"}},
            "quaternion_wxyz": {"type": "array", "items": {"type": "number"}},
        },
    },
    "xembody.Objects": {
        "type": "object",
        "properties": {
            "tick": {"type": "integer"},
            "stamp_ns": {"type": "integer"},
            "objects": {"type": "object", "additionalProperties": {"type": "array", "items": {"type": "number"}}},
            "attached": {"type": ["string", "null"]},
        },
    },
    "xembody.CameraCalibration": {
        "type": "object",
        "properties": {
            "width": {"type": "integer"},
            "height": {"type": "integer"},
            "K": {"type": "array"},
            "X_BC": {"type": "array", "description": "camera pose in the robot base frame, x y z qw qx qy qz"},
            "convention": {"type": "string"},
        },
    },
    "xembody.Embodiment": {"type": "object", "description": "EmbodimentDescriptor as JSON"},
    "xembody.Instruction": {
        "type": "object",
        "properties": {"text": {"type": "string"}, "task_family": {"type": "string"}},
    },
}

TOPIC_SCHEMAS = {
    TOPIC_JOINT_STATE: "xembody.JointState",
    TOPIC_ACTION: "xembody.Action",
    TOPIC_EE_POSE: "xembody.Pose",
    TOPIC_OBJECTS: "xembody.Objects",
    TOPIC_CALIBRATION: "xembody.CameraCalibration",
    TOPIC_EMBODIMENT: "xembody.Embodiment",
    TOPIC_INSTRUCTION: "xembody.Instruction",
}


def encode_json(obj) -> bytes:
    return json.dumps(obj, separators=(",", ":"), sort_keys=True, allow_nan=True).encode()


def encode_frame(header: dict, jpeg: bytes) -> bytes:
    h = encode_json(header)
    return struct.pack("<I", len(h)) + h + jpeg


def decode_frame(data: bytes) -> tuple[dict, bytes]:
    if len(data) < 4:
        raise ValueError("camera message shorter than its 4-byte header length")
    (n,) = struct.unpack_from("<I", data)
    if 4 + n > len(data):
        raise ValueError(f"camera message header length {n} exceeds message size {len(data)}")
    return json.loads(data[4 : 4 + n]), data[4 + n :]
