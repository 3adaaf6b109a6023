"""The common entry (``assets.readers.sources``): inputs no reader claims."""

from __future__ import annotations

from reader_encoders import reasons

from assets.readers.sources import read_source


def test_read_source_unknown_missing_and_empty(tmp_path):
    (tmp_path / "notes.txt").write_text("hello")
    res = read_source(tmp_path / "notes.txt")
    assert reasons(res) == ["unknown_format"] and "notes.txt" in res.problems[0].detail
    assert reasons(read_source(tmp_path / "gone.mcap")) == ["missing_file"]
    (tmp_path / "zero.bin").write_bytes(b"")
    assert reasons(read_source(tmp_path / "zero.bin")) == ["empty_file"]
    (tmp_path / "sub").mkdir()
    assert reasons(read_source(tmp_path / "sub")) == ["unknown_format"]
