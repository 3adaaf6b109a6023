"""Feature keys of an xembody episode: LeRobot's own, and the ones xembody adds.

LeRobot's keys carry the values ``lerobot.utils.constants`` gives them, spelled out rather than
imported: importing LeRobot costs seconds (it imports torch), and readers, statistics and
windows need none of it. ``tests/assets/core/test_feature_keys.py`` checks that they equal
LeRobot's.
"""

from __future__ import annotations

OBS_STATE = "observation.state"  # lerobot.utils.constants.OBS_STATE
ACTION = "action"  # lerobot.utils.constants.ACTION
OBS_IMAGES = "observation.images"  # lerobot.utils.constants.OBS_IMAGES
OBS_IMAGES_PREFIX = OBS_IMAGES + "."  # a camera's key: observation.images.<camera>

# xembody's own features
GRIPPER = "observation.gripper"  # gripper opening [0, 1]
EE_POSE = "observation.ee_pose"  # tool pose, xyz + wxyz, robot base frame
EE_DELTA = "action.ee_delta"  # canonical end-effector delta action, every robot alike
FRAME_VALID_PREFIX = "observation.frame_valid."  # per-tick validity mask of a camera
