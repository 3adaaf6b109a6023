"""The store's sync protocol on fsspec's in-memory and local filesystems (no server): push and pull mirror
a folder and skip what is unchanged, and a pull never takes a half-pushed folder for a whole one.
``tests/pipelines/defs/test_scale_out.py`` runs it against a real S3-compatible server."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

from assets.core.store import Store, StoreError


def _tree(folder: Path) -> dict[str, str]:
    """{relative path: sha256} of every file under ``folder``."""
    return {
        p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


# -- the protocol, on fsspec's in-memory and local filesystems (no server) ------------------------------
def _write(folder: Path, files: dict[str, bytes]) -> None:
    for rel, data in files.items():
        (folder / rel).parent.mkdir(parents=True, exist_ok=True)
        (folder / rel).write_bytes(data)


@pytest.mark.parametrize("scheme", ["memory", "file"])
def test_push_then_pull_mirrors_a_folder_and_skips_what_is_unchanged(tmp_path, scheme):
    root = f"memory://xembody-{tmp_path.name}/data" if scheme == "memory" else (tmp_path / "remote").as_uri()
    a, b = Store(root, str(tmp_path / "a")), Store(root, str(tmp_path / "b"))
    _write(a.local("recordings", "tiny"), {"panda/e0.mcap": b"0" * 1000, "ur5/e1.mcap": b"1" * 10})
    first = a.push("recordings", "tiny")
    assert (first.uploaded, first.unchanged) == (2, 0) and first.manifest.endswith(
        ".xembody/manifests/recordings/tiny.json"
    )
    got = b.pull_result("recordings", "tiny")
    assert got.path == tmp_path / "b" / "recordings" / "tiny" and got.fetched == 2
    assert _tree(got.path) == _tree(a.local("recordings", "tiny"))
    assert b.pull_result("recordings", "tiny").fetched == 0  # nothing changed: nothing downloaded
    assert a.push("recordings", "tiny").uploaded == 0  # nor uploaded
    # One file changes, one goes away, one appears; a pull mirrors exactly that.
    _write(a.local("recordings", "tiny"), {"panda/e0.mcap": b"new", "panda/e2.mcap": b"2"})
    a.local("recordings", "tiny", "ur5", "e1.mcap").unlink()
    assert a.push("recordings", "tiny").uploaded == 2
    got = b.pull_result("recordings", "tiny")
    assert (got.fetched, got.unchanged, got.removed) == (2, 0, 1)
    assert _tree(got.path) == _tree(a.local("recordings", "tiny"))
    # A partition pushes its own sub-folder (one robot); the parent's pull sees it, nothing else refetched.
    _write(a.local("recordings", "tiny"), {"panda/e0.mcap": b"newer"})
    assert a.push("recordings", "tiny", "panda").uploaded == 1
    got = b.pull_result("recordings", "tiny")
    assert got.fetched == 1 and b.local("recordings", "tiny", "panda", "e0.mcap").read_bytes() == b"newer"
    # A single file.
    _write(a.local("prepared", "tiny"), {"splits.json": b"{}"})
    a.push("prepared", "tiny", "splits.json")
    assert b.pull("prepared", "tiny", "splits.json").read_bytes() == b"{}"
    assert b.pull_result("prepared", "tiny").fetched == 0  # the cache knows it already, whichever path pulled it


def test_a_pull_never_takes_a_half_pushed_folder_for_a_whole_one(tmp_path):
    root = f"memory://xembody-{tmp_path.name}/data"
    a, b = Store(root, str(tmp_path / "a")), Store(root, str(tmp_path / "b"))
    _write(a.local("prepared", "tiny"), {"report.json": b"v1", "lerobot/x.parquet": b"x1"})
    a.push("prepared", "tiny")
    # A push in flight has uploaded a new file but not yet its manifest: the pull leaves it out.
    a.upath("prepared", "tiny", "lerobot", "y.parquet").write_bytes(b"y")
    assert sorted(_tree(b.pull("prepared", "tiny"))) == ["lerobot/x.parquet", "report.json"]
    # ... and has overwritten a listed file: the pull says so instead of mixing versions.
    a.upath("prepared", "tiny", "report.json").write_bytes(b"v2")
    with pytest.raises(StoreError, match=r"report\.json: sha256 .* differs from its manifest"):
        b.pull("prepared", "tiny")
    assert b.local("prepared", "tiny", "report.json").read_bytes() == b"v1"  # the cache kept the whole old copy
    a.upath("prepared", "tiny", "report.json").unlink()
    with pytest.raises(StoreError, match="listed in the manifest of 'prepared/tiny' but missing"):
        b.pull("prepared", "tiny")
    # synced(): pushes only when the block succeeds.
    with pytest.raises(RuntimeError), a.synced("prepared", "other", pull=False) as out:
        _write(out, {"half.bin": b"h"})
        raise RuntimeError("stage failed")
    assert not a.upath("prepared", "other").exists()
    with a.synced("prepared", "other", pull=False) as out:
        _write(out, {"whole.bin": b"w"})
    assert b.pull("prepared", "other", "whole.bin").read_bytes() == b"w"
    with pytest.raises(ValueError, match="'..'"):
        a.pull("..", "etc")
