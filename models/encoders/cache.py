"""A disk cache of frozen-encoder features keyed by content hash, and encoding through it.

One folder holds one encoder's features: ``manifest.json`` (format, encoder name, dim,
``entries`` {key: [shard, row]} and ``aliases`` {alias: key}) beside append-only shard files
``shard-<sha256>.npy`` of float32 rows. Each ``put_many`` writes one new shard, then the
manifest, both atomically (``atomic_write_bytes``), under a file lock that also merges what
another process wrote meanwhile; a crash between the two leaves an unreferenced shard, never a
manifest naming a missing one. A manifest from another encoder or dim, or one that is not
valid, raises ``FeatureCacheError`` naming the file.

Keys are content hashes: ``array_key`` is the sha256 of an array's dtype, shape and bytes, so
identical frames (a camera slower than the control rate repeats its frame) are one entry and
are encoded once. ``encode_episode_ticks`` also records each dataset frame's ``frame_ids``
(file hash and position) as an alias of its content key, so a re-run over an unchanged
dataset decodes nothing.

The manifest is rewritten whole on every write: fine for the small and tiny profiles (tens of
thousands of entries, a few writes per thousand frames); a cache of millions of frames would
want an append-only log or a database instead.
"""

from __future__ import annotations

import contextlib
import fcntl
import io
import json
import re
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from assets.core.files import atomic_write_bytes, sha256_bytes
from assets.episodes.frame_reader import camera_keys, frame_ids, read_tick_frames
from models.encoders.frozen import Encoder

MANIFEST = "manifest.json"
LOCK = ".lock"
FORMAT = 1
FLUSH_EVERY = 1024  # rows encoded between writes (an interrupted run keeps what was flushed)


class FeatureCacheError(ValueError):
    """The cache folder's manifest or shards are not what this cache expects; names the file."""


def array_key(x: np.ndarray) -> str:
    """sha256 of an array's dtype, shape and bytes."""
    x = np.ascontiguousarray(x)
    return sha256_bytes(f"{x.dtype.str}{x.shape}".encode() + x.tobytes())


def text_key(s: str) -> str:
    """sha256 of a string (UTF-8), apart from any array's key."""
    return sha256_bytes(b"text\0" + s.encode("utf-8"))


def item_key(item: np.ndarray | str) -> str:
    """The content key of a frame (``array_key``) or a text (``text_key``)."""
    return text_key(item) if isinstance(item, str) else array_key(np.asarray(item))


def cache_slug(encoder_name: str) -> str:
    """A folder name for an encoder's cache."""
    return re.sub(r"[^A-Za-z0-9@._-]+", "_", encoder_name)


class FeatureCache:
    """``(dim,)`` float32 features by key, for one encoder, persistent across processes."""

    def __init__(self, root: Path, encoder_name: str, dim: int):
        self.root, self.encoder_name, self.dim = Path(root), str(encoder_name), int(dim)
        self._entries: dict[str, tuple[str, int]] = {}
        self._aliases: dict[str, str] = {}
        self._shards: dict[str, np.ndarray] = {}
        self._synced: tuple | None = None  # stat of the manifest we last read or wrote
        self.last_hits = self.last_misses = 0  # of the last get_many, encode_cached or encode_episode_ticks
        self.rows_written = 0  # by this object, over its life
        self._sync()

    @classmethod
    def for_encoder(cls, base: Path, encoder: Encoder) -> FeatureCache:
        """The cache of ``encoder`` in its own folder under ``base``."""
        return cls(Path(base) / cache_slug(encoder.name), encoder.name, encoder.dim)

    @property
    def manifest_path(self) -> Path:
        return self.root / MANIFEST

    def __len__(self) -> int:
        """Distinct features stored (aliases not counted)."""
        return len(self._entries)

    def __contains__(self, key: str) -> bool:
        return self._resolve(key) is not None

    # -- manifest --------------------------------------------------------------------------

    def _stat(self) -> tuple | None:
        try:
            st = self.manifest_path.stat()
        except FileNotFoundError:
            return None
        return (st.st_ino, st.st_size, st.st_mtime_ns)

    def _sync(self) -> None:
        """Merge the manifest on disk into memory if it changed since we last saw it."""
        stat = self._stat()
        if stat is None or stat == self._synced:
            return
        entries, aliases = self._read_manifest()
        self._entries.update(entries)
        self._aliases.update(aliases)
        self._synced = stat

    def _read_manifest(self) -> tuple[dict[str, tuple[str, int]], dict[str, str]]:
        path = self.manifest_path
        try:
            m = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise FeatureCacheError(f"{path}: not valid JSON ({exc}); delete the folder to rebuild the cache") from exc
        if not isinstance(m, dict) or not {"format", "encoder", "dim", "entries"} <= set(m):
            raise FeatureCacheError(f"{path}: expected an object with format, encoder, dim and entries")
        if m["format"] != FORMAT:
            raise FeatureCacheError(f"{path}: format {m['format']!r}, this code reads format {FORMAT}")
        if m["encoder"] != self.encoder_name or m["dim"] != self.dim:
            raise FeatureCacheError(
                f"{path}: holds features of encoder '{m['encoder']}' (dim {m['dim']}), "
                f"expected '{self.encoder_name}' (dim {self.dim}); use another folder per encoder"
            )
        entries, aliases = m["entries"], m.get("aliases", {})
        if not isinstance(entries, dict) or not isinstance(aliases, dict):
            raise FeatureCacheError(f"{path}: entries and aliases must be objects")
        out = {}
        for key, loc in entries.items():
            if not (isinstance(loc, list) and len(loc) == 2 and isinstance(loc[0], str) and isinstance(loc[1], int)):
                raise FeatureCacheError(f"{path}: entry {key} is {loc!r}, expected [shard file, row]")
            out[key] = (loc[0], loc[1])
        bad = next((a for a, k in aliases.items() if k not in out), None)
        if bad is not None:
            raise FeatureCacheError(f"{path}: alias {bad} names key {aliases[bad]}, which has no entry")
        return out, dict(aliases)

    def _write_manifest(self) -> None:
        m = {
            "format": FORMAT,
            "encoder": self.encoder_name,
            "dim": self.dim,
            "entries": {k: [s, r] for k, (s, r) in self._entries.items()},
            "aliases": self._aliases,
        }
        atomic_write_bytes(self.manifest_path, json.dumps(m, separators=(",", ":")).encode())
        self._synced = self._stat()

    @contextlib.contextmanager
    def _locked(self):
        self.root.mkdir(parents=True, exist_ok=True)
        with open(self.root / LOCK, "a+") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX)
            try:
                self._sync()
                yield
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)

    # -- reading and writing ---------------------------------------------------------------

    def _resolve(self, key: str) -> tuple[str, int] | None:
        return self._entries.get(self._aliases.get(key, key))

    def _shard(self, name: str) -> np.ndarray:
        if name not in self._shards:
            path = self.root / name
            try:
                arr = np.load(path, mmap_mode="r")
            except FileNotFoundError:
                raise FeatureCacheError(f"{self.manifest_path}: names shard {name}, which is missing") from None
            except ValueError as exc:
                raise FeatureCacheError(f"{path}: not a readable .npy shard ({exc})") from exc
            if arr.ndim != 2 or arr.shape[1] != self.dim or arr.dtype != np.float32:
                raise FeatureCacheError(
                    f"{path}: shard of shape {arr.shape} dtype {arr.dtype}, expected (n, {self.dim}) float32"
                )
            self._shards[name] = arr
        return self._shards[name]

    def get_many(self, keys: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """``(found, features)``: a bool mask and ``(len(keys), dim)`` float32 rows (zeros where not
        found). Sets ``last_hits`` / ``last_misses``."""
        self._sync()
        out = np.zeros((len(keys), self.dim), np.float32)
        found = np.zeros(len(keys), bool)
        by_shard: dict[str, tuple[list[int], list[int]]] = {}
        for i, key in enumerate(keys):
            loc = self._resolve(key)
            if loc is not None:
                pos, rows = by_shard.setdefault(loc[0], ([], []))
                pos.append(i)
                rows.append(loc[1])
        for name, (pos, rows) in by_shard.items():
            shard = self._shard(name)
            if max(rows) >= shard.shape[0]:
                raise FeatureCacheError(
                    f"{self.root / name}: has {shard.shape[0]} rows, the manifest names row {max(rows)}"
                )
            out[pos] = shard[rows]
            found[pos] = True
        self.last_hits = int(found.sum())
        self.last_misses = len(keys) - self.last_hits
        return found, out

    def put_many(self, keys: Sequence[str], features: np.ndarray) -> int:
        """Store ``features[i]`` under ``keys[i]`` (keys already stored are skipped); returns the rows written."""
        features = np.asarray(features)
        if features.shape != (len(keys), self.dim):
            raise ValueError(
                f"{self.root}: features of shape {features.shape}, expected ({len(keys)}, {self.dim}) for {len(keys)} keys"
            )
        if not np.isfinite(features).all():
            raise ValueError(f"{self.root}: features to store are not all finite")
        with self._locked():
            new: dict[str, int] = {}
            for i, key in enumerate(keys):
                if key not in self._entries and key not in new:
                    new[key] = i
            if not new:
                return 0
            rows = np.ascontiguousarray(features[list(new.values())], dtype=np.float32)
            buf = io.BytesIO()
            np.save(buf, rows, allow_pickle=False)
            data = buf.getvalue()
            name = f"shard-{sha256_bytes(data)[:24]}.npy"
            atomic_write_bytes(self.root / name, data)
            self._entries.update({key: (name, r) for r, key in enumerate(new)})
            self._write_manifest()
        self.rows_written += len(new)
        return len(new)

    def link(self, aliases: dict[str, str]) -> int:
        """Make each alias find the feature of its key (which must be stored); returns the aliases added."""
        missing = next((k for k in aliases.values() if k not in self._entries), None)
        if missing is not None:
            raise KeyError(f"{self.root}: cannot alias key {missing}, it has no stored feature")
        with self._locked():
            new = {a: k for a, k in aliases.items() if self._aliases.get(a) != k}
            if new:
                self._aliases.update(new)
                self._write_manifest()
        return len(new)


def _check_pair(encoder: Encoder, cache: FeatureCache) -> None:
    if encoder.name != cache.encoder_name or encoder.dim != cache.dim:
        raise ValueError(
            f"encoder '{encoder.name}' (dim {encoder.dim}) does not match the cache at {cache.root} "
            f"('{cache.encoder_name}', dim {cache.dim})"
        )


def _encode_cached(
    items: Sequence, encoder: Encoder, cache: FeatureCache, key_fn: Callable, flush_every: int
) -> tuple[np.ndarray, list[str], int, int]:
    """Features, keys, items served from the cache, features encoded."""
    _check_pair(encoder, cache)
    keys = [key_fn(x) for x in items]
    first: dict[str, int] = {}
    for i, k in enumerate(keys):
        first.setdefault(k, i)
    unique = list(first)
    found, feats = cache.get_many(unique)
    todo = [j for j in range(len(unique)) if not found[j]]
    pending: list[int] = []
    for s in range(0, len(todo), encoder.batch_size):
        batch = todo[s : s + encoder.batch_size]
        got = np.asarray(encoder.encode([items[first[unique[j]]] for j in batch]), dtype=np.float32)
        if got.shape != (len(batch), cache.dim):
            raise ValueError(f"encoder '{encoder.name}' returned shape {got.shape} for {len(batch)} items")
        feats[batch] = got
        pending += batch
        if len(pending) >= flush_every or s + encoder.batch_size >= len(todo):
            cache.put_many([unique[j] for j in pending], feats[pending])
            pending = []
    index = {k: j for j, k in enumerate(unique)}
    hit = {unique[j] for j in np.flatnonzero(found)}
    served = sum(k in hit for k in keys)
    return feats[[index[k] for k in keys]], keys, served, len(todo)


def encode_cached(
    items: list[np.ndarray] | list[str],
    encoder: Encoder,
    cache: FeatureCache,
    key_fn: Callable[[np.ndarray | str], str] = item_key,
    flush_every: int = FLUSH_EVERY,
) -> np.ndarray:
    """``(len(items), dim)`` features of frames or texts: cached ones read back, identical items
    encoded once, the rest encoded in the encoder's batches and stored (every ``flush_every`` rows).
    Afterwards ``cache.last_hits`` counts the items served from the cache and ``cache.last_misses``
    the features encoded (identical items count once)."""
    feats, _, cache.last_hits, cache.last_misses = _encode_cached(items, encoder, cache, key_fn, flush_every)
    return feats


def encode_episode_ticks(
    dataset_dir: Path,
    requests: dict[int, np.ndarray],
    encoder: Encoder,
    cache: FeatureCache,
    progress: Callable[[int], None] | None = None,
    camera_key: str | None = None,
    group_frames: int = FLUSH_EVERY,
) -> dict[int, np.ndarray]:
    """episode_index -> ``(len(ticks), dim)`` features of one camera (default: the first of
    ``camera_keys``) at the requested control ticks. Only frames not cached are decoded
    (``read_tick_frames``, just their span); episodes are taken in groups of about
    ``group_frames`` frames so identical frames across episodes are encoded once and the cache
    is written a few times per thousand frames. ``progress(n)`` is told each episode's tick count
    as it is done; a tqdm bar shows on a terminal. Afterwards ``cache.last_hits`` counts the ticks
    served from the cache and ``cache.last_misses`` the features encoded."""
    from tqdm import tqdm

    _check_pair(encoder, cache)
    dataset_dir = Path(dataset_dir)
    key = camera_key or (camera_keys(dataset_dir) or [None])[0]
    ids = {ep: [f"frame:{i}" for i in frame_ids(dataset_dir, ep, t, key)] for ep, t in requests.items()}
    out: dict[int, np.ndarray] = {}
    counts = [0, 0]  # ticks served from the cache, features encoded
    total = sum(len(v) for v in ids.values())
    with tqdm(
        total=total, unit="frame", desc=f"{encoder.name} {dataset_dir.name}", disable=not sys.stderr.isatty()
    ) as bar:
        group: list[int] = []
        episodes = list(requests)
        for n, ep in enumerate(episodes):
            group.append(ep)
            if sum(len(ids[e]) for e in group) < group_frames and n + 1 < len(episodes):
                continue
            hits, encoded = _encode_group(dataset_dir, group, requests, ids, key, encoder, cache, out)
            counts[0] += hits
            counts[1] += encoded
            for e in group:
                bar.update(len(ids[e]))
                if progress:
                    progress(len(ids[e]))
            group = []
    cache.last_hits, cache.last_misses = counts
    return out


def _encode_group(dataset_dir, group, requests, ids, key, encoder, cache, out) -> tuple[int, int]:
    """Features of a group of episodes into ``out``: aliases first, then decode and encode what is
    missing. Returns the ticks served from the cache and the features encoded."""
    aliases = [a for ep in group for a in ids[ep]]
    found, feats = cache.get_many(aliases)
    frames, missing_at = [], []
    start = 0
    for ep in group:
        n = len(ids[ep])
        miss = np.flatnonzero(~found[start : start + n])
        if miss.size:
            frames += read_tick_frames(dataset_dir, ep, np.asarray(requests[ep])[miss], key)
            missing_at += (start + miss).tolist()
        start += n
    hits, encoded = int(found.sum()), 0
    if frames:
        got, keys, served, encoded = _encode_cached(frames, encoder, cache, item_key, FLUSH_EVERY)
        hits += served
        feats[missing_at] = got
        cache.link({aliases[i]: k for i, k in zip(missing_at, keys)})
    start = 0
    for ep in group:
        n = len(ids[ep])
        out[ep] = feats[start : start + n]
        start += n
    return hits, encoded
