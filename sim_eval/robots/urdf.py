"""URDF preparation for Drake: resolve ``package://`` URIs, convert meshes, drop world links.

The result is a URDF string that Drake parses with no package map and no network access.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

from sim_eval.robots.meshes import convert_mesh


class URDFError(RuntimeError):
    """A robot description is malformed or references missing files; names the file."""


def resolve_uri(uri: str, urdf_path: Path, packages: dict[str, Path]) -> Path:
    if uri.startswith("package://"):
        pkg, _, rest = uri[len("package://") :].partition("/")
        if pkg not in packages:
            raise URDFError(f"{urdf_path}: unknown package '{pkg}' in mesh URI {uri}")
        return packages[pkg] / rest
    if uri.startswith("file://"):
        return Path(uri[len("file://") :])
    p = Path(uri)
    return p if p.is_absolute() else (urdf_path.parent / p)


def prepare_urdf(
    urdf_path: Path,
    packages: dict[str, Path],
    link_color: tuple[float, float, float, float] | None = None,
) -> str:
    """Return a self-contained URDF string for Drake (meshes as cached OBJ files)."""
    try:
        root = ET.parse(urdf_path).getroot()
    except (ET.ParseError, OSError) as exc:
        raise URDFError(f"{urdf_path}: cannot parse URDF ({exc})") from exc

    # A link called "world" makes Drake weld the model itself; we weld it where the scene wants.
    world_links = [lk for lk in root.findall("link") if lk.get("name") == "world"]
    for lk in world_links:
        root.remove(lk)
    for j in list(root.findall("joint")):
        parent = j.find("parent")
        if parent is not None and parent.get("link") == "world":
            root.remove(j)
    for tag in ("gazebo", "transmission", "ros2_control"):
        for el in list(root.findall(tag)):
            root.remove(el)

    for link in root.findall("link"):
        for role in ("visual", "collision"):
            for geom_parent in link.findall(role):
                geom = geom_parent.find("geometry")
                mesh = geom.find("mesh") if geom is not None else None
                if mesh is None:
                    continue
                src = resolve_uri(mesh.get("filename", ""), urdf_path, packages)
                scale = tuple(float(s) for s in mesh.get("scale", "1 1 1").split())
                out = convert_mesh(src, role, scale=scale)  # type: ignore[arg-type]
                mesh.set("filename", out.resolve().as_uri())
                if "scale" in mesh.attrib:
                    del mesh.attrib["scale"]
            if link_color is not None:
                for vis in link.findall("visual"):
                    for m in vis.findall("material"):
                        vis.remove(m)
                    mat = ET.SubElement(vis, "material", name=f"xembody_{link.get('name')}")
                    ET.SubElement(mat, "color", rgba=" ".join(f"{c:g}" for c in link_color))
    # Other file references (material textures) are resolved the same way, so Drake needs no package map.
    for el in root.iter():
        ref = el.get("filename", "")
        if ref.startswith(("package://", "file://")) or (ref and el.tag != "mesh" and not ref.startswith("/")):
            if el.tag != "mesh":
                el.set("filename", resolve_uri(ref, urdf_path, packages).resolve().as_uri())
    return ET.tostring(root, encoding="unicode")
