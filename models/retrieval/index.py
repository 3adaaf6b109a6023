"""Nearest-neighbour index behind the retrieval-VLA memory bank: S_i = alpha cos(v) + beta cos(q) + gamma cos(b)
top-k as one inner product, robots as contiguous shards (exclusion is structural), the own episode dropped after
the search, every candidate rescored exactly (scores, per-block cosines, ties by lower index). ``index_type``
"flat" (exact), "hnsw", "ivfpq" (PQ codes, candidates re-ranked from memory-mapped vectors) or "auto" (flat below
``AUTO_APPROX_ITEMS``); ``from_chunks`` builds in flat memory. The design and measurements: docs/retrieval_index.md.
"""

from __future__ import annotations

import os
import secrets
import shutil
import zipfile
from collections.abc import Iterable, Mapping, Set
from dataclasses import astuple, replace
from pathlib import Path

import faiss
import numpy as np

from models.retrieval.build import (
    ADD_ROWS,
    AUTO_APPROX_ITEMS,
    IVFPQParams,
    append_by_robot,
    auto_nlist,
    flat_view,
    pad_columns,
    resolve_index_type,
    sample_rows,
    write_npy,
    write_sorted,
)
from models.retrieval.scoring import (
    BLOCKS,
    QUERY_CHUNK,
    IndexType,
    ItemBank,
    QueryExclusions,
    RetrievalWeights,
    SearchResult,
    brute_force_search,
    check_k,
    next_pow2,
    search_result,
)

_FORMAT_VERSION = 2  # 2: adds index_type "ivfpq" (ivfpq_params, a vectors file); version 1 files still load
_META_FILE = "meta.npz"


__all__ = [
    "AUTO_APPROX_ITEMS",
    "BLOCKS",
    "IVFPQParams",
    "IndexType",
    "RetrievalWeights",
    "SearchResult",
    "WeightedCosineIndex",
    "brute_force_search",
    "resolve_index_type",
]


class WeightedCosineIndex:
    """Faiss index over the memory bank answering S_i = alpha cos(v) + beta cos(q) + gamma cos(b) top-k.

    Args:
        blocks: ``{"visual": (N, d_v), "language": (N, d_q), "embodiment": (N, d_b)}`` item features;
            normalized per block here (all-zero rows stay zero).
        weights: alpha, beta, gamma (default all 1).
        groups: (N,) int episode id of each item; a query never retrieves items of its own episode.
        robots: (N,) int robot id of each item.
        index_type: ``"flat"`` (exact, default), ``"hnsw"`` (approximate, one graph per robot),
            ``"ivfpq"`` (approximate, inverted lists of PQ codes, candidates rescored exactly) or
            ``"auto"`` (``resolve_index_type``: flat below ``AUTO_APPROX_ITEMS`` items, else ivfpq).
        hnsw_m, hnsw_ef_construction, hnsw_ef_search: HNSW graph degree and beam widths
            (the search beam is at least the number of items fetched).
        ivfpq: ``IVFPQParams`` of ``"ivfpq"`` (default ``IVFPQParams()``).

    Raises:
        ValueError: empty bank ("memory bank is empty"), bad shapes, non-finite features, unknown index_type.
    """

    def __init__(
        self,
        blocks: Mapping[str, np.ndarray],
        weights: RetrievalWeights | None = None,
        *,
        groups: np.ndarray,
        robots: np.ndarray,
        index_type: IndexType = "flat",
        hnsw_m: int = 16,
        hnsw_ef_construction: int = 40,
        hnsw_ef_search: int = 128,
        ivfpq: IVFPQParams | None = None,
    ):
        resolve_index_type(index_type, 0)  # checks the name before the bank is read
        bank = ItemBank.build(blocks, weights or RetrievalWeights(), groups, robots)
        self._setup(resolve_index_type(index_type, bank.n), (hnsw_m, hnsw_ef_construction, hnsw_ef_search), ivfpq)
        self._bank = bank
        self._fill(bank.X[sample_rows(bank.n, self.ivfpq)] if self.index_type == "ivfpq" else None)

    def _setup(self, index_type: str, hnsw_params, ivfpq: IVFPQParams | None) -> None:
        if ivfpq is not None and not isinstance(ivfpq, IVFPQParams):
            raise TypeError(f"ivfpq must be an IVFPQParams, got {type(ivfpq).__name__}")
        self.index_type = index_type
        self.hnsw_params = tuple(int(p) for p in hnsw_params)
        self.ivfpq = ivfpq or IVFPQParams()

    def _fill(self, sample: np.ndarray | None) -> None:
        """Build the faiss structures from ``self._bank`` (read in row chunks); ``sample``: ivfpq's training rows."""
        bank = self._bank
        dim = bank.X.shape[1]
        if self.index_type == "flat":
            flat = faiss.IndexFlatIP(dim)
            for _, x in bank.row_chunks(ADD_ROWS):
                flat.add(x)
            self._faiss = [flat]
            bank.X = flat_view(flat)  # the index's own storage: one copy of the bank in memory
        elif self.index_type == "hnsw":
            self._faiss = []
            for _ in range(len(bank.shard_robots)):
                h = faiss.IndexHNSWFlat(dim, self.hnsw_params[0], faiss.METRIC_INNER_PRODUCT)
                h.hnsw.efConstruction = self.hnsw_params[1]
                self._faiss.append(h)
            if isinstance(bank.X, np.memmap):  # streamed: each chunk's rows go to their shards' graphs
                for a, x in bank.row_chunks(ADD_ROWS):
                    for r in range(len(bank.shard_robots)):
                        lo, hi = max(a, bank.offsets[r]), min(a + len(x), bank.offsets[r + 1])
                        if lo < hi:
                            self._faiss[r].add(x[lo - a : hi - a])
            else:
                for r, h in enumerate(self._faiss):
                    h.add(bank.X[bank.offsets[r] : bank.offsets[r + 1]])
        else:
            self._train_ivfpq(sample)
            for _, x in bank.row_chunks(ADD_ROWS):
                self._faiss[0].add(self._pad(x))
            self._ivf_tables()

    # IVF-PQ.

    def _train_ivfpq(self, sample: np.ndarray) -> None:
        """k-means (L2, mean centroids) and residual PQ on the sample rows, zero-padded per block."""
        p = self.ivfpq
        self._cols, self._dpad = pad_columns(self._bank.dims, p.dsub, p.visual_subs)
        xs = self._pad(np.asarray(sample, dtype=np.float32))
        nlist = p.nlist or auto_nlist(self._bank.n)
        nlist = max(1, min(nlist, len(xs)))
        nbits = max(1, min(p.nbits, int(np.log2(len(xs)))))
        # faiss's IVF trains spherical (unit) centroids for inner product; item vectors have norm up to
        # sqrt(3), so mean centroids leave residuals PQ can encode with far less error
        km = faiss.Kmeans(
            self._dpad, nlist, niter=p.niter, seed=p.seed, spherical=False, min_points_per_centroid=1,
            max_points_per_centroid=1 << 30,
        )  # fmt: skip
        km.train(xs)
        quantizer = faiss.IndexFlatIP(self._dpad)
        quantizer.add(km.centroids)
        ivf = faiss.IndexIVFPQ(quantizer, self._dpad, nlist, self._dpad // p.dsub, nbits, faiss.METRIC_INNER_PRODUCT)
        ivf.pq.cp.seed = p.seed
        ivf.pq.cp.niter = p.niter
        ivf.pq.cp.min_points_per_centroid = 1
        ivf.train(xs)  # the quantizer is trained and full, so this trains the residual PQ only
        self._quantizer = quantizer  # the IVF refers to it
        self._faiss = [ivf]
        self.ivfpq = replace(p, nlist=nlist, nbits=nbits)

    def _pad(self, x: np.ndarray) -> np.ndarray:
        out = np.zeros((len(x), self._dpad), dtype=np.float32)
        out[:, self._cols] = x
        return out

    def _ivf_tables(self) -> None:
        """Centroids (nlist, D') and which robot shards each inverted list holds items of (nlist, R)."""
        ivf = faiss.downcast_index(self._faiss[0])
        bank = self._bank
        self._cols, self._dpad = pad_columns(bank.dims, self.ivfpq.dsub, self.ivfpq.visual_subs)
        self._centroids = ivf.quantizer.reconstruct_n(0, ivf.nlist)
        lists = np.zeros((ivf.nlist, len(bank.shard_robots)), dtype=bool)
        inv = ivf.invlists
        for li in range(ivf.nlist):
            size = inv.list_size(li)
            if size:
                rows = faiss.rev_swig_ptr(inv.get_ids(li), size)
                lists[li, np.unique(bank.shard_of_row[rows])] = True
        self._list_shards = lists.astype(np.float32)

    def set_search(self, *, nprobe: int | None = None, rerank: int | None = None) -> None:
        """Change ivfpq's search settings (lists scanned, candidates rescored) on a built index."""
        p = self.ivfpq
        self.ivfpq = replace(
            p, nprobe=p.nprobe if nprobe is None else nprobe, rerank=p.rerank if rerank is None else rerank
        )

    def _ivf_search_chunk(
        self, qw: np.ndarray, qunit: list[np.ndarray], ex: QueryExclusions, k: int, q: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Top-k by IVF-PQ candidates rescored exactly: probe the ``nprobe`` best lists that hold an item
        of an allowed robot, take the ``rerank`` best candidates by their PQ scores, drop ineligible ones,
        rescore the rest from the float32 vectors and keep the k best (score, then item index). A query
        left with fewer than k eligible candidates searches again with twice the lists and candidates,
        and once every open list is scanned, by exact brute force."""
        bank, ivf, p = self._bank, self._faiss[0], self.ivfpq
        nlist = len(self._centroids)
        idx = np.empty((len(q), k), dtype=np.int64)
        sco = np.empty((len(q), k), dtype=np.float64)
        comp = np.empty((len(q), k, 3), dtype=np.float64)
        xq = self._pad(qw[q])
        coarse = xq @ self._centroids.T  # (A, nlist): the score of each list's centroid
        allowed = ex.allowed[q]
        if allowed.all():
            n_open = np.full(len(q), nlist)
        else:
            open_lists = (allowed.astype(np.float32) @ self._list_shards.T) > 0
            coarse[~open_lists] = -np.inf
            n_open = open_lists.sum(1)
        depth = max(p.rerank, k + max(k, 8)) + ex.own[q]  # the own episode's items come back first, then drop
        probe = np.minimum(np.full(len(q), p.nprobe), n_open)
        todo = np.arange(len(q))
        while todo.size:
            rest = []
            for d, npb in sorted(set(zip(depth[todo].tolist(), probe[todo].tolist()))):
                sub = todo[(depth[todo] == d) & (probe[todo] == npb)]
                c = coarse[sub]
                lists = (
                    np.argpartition(-c, npb - 1, axis=1)[:, :npb]
                    if npb < nlist
                    else np.tile(np.arange(nlist), (len(sub), 1))
                )
                dq = np.take_along_axis(c, lists, 1)
                lists = np.where(np.isfinite(dq), lists, -1)  # closed lists: faiss skips list -1
                dq = np.where(np.isfinite(dq), dq, 0).astype(np.float32)
                ivf.nprobe = npb  # faiss checks the assignment's width against it
                _, rows = ivf.search_preassigned(xq[sub], int(min(d, bank.n)), lists.astype(np.int64), dq)
                rows = np.where((rows >= 0) & ~bank.ineligible(np.maximum(rows, 0), ex, q[sub]), rows, -1)
                exact = bank.dot(rows, qw, q[sub])  # float32 scores from the stored vectors
                done, res = bank.select(rows, exact, np.full(len(sub), -np.inf, np.float32), k, qunit, q[sub])
                if res is not None:
                    idx[sub[done]], sco[sub[done]], comp[sub[done]] = res
                short = sub[~done]
                stuck = (probe[short] >= n_open[short]) & (depth[short] >= bank.n)
                if stuck.any():  # every open list scanned and still short: finish those exactly
                    sq = short[stuck]
                    idx[sq], sco[sq], comp[sq] = bank.brute_force(qw, qunit, ex, k, q[sq])
                short = short[~stuck]
                depth[short] = np.minimum(depth[short] * 2, bank.n)
                probe[short] = np.minimum(probe[short] * 2, n_open[short])
                rest.append(short)
            todo = np.concatenate(rest) if rest else todo[:0]
        return idx, sco, comp

    @property
    def weights(self) -> RetrievalWeights:
        return self._bank.weights

    @property
    def dims(self) -> dict[str, int]:
        """Feature dimension of each block."""
        return dict(zip(BLOCKS, self._bank.dims))

    def __len__(self) -> int:
        return self._bank.n

    @property
    def groups(self) -> np.ndarray:
        """(N,) episode id of each item, in item order."""
        out = np.empty_like(self._bank.groups)
        out[self._bank.ids] = self._bank.groups
        return out

    @property
    def robots(self) -> np.ndarray:
        """(N,) robot id of each item, in item order."""
        out = np.empty_like(self._bank.robots)
        out[self._bank.ids] = self._bank.robots
        return out

    def search(
        self,
        queries: Mapping[str, np.ndarray],
        k: int,
        exclude_groups: np.ndarray | None = None,
        exclude_robots: np.ndarray | Set[int] | None = None,
    ) -> SearchResult:
        """Top-k items by S_i for each query, best first; equal scores in item order.

        Args:
            queries: ``{"visual": (Q, d_v), "language": (Q, d_q), "embodiment": (Q, d_b)}``.
            k: items per query.
            exclude_groups: (Q,) the query's own episode id; its items are never returned
                (an id no item has excludes nothing).
            exclude_robots: (Q,) int array, one robot per query, or a set of robot ids for all
                queries; their items are never returned.

        Raises:
            ValueError: a query has fewer than k eligible items (the message names how many), bad k or shapes.
        """
        k, qw, qunit, ex = self._prepare(queries, k, exclude_groups, exclude_robots)
        n_q = len(qw)
        idx = np.empty((n_q, k), dtype=np.int64)
        sco = np.empty((n_q, k), dtype=np.float64)
        comp = np.empty((n_q, k, 3), dtype=np.float64)
        chunk = self._ivf_search_chunk if self.index_type == "ivfpq" else self._search_chunk
        for a in range(0, n_q, QUERY_CHUNK):
            q = np.arange(a, min(n_q, a + QUERY_CHUNK))
            idx[q], sco[q], comp[q] = chunk(qw, qunit, ex, k, q)
        return search_result(idx, sco, comp)

    def _prepare(self, queries, k, exclude_groups, exclude_robots):
        """(k checked, weighted query blocks, unit query blocks, exclusions) as both searches start."""
        k = check_k(k)
        qw, qunit = self._bank.queries(queries)
        ex = self._bank.exclusions(len(qw), exclude_groups, exclude_robots)
        self._bank.check_eligible(ex, k)
        return k, qw, qunit, ex

    def brute_force_search(
        self,
        queries: Mapping[str, np.ndarray],
        k: int,
        exclude_groups: np.ndarray | None = None,
        exclude_robots: np.ndarray | Set[int] | None = None,
    ) -> SearchResult:
        """``search`` by numpy brute force over this bank's stored vectors (the reference; no faiss)."""
        k, qw, qunit, ex = self._prepare(queries, k, exclude_groups, exclude_robots)
        return search_result(*self._bank.brute_force(qw, qunit, ex, k, np.arange(len(qw))))

    def _segments(self, ex: QueryExclusions, q: np.ndarray) -> list[tuple[int, int, int, np.ndarray]]:
        """(shard or -1 for the whole flat index, first row, end row, queries) searched in one call each."""
        bank = self._bank
        if self.index_type == "flat" and ex.allowed[q].all():
            return [(-1, 0, bank.n, q)]
        return [
            (r, int(bank.offsets[r]), int(bank.offsets[r + 1]), q[ex.allowed[q, r]])
            for r in range(len(bank.shard_robots))
        ]

    def _faiss_search(self, shard: int, lo: int, hi: int, x: np.ndarray, kk: int) -> tuple[np.ndarray, np.ndarray]:
        """Scores and storage rows (-1: none) of the kk best items among rows lo:hi."""
        if self.index_type == "flat":
            if shard < 0:
                return self._faiss[0].search(x, kk)
            sel = faiss.IDSelectorRange(lo, hi)  # a sub-range scan of the flat storage
            return self._faiss[0].search(x, kk, params=faiss.SearchParameters(sel=sel))
        params = faiss.SearchParametersHNSW()
        params.efSearch = max(self.hnsw_params[2], kk)
        D, labels = self._faiss[shard].search(x, kk, params=params)
        return D, np.where(labels >= 0, labels + lo, -1)

    def _search_chunk(
        self, qw: np.ndarray, qunit: list[np.ndarray], ex: QueryExclusions, k: int, q: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        bank = self._bank
        idx = np.empty((len(q), k), dtype=np.int64)
        sco = np.empty((len(q), k), dtype=np.float64)
        comp = np.empty((len(q), k, 3), dtype=np.float64)
        pos = np.full(len(qw), -1, dtype=np.int64)
        pos[q] = np.arange(len(q))
        depth = next_pow2(k + ex.own[q] + max(k, 8))  # (A,) items fetched per searched range
        todo = q
        largest = int(np.diff(bank.offsets).max()) if self.index_type == "hnsw" else bank.n
        while todo.size:
            segments = self._segments(ex, todo)
            local = np.full(len(qw), -1, dtype=np.int64)
            local[todo] = np.arange(todo.size)
            width = int(min(depth[pos[todo]].max(), max(hi - lo for _, lo, hi, _ in segments)))
            rows = np.full((todo.size, len(segments) * width), -1, dtype=np.int64)
            approx = np.full(rows.shape, -np.inf, dtype=np.float32)
            bound = np.full(todo.size, -np.inf, dtype=np.float32)
            for s, (shard, lo, hi, qs) in enumerate(segments):
                for d in np.unique(depth[pos[qs]]):
                    sub = qs[depth[pos[qs]] == d]
                    kk = int(min(d, hi - lo))
                    D, labels = self._faiss_search(shard, lo, hi, qw[sub], kk)
                    at = local[sub]
                    rows[at, s * width : s * width + kk] = labels
                    approx[at, s * width : s * width + kk] = D
                    if kk < hi - lo:  # unfetched items of this range score <= the last fetched
                        last = np.where(labels[:, -1] >= 0, D[:, -1], -np.inf)
                        bound[at] = np.maximum(bound[at], last)
            rows = np.where((rows >= 0) & ~bank.ineligible(np.maximum(rows, 0), ex, todo), rows, -1)
            done, res = bank.select(rows, approx, bound, k, qunit, todo)
            if res is not None:
                out = pos[todo[done]]
                idx[out], sco[out], comp[out] = res
            stuck = ~done & (depth[pos[todo]] >= largest)
            if stuck.any():  # an HNSW graph did not reach k eligible items: finish those queries exactly
                sq = todo[stuck]
                idx[pos[sq]], sco[pos[sq]], comp[pos[sq]] = bank.brute_force(qw, qunit, ex, k, sq)
            todo = todo[~done & ~stuck]
            depth[pos[todo]] *= 2
        return idx, sco, comp

    # Persistence.

    def save(self, path_dir: str | os.PathLike) -> Path:
        """Write the index to a directory: faiss files (and, for ivfpq, the float32 vectors as ``.npy``)
        plus ``meta.npz``, replaced atomically.

        The data files get fresh names and ``meta.npz`` (which names them) is written last through a
        temporary file and ``os.replace``, so ``load`` sees either the old index or the new one;
        files of the previous save are removed afterwards (a load that read the old ``meta.npz``
        just before then fails with FileNotFoundError rather than mixing the two).
        """
        path = Path(path_dir)
        path.mkdir(parents=True, exist_ok=True)
        token = secrets.token_hex(8)
        if self.index_type == "flat":
            names = [f"items-{token}.faiss"]
        elif self.index_type == "hnsw":
            names = [f"shard-{token}-{r:04d}.faiss" for r in range(len(self._faiss))]
        else:
            names = [f"ivfpq-{token}.faiss", f"vectors-{token}.npy"]
            write_npy(path / names[1], (self._bank.n, self._bank.X.shape[1]), self._bank.row_chunks())
        for name, index in zip(names, self._faiss):
            tmp = path / f".{name}.tmp"
            faiss.write_index(index, str(tmp))
            os.replace(tmp, path / name)
        self._write_meta(path, token, names)
        return path

    def _write_meta(self, path: Path, token: str, names: list[str]) -> None:
        bank = self._bank
        tmp = path / f".{_META_FILE}.{token}.tmp"
        with open(tmp, "wb") as f:
            np.savez(
                f,
                format_version=np.int64(_FORMAT_VERSION),
                index_type=np.str_(self.index_type),
                files=np.array(names),
                weights=bank.w,
                dims=np.array(bank.dims, dtype=np.int64),
                ids=bank.ids,
                groups=bank.groups,
                robots=bank.robots,
                hnsw_params=np.array(self.hnsw_params, dtype=np.int64),
                ivfpq_params=np.array(astuple(self.ivfpq), dtype=np.int64),
            )
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path / _META_FILE)
        for old in [*path.glob("*.faiss"), *path.glob("vectors-*.npy")]:
            if old.name.startswith(("items-", "shard-", "ivfpq-", "vectors-")) and old.name not in names:
                old.unlink()

    @classmethod
    def load(cls, path_dir: str | os.PathLike) -> WeightedCosineIndex:
        """Read an index written by ``save`` or ``from_chunks`` (ivfpq's vectors are memory-mapped, not read).

        Raises:
            FileNotFoundError: the directory, its ``meta.npz`` or a file it names is missing.
            ValueError: a file is unreadable or does not match the others.
        """
        path = Path(path_dir)
        meta_path = path / _META_FILE
        if not meta_path.is_file():
            raise FileNotFoundError(f"no memory-bank index at {path}: {meta_path} is missing")
        try:
            with np.load(meta_path, allow_pickle=False) as z:
                meta = {key: z[key] for key in z.files}
            version = int(meta["format_version"])
            index_type = str(meta["index_type"])
            files = [str(f) for f in meta["files"]]
            w = meta["weights"].astype(np.float64)
            dims = tuple(int(d) for d in meta["dims"])
            ids, groups, robots = meta["ids"], meta["groups"], meta["robots"]
            hnsw_params = tuple(int(p) for p in meta["hnsw_params"])
            ivfpq = IVFPQParams(*(int(p) for p in meta["ivfpq_params"])) if "ivfpq_params" in meta else None
        except (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile) as e:
            raise ValueError(f"{meta_path} is not a readable memory-bank index file: {e}") from e
        if version not in (1, _FORMAT_VERSION):
            raise ValueError(f"{meta_path}: format_version {version}, expected {_FORMAT_VERSION} (or 1)")
        n = len(ids)
        if (
            index_type not in ("flat", "hnsw", "ivfpq")
            or (index_type == "ivfpq" and (ivfpq is None or len(files) != 2))
            or len(dims) != 3
            or groups.shape != (n,)
            or robots.shape != (n,)
            or not np.array_equal(np.sort(ids), np.arange(n))
            or np.any(np.diff(robots) < 0)
        ):
            raise ValueError(f"{meta_path}: inconsistent fields (index_type {index_type!r}, dims {dims}, {n} items)")
        for name in files:
            if not (path / name).is_file():
                raise FileNotFoundError(f"{path / name} is missing (named by {meta_path})")
        indexes = []
        for name in files[:1] if index_type == "ivfpq" else files:
            try:
                indexes.append(faiss.read_index(str(path / name)))
            except RuntimeError as e:
                raise ValueError(f"{path / name} is not a readable faiss index: {e}") from e
        if len(w) != 3:
            raise ValueError(f"{meta_path}: weights has {len(w)} entries, expected 3")
        weights = RetrievalWeights(*(float(x) for x in w))
        sizes = np.unique(robots, return_counts=True)[1]  # shard sizes, robots in ascending order
        expect = [int(s) for s in sizes] if index_type == "hnsw" else [n]
        got = [int(ix.ntotal) for ix in indexes]
        dim = pad_columns(dims, ivfpq.dsub, ivfpq.visual_subs)[1] if index_type == "ivfpq" else sum(dims)
        if got != expect or any(ix.d != dim for ix in indexes):
            raise ValueError(
                f"{path}: faiss files hold {got} items of dimension {[ix.d for ix in indexes]}, "
                f"{meta_path} expects {expect} of dimension {dim}"
            )
        if index_type == "flat":
            X = flat_view(indexes[0])
        elif index_type == "hnsw":
            X = np.concatenate([flat_view(faiss.downcast_index(ix.storage)) for ix in indexes], axis=0)
        else:
            vec = path / files[1]
            try:
                X = np.load(vec, mmap_mode="r", allow_pickle=False)
            except (OSError, ValueError) as e:
                raise ValueError(f"{vec} is not a readable .npy file: {e}") from e
            if X.shape != (n, sum(dims)) or X.dtype != np.float32:
                raise ValueError(f"{vec} holds {X.shape} {X.dtype}, {meta_path} expects ({n}, {sum(dims)}) float32")
        self = cls.__new__(cls)
        self._setup(index_type, hnsw_params, ivfpq)
        self._faiss = indexes
        self._bank = ItemBank(X, dims, weights, ids.astype(np.int64), groups.astype(np.int64), robots.astype(np.int64))
        if index_type == "ivfpq":
            self._ivf_tables()
        return self

    @classmethod
    def from_chunks(
        cls,
        chunks: Iterable[tuple[Mapping[str, np.ndarray], np.ndarray, np.ndarray]],
        path_dir: str | os.PathLike,
        weights: RetrievalWeights | None = None,
        *,
        index_type: IndexType = "ivfpq",
        hnsw_m: int = 16,
        hnsw_ef_construction: int = 40,
        hnsw_ef_search: int = 128,
        ivfpq: IVFPQParams | None = None,
    ) -> WeightedCosineIndex:
        """Build an index from a stream of item chunks into ``path_dir`` (as ``save`` writes it) and load it.

        Args:
            chunks: ``(blocks, groups, robots)`` per chunk, each as the constructor takes them; item
                indices run on across chunks in order.
            path_dir: where the index is written.

        Resident memory stays one chunk plus the index's own structures whatever the bank's size: each
        chunk is normalized and appended to one file per robot; those are copied, sorted by (robot,
        episode, item) as the constructor sorts, into one float32 ``.npy``, sampling the training rows
        on the way; ivfpq is trained on that sample and filled chunk by chunk, and memory-maps the
        file for exact rescoring. flat and hnsw are filled the same way (their faiss storage holds the
        vectors, so the file is removed). The result equals the constructor's for the same items.

        Raises:
            ValueError: as the constructor; a chunk that is not a (blocks, groups, robots) triple or
                whose dimensions differ from the first chunk's (the message names the chunk).
        """
        resolve_index_type(index_type, 0)
        weights = weights or RetrievalWeights()
        if not isinstance(weights, RetrievalWeights):
            raise TypeError(f"weights must be a RetrievalWeights, got {type(weights).__name__}")
        path = Path(path_dir)
        path.mkdir(parents=True, exist_ok=True)
        token = secrets.token_hex(8)
        work = path / f".build-{token}"
        work.mkdir()
        vec_name = f"vectors-{token}.npy"
        try:
            dims, item_ids, item_groups = append_by_robot(chunks, work)
            n = sum(sum(len(a) for a in arrays) for arrays, _ in item_ids.values())
            if n == 0:
                raise ValueError("memory bank is empty: the chunks hold 0 items")
            self = cls.__new__(cls)
            self._setup(resolve_index_type(index_type, n), (hnsw_m, hnsw_ef_construction, hnsw_ef_search), ivfpq)
            ids, groups, robots, sample = write_sorted(
                work, path / vec_name, dims, item_ids, item_groups, sample_rows(n, self.ivfpq)
            )
            X = np.load(path / vec_name, mmap_mode="r")
            self._bank = ItemBank(X, dims, weights, ids, groups, robots)
            self._fill(sample if self.index_type == "ivfpq" else None)
            if self.index_type != "ivfpq":
                self.save(path)  # the faiss storage holds the vectors; the file goes (save removes it)
                if self.index_type == "hnsw":  # as load has it: the graphs' storage, concatenated
                    storages = [flat_view(faiss.downcast_index(ix.storage)) for ix in self._faiss]
                    self._bank.X = np.concatenate(storages, axis=0)
                (path / vec_name).unlink(missing_ok=True)
                return self
            else:
                name = f"ivfpq-{token}.faiss"
                faiss.write_index(self._faiss[0], str(path / f".{name}.tmp"))
                os.replace(path / f".{name}.tmp", path / name)
                self._write_meta(path, token, [name, vec_name])
        except BaseException:  # nothing of this build stays (meta.npz, written last, still names the old files)
            for leftover in (path / vec_name, path / f"ivfpq-{token}.faiss"):
                leftover.unlink(missing_ok=True)
            raise
        finally:
            shutil.rmtree(work, ignore_errors=True)
        return cls.load(path)
