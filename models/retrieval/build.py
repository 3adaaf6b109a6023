"""How a large memory-bank index is built: the IVF-PQ settings, the padded column layout PQ codes, and the
streaming build's files (items appended per robot, copied sorted into one ``.npy``, a training sample drawn on
the way), used by ``models.retrieval.index.WeightedCosineIndex`` (its docstring says how they fit together)."""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import faiss
import numpy as np

from models.retrieval.scoring import read_blocks, read_ids

ADD_ROWS = 1 << 16  # rows per step when a faiss index is filled


INDEX_TYPES = ("flat", "hnsw", "ivfpq", "auto")
AUTO_APPROX_ITEMS = 100_000  # index_type="auto": "flat" below this many items, "ivfpq" from it on


def resolve_index_type(index_type: str, n_items: int) -> str:
    """The index type a bank of ``n_items`` gets: ``"auto"`` is ``"flat"`` (exact) below
    ``AUTO_APPROX_ITEMS`` items and ``"ivfpq"`` from there on; the others are themselves."""
    if index_type not in INDEX_TYPES:
        raise ValueError(f"index_type must be one of {list(INDEX_TYPES)}, got {index_type!r}")
    if index_type == "auto":
        return "ivfpq" if n_items >= AUTO_APPROX_ITEMS else "flat"
    return index_type


@dataclass(frozen=True)
class IVFPQParams:
    """Build and search settings of ``index_type="ivfpq"``.

    ``nlist``, ``dsub``, ``visual_subs``, ``nbits``, ``train_items``, ``niter`` and ``seed`` fix the
    index when it is built (``nlist`` and ``nbits`` as resolved are what a built index reports);
    ``nprobe`` and ``rerank`` only steer searches (``WeightedCosineIndex.set_search``).
    """

    nlist: int = 0  # inverted lists; 0: 2^round(log2 sqrt N), at most N / 39 (faiss's floor per centroid)
    dsub: int = 8  # dimensions per PQ sub-vector; each block is zero-padded to a multiple of it
    visual_subs: int = 16  # at least this many sub-vectors for the visual block, each of ceil(d_v / this) dims
    nbits: int = 8  # bits per sub-vector code (fewer when the training sample is smaller than 2^nbits)
    nprobe: int = 32  # inverted lists scanned per query (widened when a query runs short)
    rerank: int = 256  # eligible candidates per query rescored exactly from the float32 vectors (at least 2k, 8 + k)
    train_items: int = 65_536  # rows sampled (seeded, uniformly over the bank) to train k-means and PQ
    niter: int = 10  # k-means iterations of the coarse quantizer
    seed: int = 0

    def __post_init__(self) -> None:
        for name, low in (
            ("nlist", 0), ("dsub", 1), ("visual_subs", 1), ("nbits", 1), ("nprobe", 1), ("rerank", 1), ("train_items", 1)
        ):  # fmt: skip
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
                raise ValueError(f"IVFPQParams.{name} must be an integer >= {low}, got {value!r}")
        if self.nbits > 8:
            raise ValueError(f"IVFPQParams.nbits must be at most 8, got {self.nbits}")
        if isinstance(self.niter, bool) or not isinstance(self.niter, (int, np.integer)) or self.niter < 1:
            raise ValueError(f"IVFPQParams.niter must be an integer >= 1, got {self.niter!r}")


def auto_nlist(n: int) -> int:
    """2^round(log2 sqrt n), at most n / 39 (faiss's minimum of training points per centroid), at least 1."""
    nlist = 1 << int(round(0.5 * np.log2(max(n, 1))))
    while nlist > 1 and n / nlist < 39:
        nlist //= 2
    return nlist


def sample_rows(n: int, p: IVFPQParams) -> np.ndarray:
    """The storage rows ivfpq trains on: all of them, or ``train_items`` drawn uniformly (seeded), sorted."""
    if n <= p.train_items:
        return np.arange(n)
    return np.sort(np.random.default_rng(p.seed).choice(n, size=p.train_items, replace=False))


def pad_columns(dims: tuple[int, ...], dsub: int, visual_subs: int) -> tuple[np.ndarray, int]:
    """Columns of the zero-padded layout that the stored columns go to, and its width.

    Each block fills whole sub-vectors of ``dsub`` columns (no PQ sub-vector mixes two blocks); the
    visual block (within one instruction and robot, the one that tells items apart) is spread over at
    least ``visual_subs`` of them, a few real columns each and zeros in the rest, so PQ spends
    more of its code on it: with the shared keys' 28-d scene key, 16 sub-vectors of 1-2 dims instead of 4 of 8.
    """
    cols, at = [], 0
    for b, d in enumerate(dims):
        subs = -(-d // dsub)
        if b == 0 and subs < visual_subs:
            for piece in np.array_split(np.arange(d), min(d, visual_subs)):
                cols.append(at + np.arange(len(piece)))
                at += dsub
        else:
            cols.append(np.arange(at, at + d))
            at += subs * dsub
    return np.concatenate(cols), at


def write_npy(path: Path, shape: tuple[int, int], chunks: Iterable[tuple[int, np.ndarray]]) -> None:
    """A float32 ``.npy`` of ``shape`` written from (first row, rows) chunks, through a temporary file."""
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        np.lib.format.write_array_header_1_0(f, {"descr": "<f4", "fortran_order": False, "shape": shape})
        for _, x in chunks:
            f.write(np.ascontiguousarray(x, dtype=np.float32).tobytes())
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def append_by_robot(chunks, work: Path):
    """Normalize each chunk and append its rows to one raw float32 file per robot under ``work``;
    (dims, {robot: [item indices]}, {robot: [groups]})."""
    files: dict[int, object] = {}
    item_ids: dict[int, list[np.ndarray]] = {}
    item_groups: dict[int, list[np.ndarray]] = {}
    dims, n = None, 0
    try:
        for c, chunk in enumerate(chunks):
            if not isinstance(chunk, tuple) or len(chunk) != 3:
                raise ValueError(f"chunk {c} must be a (blocks, groups, robots) tuple, got {type(chunk).__name__}")
            blocks, groups, robots = chunk
            unit = read_blocks(blocks, f"chunk {c} blocks", dims)
            dims = tuple(int(u.shape[1]) for u in unit)
            m = unit[0].shape[0]
            groups = read_ids(groups, f"chunk {c} groups", m)
            robots = read_ids(robots, f"chunk {c} robots", m)
            x = np.concatenate(unit, axis=1)
            for r in np.unique(robots).tolist():
                sel = np.flatnonzero(robots == r)
                if r not in files:
                    files[r] = open(work / f"robot-{len(files)}.f32", "wb")
                    item_ids[r], item_groups[r] = [], []
                files[r].write(x[sel].tobytes())
                item_ids[r].append(n + sel)
                item_groups[r].append(groups[sel])
            n += m
    finally:
        for f in files.values():
            f.close()
    if dims is None:
        raise ValueError("memory bank is empty: the chunks hold 0 items")
    order = {r: i for i, r in enumerate(files)}  # file of each robot
    return dims, {r: (item_ids[r], order[r]) for r in item_ids}, item_groups


def write_sorted(work: Path, out: Path, dims, item_ids, item_groups, sample_rows: np.ndarray):
    """Copy the robot files into ``out`` in storage order (robot, group, item index); returns storage
    ids, groups, robots and the rows at ``sample_rows`` (storage positions)."""
    d = sum(dims)
    ids, groups, robots, perms = [], [], [], []
    for r in sorted(item_ids):
        rid = np.concatenate(item_ids[r][0])
        rg = np.concatenate(item_groups[r])
        perm = np.lexsort((rid, rg))  # within a robot: by group, then item index
        ids.append(rid[perm])
        groups.append(rg[perm])
        robots.append(np.full(len(rid), r, dtype=np.int64))
        perms.append((item_ids[r][1], perm))
    n = sum(len(a) for a in ids)
    sample = np.empty((len(sample_rows), d), dtype=np.float32)

    def rows():
        at = 0
        buf = np.empty((ADD_ROWS, d), dtype=np.float32)
        for file_no, perm in perms:
            fd = os.open(work / f"robot-{file_no}.f32", os.O_RDONLY)
            try:
                for a in range(0, len(perm), ADD_ROWS):
                    p = perm[a : a + ADD_ROWS]
                    cut = np.flatnonzero(np.diff(p) != 1) + 1  # runs of consecutive rows: one read each
                    for s, e in zip(np.r_[0, cut], np.r_[cut, len(p)]):
                        view = memoryview(buf[s:e]).cast("B")
                        if os.preadv(fd, [view], int(p[s]) * d * 4) != view.nbytes:
                            raise OSError(f"{work / f'robot-{file_no}.f32'} is shorter than expected")
                    x = buf[: len(p)]
                    hit = (sample_rows >= at) & (sample_rows < at + len(p))
                    sample[hit] = x[sample_rows[hit] - at]
                    yield at, x
                    at += len(p)
            finally:
                os.close(fd)
            os.unlink(work / f"robot-{file_no}.f32")

    write_npy(out, (n, d), rows())
    return np.concatenate(ids), np.concatenate(groups), np.concatenate(robots), sample


def flat_view(index: faiss.IndexFlat) -> np.ndarray:
    """Read-only (ntotal, d) numpy view of a flat index's vectors (no copy; valid while the index lives)."""
    view = faiss.rev_swig_ptr(index.get_xb(), index.ntotal * index.d).reshape(index.ntotal, index.d)
    view.flags.writeable = False
    return view
