"""Mesh conversion for Drake: STL / DAE -> OBJ, cached by content hash.

Drake's SceneGraph accepts OBJ (and glTF) meshes for every role, but rejects STL collision
geometry and cannot read COLLADA. We convert with ``trimesh`` once, keyed by the sha256 of the
source bytes and the conversion parameters, so a second load costs a dictionary lookup.
Visual meshes keep every triangle (quadric decimation shredded the COLLADA meshes of the
Panda and Z1); collision meshes are replaced by their convex hull, which is what Drake uses
for mesh proximity anyway.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np

if TYPE_CHECKING:  # imported where a mesh is converted: trimesh (scipy, networkx) costs ~2.7 s per process start
    import trimesh

Role = Literal["visual", "collision"]

_CONVERTER_VERSION = "2"


class MeshConversionError(RuntimeError):
    """A robot mesh could not be read or converted; names the file."""


def default_cache_dir() -> Path:
    root = os.environ.get("XEMBODY_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME", str(Path.home() / ".cache")), "xembody"
    )
    return Path(root) / "meshes"


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _load_single_mesh(src: Path) -> trimesh.Trimesh:
    import trimesh

    try:
        loaded = trimesh.load(str(src), force="mesh", process=True)
    except Exception as exc:  # trimesh raises many types; report the file
        raise MeshConversionError(f"{src}: cannot read mesh ({type(exc).__name__}: {exc})") from exc
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise MeshConversionError(f"{src}: mesh has no triangles")
    return loaded


def convert_mesh(
    src: str | Path,
    role: Role,
    scale: tuple[float, float, float] = (1.0, 1.0, 1.0),
    cache_dir: Path | None = None,
) -> Path:
    """Return the path of an OBJ equivalent of ``src`` for the given role (cached)."""
    src = Path(src)
    if not src.is_file():
        raise MeshConversionError(f"{src}: mesh file not found")
    cache_dir = cache_dir or default_cache_dir()
    key = hashlib.sha256(f"{_sha256(src)}|{role}|{scale}|{_CONVERTER_VERSION}".encode()).hexdigest()[:32]
    out = cache_dir / f"{key}.obj"
    if out.is_file():
        return out
    mesh = _load_single_mesh(src)
    if tuple(scale) != (1.0, 1.0, 1.0):
        mesh.apply_scale(np.asarray(scale, dtype=float))
    if role == "collision":
        mesh = mesh.convex_hull
    cache_dir.mkdir(parents=True, exist_ok=True)
    import trimesh

    data = trimesh.exchange.obj.export_obj(mesh, include_normals=True, include_texture=False)
    fd, tmp = tempfile.mkstemp(dir=cache_dir, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        f.write(data)
    os.replace(tmp, out)  # atomic: concurrent loaders never see half a file
    return out
