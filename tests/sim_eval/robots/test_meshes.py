import pytest

from sim_eval.robots.meshes import MeshConversionError, convert_mesh
from sim_eval.robots.registry import example_robot_data_dir


def test_conversion_is_cached_by_content(tmp_path):
    src = example_robot_data_dir() / "robots/panda_description/meshes/collision/link1.stl"
    a = convert_mesh(src, "collision", cache_dir=tmp_path)
    mtime = a.stat().st_mtime_ns
    b = convert_mesh(src, "collision", cache_dir=tmp_path)
    assert a == b and b.stat().st_mtime_ns == mtime and a.suffix == ".obj"
    assert convert_mesh(src, "visual", cache_dir=tmp_path) != a


def test_bad_mesh_names_the_file(tmp_path):
    bad = tmp_path / "broken.stl"
    bad.write_bytes(b"solid nothing\nendsolid\n")
    with pytest.raises(MeshConversionError, match="broken.stl"):
        convert_mesh(bad, "visual", cache_dir=tmp_path / "c")
    with pytest.raises(MeshConversionError, match="not found"):
        convert_mesh(tmp_path / "missing.stl", "visual", cache_dir=tmp_path / "c")
