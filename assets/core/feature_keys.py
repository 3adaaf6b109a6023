"""LeRobot feature keys the readers name, with the values ``lerobot.utils.constants`` gives them.

Spelled out rather than imported: ``import lerobot`` costs seconds (it imports torch) and no
reader needs LeRobot itself. ``tests/assets/readers/test_feature_keys.py`` checks that they
equal LeRobot's.
"""

from __future__ import annotations

OBS_STATE = "observation.state"  # lerobot.utils.constants.OBS_STATE
ACTION = "action"  # lerobot.utils.constants.ACTION
OBS_IMAGES = "observation.images"  # lerobot.utils.constants.OBS_IMAGES
OBS_IMAGES_PREFIX = OBS_IMAGES + "."  # a camera's key: observation.images.<camera>
