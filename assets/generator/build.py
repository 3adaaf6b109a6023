"""Generate a profile of the built-in dataset to disk: MCAP files, labels and a manifest per robot.

Layout::

    OUT/<profile>/<robot>/<episode_id>.mcap
    OUT/<profile>/<robot>/labels.jsonl      ground truth, one line per episode (never a model input)
    OUT/<profile>/<robot>/manifest.json     fingerprint, per-file sha256, counts
    OUT/<profile>/<robot>/timings.json      wall and render seconds of the run that wrote the folder

Everything but ``timings.json`` is reproducible: the same profile and seed give byte-identical
MCAP files, labels and manifests, wherever and however fast they are generated. A robot folder
whose manifest fingerprint matches and whose files hash as recorded is not regenerated, so
re-running is cheap and idempotent. Every file is written atomically.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import time
from collections import Counter
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, fields
from pathlib import Path

from assets.core.files import atomic_write_bytes, sha256_bytes, sha256_file
from assets.generator.generator import GENERATOR_VERSION, episode_to_mcap, generate_episode
from assets.generator.profiles import Profile
from sim_eval.robots.registry import get_spec

Progress = Callable[[str], None]
MANIFEST_FILE = "manifest.json"
TIMINGS_FILE = "timings.json"  # not part of the manifest: timings differ from run to run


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
    seconds: float  # this call, up-to-date checks included
    render_seconds: float  # rendering frames, as recorded in timings.json when the folder was up to date

    def to_dict(self) -> dict:
        return asdict(self)


_SUMMARY_FIELDS = {f.name for f in fields(RobotResult)} - {"skipped", "seconds", "render_seconds"}


def robot_dir(out_dir: Path, profile: Profile, robot: str) -> Path:
    return Path(out_dir) / profile.name / robot


def _up_to_date(folder: Path, fingerprint: str) -> dict | None:
    mf = folder / MANIFEST_FILE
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
    mf = Path(folder) / MANIFEST_FILE
    if not mf.is_file():
        return 0, [f"{folder}: no {MANIFEST_FILE}"]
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


def _recorded_render_seconds(folder: Path, manifest: dict) -> float:
    """Render seconds of the run that wrote an up-to-date folder: from timings.json, or from the
    summary of a manifest written before timings had their own file; 0.0 when neither has them."""
    try:
        return float(json.loads((folder / TIMINGS_FILE).read_text())["render_seconds"])
    except (OSError, ValueError, KeyError, TypeError):
        return float(manifest.get("summary", {}).get("render_seconds", 0.0))


@dataclass
class _Generated:
    """The episodes of one robot as written: manifest entries, label lines and counts."""

    entries: list[dict]
    label_lines: list[str]
    by_task: Counter
    by_defect: Counter
    frames: int = 0
    ticks: int = 0
    successes: int = 0
    render_seconds: float = 0.0


def _write_episodes(profile: Profile, robot: str, folder: Path, progress: Progress | None) -> _Generated:
    """Generate and write every episode of ``profile`` for ``robot`` into ``folder``."""
    out = _Generated([], [], Counter(), Counter())
    for family in profile.families:
        for i in range(profile.episodes_per_pair):
            ep = generate_episode(robot, family, i, profile)
            out.render_seconds += ep.render_seconds
            data = episode_to_mcap(ep, profile)
            name = f"{ep.episode_id}.mcap"
            atomic_write_bytes(folder / name, data)
            out.entries.append(
                {
                    "episode_id": ep.episode_id,
                    "file": name,
                    "sha256": sha256_bytes(data),
                    "bytes": len(data),
                    "task_family": family,
                }
            )
            out.label_lines.append(json.dumps(asdict(ep.labels), sort_keys=True))
            out.by_task[family] += 1
            out.by_defect.update(ep.labels.defects or ["none"])
            out.frames += len(ep.frames)
            out.ticks += len(ep.t)
            out.successes += int(ep.labels.success)
            if progress:
                progress(
                    f"{robot}: {ep.episode_id} ({len(ep.frames)} frames, defects: "
                    f"{','.join(ep.labels.defects) or 'none'})"
                )
    return out


def generate_robot(
    profile: Profile, robot: str, out_dir: Path, progress: Progress | None = None, force: bool = False
) -> RobotResult:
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
        summary = {k: v for k, v in manifest["summary"].items() if k in _SUMMARY_FIELDS}
        return RobotResult(
            **summary,
            skipped=True,
            seconds=time.perf_counter() - t0,
            render_seconds=_recorded_render_seconds(folder, manifest),
        )

    folder.mkdir(parents=True, exist_ok=True)
    gen = _write_episodes(profile, robot, folder, progress)
    atomic_write_bytes(folder / "labels.jsonl", ("\n".join(gen.label_lines) + "\n").encode())
    summary = dict(
        robot=robot,
        profile=profile.name,
        fingerprint=fp,
        episodes=len(gen.entries),
        frames=gen.frames,
        ticks=gen.ticks,
        files=[e["file"] for e in gen.entries],
        by_task=dict(gen.by_task),
        by_defect=dict(sorted(gen.by_defect.items())),
        successes=gen.successes,
    )
    # Stale files of an older fingerprint would be read as data: remove them.
    keep = {e["file"] for e in gen.entries}
    for p in folder.glob("*.mcap"):
        if p.name not in keep:
            p.unlink()
    atomic_write_bytes(
        folder / MANIFEST_FILE,
        json.dumps(
            {
                "fingerprint": fp,
                "generator_version": GENERATOR_VERSION,
                "profile": asdict(profile),
                "episodes": gen.entries,
                "summary": summary,
            },
            indent=1,
            sort_keys=True,
        ).encode(),
    )
    seconds = time.perf_counter() - t0
    render_seconds = round(gen.render_seconds, 3)
    atomic_write_bytes(
        folder / TIMINGS_FILE,
        json.dumps({"seconds": round(seconds, 3), "render_seconds": render_seconds}, indent=1, sort_keys=True).encode(),
    )
    return RobotResult(**summary, skipped=False, seconds=seconds, render_seconds=render_seconds)


def _worker(args) -> dict:
    profile, robot, out_dir, force = args
    return generate_robot(profile, robot, Path(out_dir), None, force).to_dict()


def generate_profile(
    profile: Profile,
    out_dir: Path,
    robots: Iterable[str] | None = None,
    workers: int = 1,
    progress: Progress | None = None,
    force: bool = False,
    on_robot: Callable[[RobotResult], None] | None = None,
) -> list[RobotResult]:
    """Generate a whole profile; robots run in parallel processes when ``workers > 1``.

    ``progress`` gets text lines; ``on_robot`` gets each robot's result as soon as it is done.
    """
    robots = list(robots or profile.robots)
    for r in robots:
        get_spec(r)
    if workers <= 1 or len(robots) == 1:
        results = []
        for r in robots:
            results.append(generate_robot(profile, r, out_dir, progress, force))
            if on_robot:
                on_robot(results[-1])
        return results
    results = []
    ctx = mp.get_context("spawn")  # Drake and VTK state must not be forked
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        for res in pool.map(_worker, [(profile, r, str(out_dir), force) for r in robots]):
            rr = RobotResult(**res)
            if progress:
                progress(
                    f"{rr.robot}: {rr.episodes} episodes, {rr.frames} frames in {rr.seconds:.1f}s"
                    f"{' (up to date)' if rr.skipped else ''}"
                )
            if on_robot:
                on_robot(rr)
            results.append(rr)
    return results
