"""The memory bank: experience of the source robots' training split, with a nearest-neighbour index.

Items are windows ``(s_i, l_i, e_i, a*_i, tau_i)``: the frozen-encoder features, the embodiment,
the normalized action chunk and the episode it came from. The retrieval keys are the visual,
language and embodiment blocks, centred on the bank's mean (cosine on raw ReLU features or on
descriptors that share most entries would call everything similar) and unit-normalized, so
``S_i = alpha cos(v, v_i) + beta cos(q, q_i) + gamma cos(b, b_i)`` is one inner product
(``models/retrieval/index.py``). A bank built with ``keys="shared"`` puts the standardized scene key
(``scene_key``) in the visual block's place; ``MemoryBank.search(per_episode=1)`` keeps at most one item
of an episode in a top-k.

The index is ``RAVLAConfig.index_type``'s (``MemoryBank.index_type``): ``"auto"``, the default, is
exact (``"flat"``) below ``AUTO_APPROX_ITEMS`` (100k) items and IVF-PQ with exact rescoring above.
A bank keeps the index of the last weights it searched with, and a loaded bank serves searches with
those weights from the saved ``index/`` rather than rebuilding it.

On disk (``<prepared>/memory_bank/``): ``items.parquet`` (one row per item: episode, robot,
start, split, platform, and every array as a fixed-size list column), ``index/`` (the faiss
index for the default weights; for ivfpq with the float32 vectors it memory-maps) and ``manifest.json``.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from assets.core.files import atomic_write_bytes
from models.ravla.configuration_ravla import RAVLAConfig
from models.ravla.windows import EpisodeTensors, WindowSet
from models.retrieval.index import RetrievalWeights, WeightedCosineIndex, resolve_index_type

ITEMS_FILE = "items.parquet"
MANIFEST_FILE = "manifest.json"
INDEX_DIR = "index"
BLOCKS = {"visual": "image", "language": "instruction", "embodiment": "e_vec"}
# With ``keys="shared"`` the visual block is the scene key instead of the frozen image features: what
# means the same on every body (``models.ravla.scene_inputs``: the instructed object's and plate's
# positions and offsets from the tool, the instruction's direction and kind; the tool's position and
# last motion, all in reach units), standardized over the bank so that no quantity's units dominate.


def scene_key(ws: WindowSet) -> np.ndarray:
    """(N, SCENE_DIM + 3 + MOTION_DIM) the shared retrieval key of every window (tool position, not its
    orientation: bodies hold the tool differently)."""
    a = ws.arrays
    return np.concatenate([a["scene"], a["ee"][:, :3], a["motion_in"]], 1).astype(np.float32)


@dataclass
class EpisodeStub:
    uid: str
    robot: str
    task: str | None = None


class EmptyMemoryBankError(ValueError):
    """No source-platform training window to retrieve from."""


@dataclass
class MemoryBank:
    items: WindowSet
    uids: list[str]  # per item
    robots: list[str]  # per item
    center: dict[str, np.ndarray]  # block -> mean over the bank
    keys: str = "frozen"  # "frozen": image features as the visual block; "shared": the scene key
    scale: dict[str, np.ndarray] = field(default_factory=dict)  # block -> std over the bank (shared keys)
    index_type: str = "flat"  # RAVLAConfig.index_type; "flat" for banks saved before it existed
    action_space: str = "tool"  # RAVLAConfig.action_space its items' "tool" array holds (a policy must match)
    _index: tuple | None = field(default=None, repr=False, compare=False)  # (weights, index) last used
    _saved: Path | None = field(default=None, repr=False, compare=False)  # folder this bank was loaded from

    def __len__(self) -> int:
        return len(self.items)

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_index": None}  # a faiss index does not pickle; it is rebuilt or reloaded

    @classmethod
    def build(
        cls,
        items: WindowSet,
        keys: str = RAVLAConfig.retrieval_keys,
        index_type: str = RAVLAConfig.index_type,
        action_space: str = RAVLAConfig.action_space,
    ) -> MemoryBank:
        if len(items) == 0:
            raise EmptyMemoryBankError(
                "the memory bank is empty: no source-platform train windows (check the splits' target robots)"
            )
        if keys not in ("frozen", "shared"):
            raise ValueError(f"memory bank keys must be 'frozen' or 'shared'; got {keys!r}")
        resolve_index_type(index_type, len(items))  # names the accepted types
        raw = cls._raw_blocks(items, keys)
        center = {b: x.mean(0) for b, x in raw.items()}
        scale = {}
        if keys == "shared":
            sd = raw["visual"].std(0)
            scale["visual"] = np.where(sd > 1e-6, sd, 1.0).astype(np.float32)  # a constant entry stays 0
        uids = [items.episodes[i].uid for i in items.episode]
        return cls(items, uids, items.robots, center, keys, scale, index_type, action_space)

    @staticmethod
    def _raw_blocks(ws: WindowSet, keys: str) -> dict[str, np.ndarray]:
        out = {b: ws.arrays[k] for b, k in BLOCKS.items()}
        if keys == "shared":
            out["visual"] = scene_key(ws)
        return out

    def blocks(self, ws: WindowSet) -> dict[str, np.ndarray]:
        """Centred (and, for shared keys, standardized) retrieval blocks of any window set (the index
        normalizes them)."""
        out = {}
        for b, x in self._raw_blocks(ws, self.keys).items():
            y = x - self.center[b]
            out[b] = (y / self.scale[b] if b in self.scale else y).astype(np.float32)
        return out

    def index(self, weights: RetrievalWeights) -> WeightedCosineIndex:
        """The bank's index for ``weights`` (of ``index_type``): the one used last if the weights are the
        same, else the saved one of a loaded bank if it was saved for them, else built."""
        if self._index is not None and self._index[0] == weights:
            return self._index[1]
        index = self._saved_index(weights)
        if index is None:
            uid_ids = {u: i for i, u in enumerate(sorted(set(self.uids)))}
            robot_ids = {r: i for i, r in enumerate(sorted(set(self.robots)))}
            index = WeightedCosineIndex(
                self.blocks(self.items),
                weights,
                groups=np.array([uid_ids[u] for u in self.uids], np.int64),
                robots=np.array([robot_ids[r] for r in self.robots], np.int64),
                index_type=self.index_type,
            )
        self._index = (weights, index)
        return index

    def _saved_index(self, weights: RetrievalWeights) -> WeightedCosineIndex | None:
        """The index saved beside a loaded bank, if it is this bank's for ``weights`` and ``index_type``."""
        if self._saved is None or not (self._saved / INDEX_DIR).is_dir():
            return None
        try:
            index = WeightedCosineIndex.load(self._saved / INDEX_DIR)
        except (FileNotFoundError, ValueError):
            return None  # unreadable or from an older layout: rebuilt from the items
        if (
            index.weights != weights
            or len(index) != len(self)
            or index.index_type != resolve_index_type(self.index_type, len(self))
        ):
            return None
        return index

    def search(
        self, ws: WindowSet, weights: RetrievalWeights, k: int, exclude_own_robot: bool = True, per_episode: int = 0
    ):
        """Each window's top-k items as a ``SearchResult`` (indices, S_i, and its per-block cosines), never
        from the window's own episode and (by default) never from its own robot: at test time every item
        comes from another body, so training retrieves the same way. ``per_episode`` > 0 keeps at most that
        many items of one episode in a top-k (``diverse``)."""
        index = self.index(weights)
        uid_ids = {u: i for i, u in enumerate(sorted(set(self.uids)))}
        robot_ids = {r: i for i, r in enumerate(sorted(set(self.robots)))}
        groups = np.array([uid_ids.get(ws.episodes[i].uid, -1) for i in ws.episode], np.int64)
        robots = np.array([robot_ids.get(r, -1) for r in ws.robots], np.int64) if exclude_own_robot else None
        blocks = self.blocks(ws)
        if per_episode <= 0:
            return index.search(blocks, k, exclude_groups=groups, exclude_robots=robots)
        item_groups = np.array([uid_ids[u] for u in self.uids], np.int64)
        # an episode is one robot's: without its robot, a query has no item of its own episode either
        own = Counter(self.robots) if exclude_own_robot else Counter(self.uids)
        mine = ws.robots if exclude_own_robot else [ws.episodes[i].uid for i in ws.episode]
        eligible = len(self) - np.array([own[m] for m in mine], np.int64)
        fetch = min(4 * k, int(eligible.min()))
        while True:
            res = index.search(blocks, max(fetch, k), exclude_groups=groups, exclude_robots=robots)
            out, short = diverse(res, item_groups, k, per_episode)
            if not short.any() or fetch >= int(eligible.min()):
                return out
            fetch = min(2 * fetch, int(eligible.min()))

    def retrieve(
        self, ws: WindowSet, weights: RetrievalWeights, k: int, exclude_own_robot: bool = True, per_episode: int = 0
    ) -> tuple[np.ndarray, np.ndarray]:
        """(indices (N, k), scores S_i (N, k)) of :meth:`search`."""
        res = self.search(ws, weights, k, exclude_own_robot, per_episode)
        return res.indices, res.scores

    # -- storage --------------------------------------------------------------------------
    def save(self, folder: Path, splits: Mapping[str, dict], weights: RetrievalWeights) -> dict:
        """Write items.parquet, the index for ``weights`` and the manifest; returns the manifest."""
        folder.mkdir(parents=True, exist_ok=True)
        cols: dict[str, pa.Array] = {
            "uid": pa.array(self.uids),
            "robot": pa.array(self.robots),
            "start": pa.array(self.items.start),
            "split": pa.array([splits[u]["split"] for u in self.uids]),
            "platform": pa.array([splits[u]["platform"] for u in self.uids]),
        }
        for name, arr in self.items.arrays.items():
            flat = arr.reshape(len(arr), -1)
            cols[name] = pa.FixedSizeListArray.from_arrays(pa.array(flat.ravel()), flat.shape[1])
        table = pa.table(cols)
        tmp = folder / f".{ITEMS_FILE}.tmp"
        pq.write_table(table, tmp)
        tmp.replace(folder / ITEMS_FILE)
        self.index(weights).save(folder / INDEX_DIR)
        manifest = {
            "items": len(self),
            "episodes": len(set(self.uids)),
            "robots": sorted(set(self.robots)),
            "shapes": {k: list(v.shape[1:]) for k, v in self.items.arrays.items()},
            "weights": {"alpha": weights.alpha, "beta": weights.beta, "gamma": weights.gamma},
            "center": {b: c.tolist() for b, c in self.center.items()},
            "keys": self.keys,
            "scale": {b: c.tolist() for b, c in self.scale.items()},
            "index_type": self.index_type,
            "action_space": self.action_space,
        }
        atomic_write_bytes(folder / MANIFEST_FILE, json.dumps(manifest, sort_keys=True).encode())
        return manifest

    @classmethod
    def load(cls, folder: Path, episodes: Mapping[str, EpisodeTensors] | None) -> MemoryBank:
        """Read a saved bank; ``episodes`` (uid -> tensors) re-attaches each item's episode (None: only
        the uid and robot are kept, which is all retrieval needs)."""
        path = folder / ITEMS_FILE
        if not path.is_file() or not (folder / MANIFEST_FILE).is_file():
            raise FileNotFoundError(f"{folder}: no memory bank here; materialize 'memory_bank' first")
        manifest = json.loads((folder / MANIFEST_FILE).read_text())
        table = pq.read_table(path)
        uids = table.column("uid").to_pylist()
        robots = table.column("robot").to_pylist()
        if episodes is None:
            episodes = {u: EpisodeStub(u, r) for u, r in zip(uids, robots)}
        missing = sorted(set(uids) - set(episodes))
        if missing:
            raise ValueError(f"{path}: items of {len(missing)} episode(s) not in the prepared data, e.g. {missing[0]}")
        order = sorted(set(uids))
        eps = [episodes[u] for u in order]
        pos = {u: i for i, u in enumerate(order)}
        arrays = {}
        for name, shape in manifest["shapes"].items():
            flat = table.column(name).combine_chunks().flatten().to_numpy(zero_copy_only=False)
            arrays[name] = flat.reshape(len(uids), *shape)
        items = WindowSet(
            np.array([pos[u] for u in uids], np.int64), table.column("start").to_numpy().astype(np.int64), arrays, eps
        )
        center = {b: np.asarray(c, np.float32) for b, c in manifest["center"].items()}
        scale = {b: np.asarray(c, np.float32) for b, c in manifest.get("scale", {}).items()}
        bank = cls(
            items,
            uids,
            robots,
            center,
            manifest.get("keys", "frozen"),
            scale,
            manifest.get("index_type", "flat"),
            manifest.get("action_space", "tool"),
        )
        bank._saved = folder
        return bank


def diverse(res, item_groups: np.ndarray, k: int, per_episode: int):
    """(the first ``k`` items of each row of a best-first ``SearchResult`` that keep at most ``per_episode``
    items of one episode, (Q,) bool rows that had fewer such items than ``k``). A short row is completed
    with its best remaining items in order, so every row still has ``k``."""
    from models.retrieval.scoring import SearchResult

    Q = len(res.indices)
    pick = np.zeros((Q, k), np.int64)
    short = np.zeros(Q, bool)
    for q in range(Q):
        seen: dict[int, int] = {}
        keep, rest = [], []
        for j, item in enumerate(res.indices[q]):
            g = int(item_groups[item])
            if seen.get(g, 0) < per_episode:
                seen[g] = seen.get(g, 0) + 1
                keep.append(j)
            else:
                rest.append(j)
            if len(keep) == k:
                break
        short[q] = len(keep) < k
        pick[q] = (keep + rest)[:k]
    rows = np.arange(Q)[:, None]
    return SearchResult(res.indices[rows, pick], res.scores[rows, pick], res.components[rows, pick]), short


def leakage(folder_or_table: Path | pa.Table, splits: Mapping[str, dict]) -> list[str]:
    """Problems that make the bank unusable for an honest evaluation: any item of a target robot, or
    of an episode outside the training split (per the current ``splits.json``)."""
    table = pq.read_table(folder_or_table / ITEMS_FILE) if isinstance(folder_or_table, Path) else folder_or_table
    problems = []
    for uid in sorted(set(table.column("uid").to_pylist())):
        s = splits.get(uid)
        if s is None:
            problems.append(f"{uid}: not in splits.json")
        elif s["platform"] != "source":
            problems.append(f"{uid}: a {s['platform']}-platform episode")
        elif s["split"] != "train":
            problems.append(f"{uid}: in the {s['split']} split")
    return problems
