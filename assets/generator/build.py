"""Generate a profile of the built-in dataset to disk: MCAP files, labels and a manifest per robot.

Layout::

    OUT/<profile>/<robot>/<episode_id>.mcap
    OUT/<profile>/<robot>/labels.jsonl      ground truth, one line per episode (never a model input)
    OUT/<profile>/<robot>/manifest.json     fingerprint, per-file sha256, counts

A robot folder whose manifest fingerprint matches and whose files hash as recorded is not
regenerated, so re-running is cheap and idempotent. Every file is written atomically.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import time
from collections import Counter
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

from assets.core.files import atomic_write_bytes, sha256_bytes, sha256_file
from assets.generator.generator import GENERATOR_VERSION, episode_to_mcap, generate_episode
from assets.generator.profiles import Profile
from sim_eval.robots.registry import get_spec

Progress = Callable[[str], None]


@dataclass
class RobotResult:
    robot: str
    profile: str
    fingerprint: str
    episodes: int
    frames: int
    ticks: int
    files: list[str]
    by_task: dict[str, int]
    by_defect: dict[str, int]
    successes: int
    skipped: bool
    seconds: float
    render_seconds: float

    def to_dict(self) -> dict:
        return asdict(self)


def robot_dir(out_dir: Path, profile: Profile, robot: str) -> Path:
    return Path(out_dir) / profile.name / robot


def _up_to_date(folder: Path, fingerprint: str) -> dict | None:
    mf = folder / "manifest.json"
    if not mf.is_file():
        return None
    try:
        manifest = json.loads(mf.read_text())
    except json.JSONDecodeError:
        return None
    if manifest.get("fingerprint") != fingerprint:
        return None
    for e in manifest.get("episodes", []):
        p = folder / e["file"]
        if not p.is_file() or p.stat().st_size != e["bytes"] or sha256_file(p) != e["sha256"]:
            return None
    return manifest


def verify_manifest(folder: Path) -> tuple[int, list[str]]:
    """(files checked, problems) for a robot folder: missing manifest, missing or altered files."""
    mf = Path(folder) / "manifest.json"
    if not mf.is_file():
        return 0, [f"{folder}: no manifest.json"]
    try:
        episodes = json.loads(mf.read_text())["episodes"]
    except (json.JSONDecodeError, KeyError) as exc:
        return 0, [f"{mf}: unreadable manifest ({exc})"]
    bad = []
    for e in episodes:
        p = mf.parent / e["file"]
        if not p.is_file():
            bad.append(f"{e['file']}: missing")
        elif sha256_file(p) != e["sha256"]:
            bad.append(f"{e['file']}: sha256 differs from the manifest")
    return len(episodes), bad


def generate_robot(profile: Profile, robot: str, out_dir: Path, progress: Progress | None = None,
                   force: bool = False) -> RobotResult:
    """Generate (or confirm up to date) every episode of ``profile`` for one robot."""
    get_spec(robot)
    if robot not in profile.robots:
        raise ValueError(f"robot '{robot}' is not part of profile '{profile.name}' ({', '.join(profile.robots)})")
    folder = robot_dir(out_dir, profile, robot)
    fp = profile.fingerprint(GENERATOR_VERSION)
    t0 = time.perf_counter()
    manifest = None if force else _up_to_date(folder, fp)
    if manifest is not None:
        if progress:
            progress(f"{robot}: {len(manifest['episodes'])} episodes up to date ({fp})")
        return RobotResult(**{**manifest["summary"], "skipped": True, "seconds": time.perf_counter() - t0})

    folder.mkdir(parents=True, exist_ok=True)
    entries, label_lines = [], []
    by_task, by_defect = Counter(), Counter()
    frames = ticks = successes = 0
    render_s = 0.0
    for family in profile.families:
        for i in range(profile.episodes_per_pair):
            ep = generate_episode(robot, family, i, profile)
            render_s += ep.render_seconds
            data = episode_to_mcap(ep, profile)
            name = f"{ep.episode_id}.mcap"
            atomic_write_bytes(folder / name, data)
            entries.append({"episode_id": ep.episode_id, "file": name, "sha256": sha256_bytes(data),
                            "bytes": len(data), "task_family": family})
            label_lines.append(json.dumps(asdict(ep.labels), sort_keys=True))
            by_task[family] += 1
            by_defect.update(ep.labels.defects or ["none"])
            frames += len(ep.frames)
            ticks += len(ep.t)
            successes += int(ep.labels.success)
            if progress:
                progress(f"{robot}: {ep.episode_id} ({len(ep.frames)} frames, defects: "
                         f"{','.join(ep.labels.defects) or 'none'})")
    atomic_write_bytes(folder / "labels.jsonl", ("\n".join(label_lines) + "\n").encode())
    summary = dict(robot=robot, profile=profile.name, fingerprint=fp, episodes=len(entries), frames=frames,
                   ticks=ticks, files=[e["file"] for e in entries], by_task=dict(by_task),
                   by_defect=dict(sorted(by_defect.items())), successes=successes, render_seconds=round(render_s, 3))
    # Stale files of an older fingerprint would be read as data: remove them.
    keep = {e["file"] for e in entries} | {"labels.jsonl", "manifest.json"}
    for p in folder.glob("*.mcap"):
        if p.name not in keep:
            p.unlink()
    atomic_write_bytes(folder / "manifest.json", json.dumps(
        {"fingerprint": fp, "generator_version": GENERATOR_VERSION, "profile": asdict(profile),
         "episodes": entries, "summary": summary}, indent=1, sort_keys=True).encode())
    return RobotResult(**summary, skipped=False, seconds=time.perf_counter() - t0)


def _worker(args) -> dict:
    profile, robot, out_dir, force = args
    return generate_robot(profile, robot, Path(out_dir), None, force).to_dict()


def generate_profile(profile: Profile, out_dir: Path, robots: Iterable[str] | None = None, workers: int = 1,
                     progress: Progress | None = None, force: bool = False) -> list[RobotResult]:
    """Generate a whole profile; robots run in parallel processes when ``workers > 1``."""
    robots = list(robots or profile.robots)
    for r in robots:
        get_spec(r)
    if workers <= 1 or len(robots) == 1:
        return [generate_robot(profile, r, out_dir, progress, force) for r in robots]
    results = []
    ctx = mp.get_context("spawn")  # Drake and VTK state must not be forked
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        for res in pool.map(_worker, [(profile, r, str(out_dir), force) for r in robots]):
            rr = RobotResult(**res)
            if progress:
                progress(f"{rr.robot}: {rr.episodes} episodes, {rr.frames} frames in {rr.seconds:.1f}s"
                         f"{' (up to date)' if rr.skipped else ''}")
            results.append(rr)
    return results
