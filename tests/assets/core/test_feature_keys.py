"""The readers spell LeRobot's feature keys out (importing lerobot costs seconds); they must be LeRobot's."""

from __future__ import annotations

import pytest

from assets.core import feature_keys


@pytest.mark.slow
def test_feature_keys_are_lerobots():
    from lerobot.utils import constants

    assert feature_keys.OBS_STATE == constants.OBS_STATE
    assert feature_keys.ACTION == constants.ACTION
    assert feature_keys.OBS_IMAGES == constants.OBS_IMAGES
    assert feature_keys.OBS_IMAGES_PREFIX == constants.OBS_IMAGES + "."
