"""xembody's own files inside each LeRobot dataset, beside LeRobot's.

``meta/xembody_episodes.jsonl`` holds per-episode provenance (source file and its sha256,
instruction, embodiment descriptor, recorded camera calibration, sync counts, flags); ``meta/xembody_labels.jsonl`` holds the
ground-truth labels, kept apart from anything a model reads. One JSON object per line, one line
per episode, in episode order.
"""

from __future__ import annotations

import json
from pathlib import Path

from assets.episodes.features import camera_key
from assets.episodes.sync import SyncedEpisode

EPISODES_FILE = "meta/xembody_episodes.jsonl"
LABELS_FILE = "meta/xembody_labels.jsonl"


def episode_record(ep: SyncedEpisode, episode_index: int, robot: str) -> dict:
    """The provenance line of one written episode. ``calibration`` maps the dataset's camera feature
    keys (``observation.images.<cam>``) to the calibration the source recorded
    (``RawEpisode.calibration``: width, height, K, X_BC in the robot base frame, ...)."""
    raw = ep.raw
    return {
        "episode_index": episode_index,
        "episode_key": raw.episode_key,
        "source": str(raw.source),
        "source_sha256": raw.source_sha256,
        "robot": robot,
        "instruction": raw.instruction,
        "control_rate_hz": raw.control_rate_hz,
        "action_convention": raw.action_convention,
        "embodiment": raw.embodiment,
        "calibration": {camera_key(cam): cal for cam, cal in sorted(raw.calibration.items())},
        "counts": ep.counts,
        "flags": ep.flags,
        "reader_notes": raw.problems,
    }


def label_record(ep: SyncedEpisode, episode_index: int) -> dict:
    """The ground-truth label line of one written episode."""
    return {"episode_index": episode_index, "episode_key": ep.raw.episode_key, "labels": ep.raw.labels}


class SidecarLines:
    """Both files' lines, collected episode by episode and written once the dataset is complete."""

    def __init__(self) -> None:
        self.episodes: list[str] = []
        self.labels: list[str] = []

    def __len__(self) -> int:
        return len(self.episodes)

    def add(self, ep: SyncedEpisode, episode_index: int, robot: str) -> None:
        self.episodes.append(json.dumps(episode_record(ep, episode_index, robot), sort_keys=True))
        self.labels.append(json.dumps(label_record(ep, episode_index), sort_keys=True))

    def write(self, dataset_dir: Path) -> None:
        (Path(dataset_dir) / EPISODES_FILE).write_text("\n".join(self.episodes) + "\n")
        (Path(dataset_dir) / LABELS_FILE).write_text("\n".join(self.labels) + "\n")


def _read_lines(path: Path) -> list[dict]:
    out = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError as exc:
                raise ValueError(f"{path}: line {n} is not JSON ({exc})") from exc
    return out


def read_episode_meta(dataset_dir: Path) -> list[dict]:
    """The provenance lines of a dataset written by this package, in episode order."""
    return _read_lines(Path(dataset_dir) / EPISODES_FILE)


def read_episode_labels(dataset_dir: Path) -> dict[int, dict]:
    """episode_index -> ground-truth labels; empty if the dataset has no labels file."""
    p = Path(dataset_dir) / LABELS_FILE
    return {d["episode_index"]: d.get("labels") or {} for d in _read_lines(p)} if p.is_file() else {}
