"""Topic mappings for ROS 2 bags (``assets.readers.ros2_mapping``): load errors name the file and the key."""

from __future__ import annotations

import pytest
from reader_encoders import MAPPING_YAML, reasons

from assets.readers.ros2_mapping import MappingError, load_mapping, parse_mapping
from assets.readers.sources import read_source


def test_load_mapping_errors_name_the_file_and_the_key(tmp_path):
    p = tmp_path / "m.yaml"
    with pytest.raises(MappingError, match="m.yaml: mapping file not found"):
        load_mapping(p)
    cases = {
        "topics: [a, b": "not valid YAML at line",
        "- a\n- b\n": "must be a YAML mapping",
        "robots: x\n": r"unknown top-level key\(s\) \['robots'\]",
        "control_rate_hz: -3\n": "'control_rate_hz' must be a positive number, got -3",
        "topics: {/js: {feature: joints}}\n": "topic '/js': 'feature' must be one of",
        "topics: {/js: {feature: action, fields: [pose..x]}}\n": "field path 'pose..x' is not of the form",
        "topics: {/js: {feature: action, field: [x]}}\n": r"unknown key\(s\) \['field'\]",
        "topics: {/a: observation.state, /b: observation.state}\n": "mapped from several topics",
        "topics: {/a: {feature: action, stamp: wall}}\n": "'stamp' must be one of",
        "action_convention: torque\n": "'action_convention' must be one of",
    }
    for text, message in cases.items():
        p.write_text(text)
        with pytest.raises(MappingError, match=message):
            load_mapping(p)
    p.write_text(MAPPING_YAML)
    m = load_mapping(p)
    assert m.robot == "xarm7" and len(m.topics) == 7 and m.for_feature("ee_pose")[0].child_frame == "tool0"
    assert parse_mapping(None).topics == ()
    res = read_source(tmp_path / "missing.mcap", mapping=tmp_path / "nope.yaml")
    assert reasons(res) == ["missing_file"]
