"""The query engine: plan, then load -> decode -> infer through bounded queues.

* **plan**: metadata predicates decide first; a rejected episode costs no read and no call.
* **load** (one thread): the episode's joint state at the sampled ticks and the ids of the
  sampled frames (no decoding), hashed into the episode's content hash.
* **decode** (one thread): only the sampled frames, by seeking in the episode's AV1 stream; the
  tool point (Drake FK of the recorded joint state, projected with the recorded calibration);
  the overlay drawn for conditions that use it; the deterministic calibration residual.
* **infer** (``concurrency`` threads): one request per condition, answered from the cache or by
  the backend; a backend error is recorded against the episode and condition.

The queues hold at most ``queue_size`` episodes each, so memory does not grow with the dataset.
"""

from __future__ import annotations

import hashlib
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from assets.core.feature_keys import OBS_STATE
from assets.curation.backend import Backend, BackendError, JudgeRequest
from assets.curation.cache import AnswerCache, answer_key
from assets.curation.queries import Condition, Query
from assets.curation.sampling import layout_images, sample_ticks
from assets.episodes.frame_reader import camera_keys, feature_names, frame_ids, read_episode_columns, read_tick_frames
from assets.episodes.sidecars import read_episode_meta

GRIPPER = "observation.gripper"
_DONE = object()


def residual(robot: str, frames: list[np.ndarray], q: np.ndarray, gripper: np.ndarray, calibration: dict):
    """The deterministic calibration residual of sampled frames (``assets/curation/calibration.py``)."""
    from assets.curation.calibration import calibration_residual
    from assets.curation.overlay import Calibration

    cal = Calibration.from_record(calibration)
    from sim_eval.render import on_render_thread

    return on_render_thread(calibration_residual, robot, frames, q, gripper, cal)


@dataclass(frozen=True)
class EpisodeRef:
    """What the engine needs to know of one episode before reading it."""

    uid: str  # <robot>/<episode_key>
    robot: str
    dataset_dir: Path
    episode_index: int
    instruction: str
    n_ticks: int
    source_sha256: str
    flags: tuple[str, ...] = ()
    calibration: dict | None = None  # {"K", "X_BC", "width", "height", "source"} of the first camera
    reach_m: float | None = None


def _nominal_calibration(embodiment: dict | None) -> dict | None:
    if not embodiment or "camera_intrinsics" not in embodiment or "camera_extrinsics" not in embodiment:
        return None
    k = embodiment["camera_intrinsics"]
    K = [[k["fx"], 0.0, k["cx"]], [0.0, k["fy"], k["cy"]], [0.0, 0.0, 1.0]]
    return {
        "K": K,
        "X_BC": list(embodiment["camera_extrinsics"]),
        "width": int(k["width"]),
        "height": int(k["height"]),
        "source": "embodiment_nominal",
    }


def list_episodes(dataset_dirs: list[Path]) -> list[EpisodeRef]:
    """Every episode of the given LeRobot datasets (written by this package), in dataset order.

    The calibration is the one the recording carries (``calibration`` in the provenance sidecar,
    first camera); an episode without one falls back to its embodiment's nominal camera, and says so."""
    out: list[EpisodeRef] = []
    for d in dataset_dirs:
        d = Path(d)
        keys = camera_keys(d)
        for m in read_episode_meta(d):
            cal = m.get("calibration") or {}
            rec = cal.get(keys[0]) if keys and isinstance(cal, dict) else None
            if rec is None and isinstance(cal, dict) and cal:
                rec = next(iter(cal.values()))
            emb = m.get("embodiment") or {}
            out.append(
                EpisodeRef(
                    uid=f"{m['robot']}/{m['episode_key']}",
                    robot=m["robot"],
                    dataset_dir=d,
                    episode_index=int(m["episode_index"]),
                    instruction=m.get("instruction", ""),
                    n_ticks=int(m["counts"]["ticks"]),
                    source_sha256=m.get("source_sha256", ""),
                    flags=tuple(m.get("flags") or ()),
                    calibration=rec or _nominal_calibration(emb),
                    reach_m=(emb.get("workspace") or {}).get("p95_reach"),
                )
            )
    return out


@dataclass(frozen=True)
class EngineConfig:
    frames: int = 6
    layout: str = "tile"
    concurrency: int = 2
    queue_size: int = 4
    # Calibration residual above which the calibration is wrong. The curation stage uses the value
    # chosen on its labelled share; this default (about the 0.053 chosen on `small`'s share) applies only
    # where a share holds a single calibration class (docs/curation.md).
    residual_threshold: float = 0.05
    annotate_deterministic: bool = False  # also ask the backend where a deterministic verdict decides


@dataclass
class EpisodeAnswers:
    uid: str
    ticks: list[int] = field(default_factory=list)
    content_hash: str = ""
    values: dict[str, float] = field(default_factory=dict)
    texts: dict[str, str] = field(default_factory=dict)
    errors: dict[str, str] = field(default_factory=dict)
    rejected: str | None = None  # the predicate's reason
    residual: float | None = None


@dataclass
class RunStats:
    episodes: int = 0
    backend_calls: int = 0
    cache_hits: int = 0
    errors: int = 0
    seconds: dict[str, float] = field(default_factory=lambda: {"load": 0.0, "decode": 0.0, "infer": 0.0})
    wall_s: float = 0.0
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def add(self, stage: str, seconds: float, **counts: int) -> None:
        with self._lock:
            self.seconds[stage] += seconds
            for k, v in counts.items():
                setattr(self, k, getattr(self, k) + v)


@dataclass
class LoadedEpisode:
    ref: EpisodeRef
    ticks: np.ndarray
    q: np.ndarray
    gripper: np.ndarray
    content_hash: str
    answers: EpisodeAnswers


@dataclass
class DecodedEpisode:
    loaded: LoadedEpisode
    requests: list[tuple[Condition, JudgeRequest]]


def load_stage(ref: EpisodeRef, cfg: EngineConfig) -> LoadedEpisode:
    ticks = sample_ticks(ref.n_ticks, cfg.frames)
    # A dataset without a separate gripper column (e.g. a humanoid's hands in its state) reads NaN: open.
    names = [OBS_STATE] + ([GRIPPER] if GRIPPER in feature_names(ref.dataset_dir) else [])
    cols = read_episode_columns(ref.dataset_dir, ref.episode_index, names)
    ids = frame_ids(ref.dataset_dir, ref.episode_index, ticks)
    h = hashlib.sha256("|".join([ref.source_sha256, *ids]).encode()).hexdigest()
    ans = EpisodeAnswers(ref.uid, ticks.tolist(), h)
    gripper = cols[GRIPPER][ticks, 0] if GRIPPER in cols else np.full(len(ticks), np.nan)
    return LoadedEpisode(ref, ticks, cols[OBS_STATE][ticks], gripper, h, ans)


def _tool_pixels(ref: EpisodeRef, q: np.ndarray) -> list[list[float]] | None:
    if ref.calibration is None:
        return None
    from assets.curation.overlay import Calibration, project, tool_points

    uv, front = project(Calibration.from_record(ref.calibration), tool_points(ref.robot, q))
    return [[round(float(u), 2), round(float(v), 2)] if ok else None for (u, v), ok in zip(uv, front)]


def decode_stage(
    item: LoadedEpisode, query: Query, cfg: EngineConfig, frames: list[np.ndarray] | None = None
) -> DecodedEpisode:
    """The requests of one loaded episode; ``frames`` (its sampled frames, already decoded) spare a
    second decode where a caller builds requests for several layouts."""
    ref = item.ref
    if frames is None:
        frames = read_tick_frames(ref.dataset_dir, ref.episode_index, item.ticks)
    tool_px = _tool_pixels(ref, item.q)
    ctx = {
        "robot": ref.robot,
        "ticks": item.ticks.tolist(),
        "calibration": {k: ref.calibration[k] for k in ("K", "X_BC", "width", "height")} if ref.calibration else None,
        "reach_m": ref.reach_m,
        "tool_px": tool_px,
        "joints": np.round(item.q, 5).tolist(),  # the recorded joint state at the sampled ticks
        "gripper": np.round(item.gripper, 5).tolist(),
    }
    requests = []
    for cond in query.conditions:
        if cond.deterministic == "calibration_residual":
            if ref.calibration is None:
                item.answers.errors[cond.name] = "no_calibration: the recording carries no camera calibration"
                continue
            res = residual(ref.robot, frames, item.q, item.gripper, ref.calibration)
            item.answers.residual = float(res.score)
            ok = res.score <= cfg.residual_threshold
            item.answers.values[cond.name] = 1.0 if ok else 0.0
            item.answers.texts[cond.name] = (
                f"deterministic: calibration residual {res.score:.3f} {'<=' if ok else '>'} {cfg.residual_threshold}"
            )
            if not cfg.annotate_deterministic:
                continue
        shown = frames
        if cond.overlay and tool_px is not None:
            from assets.curation.overlay import draw_overlay

            shown = [draw_overlay(f, np.array([p])) if p else f for f, p in zip(frames, tool_px)]
        images, lay = layout_images(shown, cfg.layout)
        requests.append(
            (cond, JudgeRequest(cond.question, cond.kind, ref.instruction, cfg.layout, images, {**ctx, **lay}))
        )
    return DecodedEpisode(item, requests)


def infer_stage(item: DecodedEpisode, backend: Backend, cache: AnswerCache, stats: RunStats) -> None:
    ans = item.loaded.answers
    for cond, req in item.requests:
        annotation = cond.name in ans.values  # a deterministic verdict already decided
        key = answer_key(item.loaded.content_hash, ans.ticks, req.prompt(), backend.name, backend.model, req.layout)
        hit = cache.get(key)
        t0 = time.perf_counter()
        if hit is None:
            try:
                a = backend.answer(req)
            except BackendError as exc:
                ans.errors[cond.name] = f"{exc.kind}: {exc}"
                stats.add("infer", time.perf_counter() - t0, backend_calls=1, errors=1)
                continue
            hit = (float(a.value), a.text)
            cache.put(key, *hit)
            stats.add("infer", time.perf_counter() - t0, backend_calls=1)
        else:
            stats.add("infer", 0.0, cache_hits=1)
        if annotation:
            ans.texts[f"{cond.name}/model"] = f"{hit[1]} (value {hit[0]:.2f}; annotation only)"
        else:
            ans.values[cond.name], ans.texts[cond.name] = hit


def run_query(
    episodes: list[EpisodeRef],
    query: Query,
    backend: Backend,
    cfg: EngineConfig | None = None,
    cache: AnswerCache | None = None,
    progress: Callable[[EpisodeAnswers], None] | None = None,
) -> tuple[list[EpisodeAnswers], RunStats]:
    """Answers of every episode (input order) and the run's counters. Never raises for one bad
    episode: a read, decode or backend failure is recorded in that episode's ``errors``."""
    cfg = EngineConfig() if cfg is None else cfg
    cache = AnswerCache(None) if cache is None else cache  # an empty cache is falsy (len 0): test for None
    stats = RunStats()
    t_start = time.perf_counter()
    results: dict[str, EpisodeAnswers] = {}
    lock = threading.Lock()

    def finish(ans: EpisodeAnswers) -> None:
        with lock:
            results[ans.uid] = ans
            stats.episodes += 1
        if progress is not None:
            progress(ans)

    todo = []
    for ref in episodes:
        why = query.predicate.reject_reason(ref.robot, ref.instruction, ref.n_ticks, list(ref.flags))
        if why is None:
            todo.append(ref)
        else:
            finish(EpisodeAnswers(ref.uid, rejected=why))
    q_loaded: queue.Queue = queue.Queue(cfg.queue_size)
    q_decoded: queue.Queue = queue.Queue(cfg.queue_size)

    def fail(uid: str, stage: str, exc: Exception) -> None:
        ans = EpisodeAnswers(uid, errors={c.name: f"{stage}_error: {exc}" for c in query.conditions})
        stats.add(stage, 0.0, errors=1)
        finish(ans)

    def loader() -> None:
        for ref in todo:
            t0 = time.perf_counter()
            try:
                item = load_stage(ref, cfg)
            except Exception as exc:  # any unreadable episode is recorded, the run goes on
                fail(ref.uid, "load", exc)
                continue
            stats.add("load", time.perf_counter() - t0)
            q_loaded.put(item)
        q_loaded.put(_DONE)

    def decoder() -> None:
        while (item := q_loaded.get()) is not _DONE:
            t0 = time.perf_counter()
            try:
                dec = decode_stage(item, query, cfg)
            except Exception as exc:
                fail(item.ref.uid, "decode", exc)
                continue
            stats.add("decode", time.perf_counter() - t0)
            q_decoded.put(dec)
        for _ in range(cfg.concurrency):
            q_decoded.put(_DONE)

    def inferer() -> None:
        while (item := q_decoded.get()) is not _DONE:
            try:
                infer_stage(item, backend, cache, stats)
            except Exception as exc:  # a backend bug must not stop the run
                item.loaded.answers.errors.setdefault("_engine", f"infer_error: {exc}")
            finish(item.loaded.answers)

    threads = [
        threading.Thread(target=loader, name="curation-load"),
        threading.Thread(target=decoder, name="curation-decode"),
    ]
    threads += [threading.Thread(target=inferer, name=f"curation-infer-{i}") for i in range(max(1, cfg.concurrency))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    stats.wall_s = time.perf_counter() - t_start
    return [results[r.uid] for r in episodes], stats
