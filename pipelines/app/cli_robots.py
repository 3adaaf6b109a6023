"""``xembody robots``: list the embodiment registry; ``xembody robots check FILE``: try a robots file in Drake."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

CHECK_IMAGE_SIZE = (480, 360)  # width, height of the image ``robots check`` renders


def list_robots(names: list[str], as_json: bool) -> list[str]:
    """One line per robot (name, where it is defined, the descriptor's prompt), or its descriptor JSON."""
    from sim_eval.robots.descriptor import descriptor_for
    from sim_eval.robots.registry import get_spec, robot_names

    out = []
    for name in names or robot_names():
        spec = get_spec(name)
        d = descriptor_for(name)
        where = "built-in" if spec.builtin else spec.defined_in
        out.append(d.to_json() if as_json else f"{name:14s} {d.to_prompt()}  [{where}]")
    return out


def render_home(name: str, out: Path) -> Path:
    """A colour image of ``name`` at its home configuration from its camera, written as PNG."""
    import cv2

    from sim_eval.render import on_render_thread, robot_renderer
    from sim_eval.robots.descriptor import intrinsics, look_at
    from sim_eval.robots.plant import load_robot
    from sim_eval.robots.registry import get_spec

    spec, robot = get_spec(name), load_robot(name)
    w, h = CHECK_IMAGE_SIZE
    k = intrinsics(spec.camera)
    scale = w / spec.camera.width
    K = np.array([[k["fx"] * scale, 0, w / 2], [0, k["fy"] * scale, h / 2], [0, 0, 1]])
    X_BC = look_at(np.array(spec.camera.eye), np.array(spec.camera.target))
    rgb = on_render_thread(lambda: robot_renderer(name).color(robot.home, 1.0, X_BC, w, h, K))
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    return out


def check_file(path: Path, out_dir: Path) -> list[dict]:
    """Load every robot of a robots file into Drake: its descriptor summary and a rendered image."""
    from sim_eval.robots.descriptor import descriptor_for
    from sim_eval.robots.plant import load_robot
    from sim_eval.robots.registry import extra_robots, get_spec

    results = []
    with extra_robots(path) as names:
        for name in names:
            spec, robot, d = get_spec(name), load_robot(name), descriptor_for(name)
            image = render_home(name, out_dir / f"{name}.png")
            results.append(
                {
                    "robot": name,
                    "file": spec.defined_in,
                    "dof": d.dof,
                    "joints": d.joint_names,
                    "lower": d.joint_lower,
                    "upper": d.joint_upper,
                    "velocity": d.joint_velocity,
                    "home_q": [round(float(v), 6) for v in robot.home],
                    "tool_at_home": [round(float(v), 4) for v in robot.fk_position(robot.home)],
                    "workspace": d.workspace,
                    "prompt": d.to_prompt(),
                    "image": str(image),
                }
            )
    return results


def format_check(r: dict) -> str:
    ws = r["workspace"]
    lines = [f"{r['robot']} ({r['file']}): {r['prompt']}"]
    for j, lo, hi, v in zip(r["joints"], r["lower"], r["upper"], r["velocity"], strict=True):
        lines.append(f"  {j:20s} [{lo:+.3f}, {hi:+.3f}] rad, {v:.2f} rad/s")
    lines.append(f"  home {r['home_q']} -> tool point {r['tool_at_home']} m")
    lines.append(
        f"  workspace ({ws['samples']} Monte Carlo FK samples, seed {ws['seed']}): lower {ws['lower']} "
        f"upper {ws['upper']} m, reach {ws['reach']:.3f} m (horizontal p5 {ws['p5_reach']:.3f}, "
        f"p95 {ws['p95_reach']:.3f})"
    )
    lines.append(f"  image: {r['image']}")
    return "\n".join(lines)


def cmd_robots(args: argparse.Namespace) -> int:
    names = list(args.names)
    if names[:1] == ["check"]:
        if len(names) != 2:
            raise ValueError("usage: xembody robots check FILE [--out DIR]")
        results = check_file(Path(names[1]), Path(args.out))
        print(json.dumps(results, indent=1) if args.json else "\n".join(format_check(r) for r in results))
        return 0
    print("\n".join(list_robots(names, args.json)))
    return 0


def add_commands(sub) -> None:
    r = sub.add_parser(
        "robots",
        help="list the embodiment registry; `robots check FILE` loads a robots file's robots into Drake",
        description="xembody robots [NAME ...]: the registered robots (built-in and from robots files). "
        "xembody robots check FILE: load every robot of FILE into Drake, print its descriptor and render it.",
    )
    r.add_argument("names", nargs="*", help="robot names, or `check FILE`")
    r.add_argument("--json", action="store_true")
    r.add_argument("--out", default="reports/robots", help="folder for the images of `robots check`")
    r.set_defaults(func=cmd_robots)
