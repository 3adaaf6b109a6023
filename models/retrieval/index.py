"""Nearest-neighbour index behind the retrieval-VLA memory bank: weighted three-block cosine top-k.

The retrieval score of memory item i for a query (issue #10) is

    S_i = alpha cos(v, v_i) + beta cos(q, q_i) + gamma cos(b, b_i)

over visual (v), language (q) and embodiment (b) features. Every block is unit-normalized on the way
in, so S_i is one inner product: the item's concatenation ``[v^_i; q^_i; b^_i]`` against the query's
``[alpha v^; beta q^; gamma b^]``. The weights sit on the query side (the symmetric split
``sqrt(alpha) v^`` on both sides gives the same product), so the stored vectors do not depend on
them; a zero weight zeroes its query block, which then adds exactly 0 to every score.

How a search runs:

* Items are stored sorted by robot, so each robot's items form one contiguous shard. Robot
  exclusion is structural: a query only searches the shards of robots it may retrieve from (a
  ``faiss.IDSelectorRange`` over the flat index, which faiss scans as a sub-range with BLAS; one
  HNSW graph per shard for ``index_type="hnsw"``), so excluding the query's own robot, whose items
  are usually the most similar ones, costs nothing extra.
* Items of the query's own episode (group) are removed after the search, which therefore fetches
  ``k`` + the size of that episode in the searched shards + a margin, rounded up to a power of two.
* Candidates are rescored from the stored float32 vectors with the same operations for every
  (query, item) pair, whichever search fetched it (float32 products, numpy's pairwise sum per
  block), which gives the per-block cosines and makes ties deterministic: equal vectors get
  bit-equal scores, and equal scores are ordered by the lower item index. The
  search widens (doubling the fetch) until no item left unfetched can reach the k-th score within
  the float32 rounding bound of the candidate scores, so ties across the fetch boundary are
  resolved the same way as inside it, and ``index_type="flat"`` equals ``brute_force_search``
  index for index and bit for bit.
* Fewer than ``k`` eligible items for a query raise ``ValueError`` naming how many there are (no
  padding); an empty bank raises ``ValueError("memory bank is empty ...")`` when it is built.

``index_type="flat"`` (``faiss.IndexFlatIP``, exact) is the default. ``benchmarks/retrieval_index.py``
(1280 + 384 + 64 dims, top-5, own episode excluded, 2 shared cores) measured it at 0.3 / 1.2-1.7 /
6-10 ms per query in batches of 256 for 1k / 10k / 100k items: the same BLAS work as numpy brute
force (0.7-1.8x of a bare numpy matmul + argpartition, within the machine's noise), exact, with no
build cost. The banks here are 10-50k windows (the small profile has 12.8k windows, 8.9k in train),
where that is a few ms per query and exact retrieval keeps policy runs reproducible.
``"hnsw"`` (``faiss.IndexHNSWFlat``, M=16, efConstruction=40, efSearch=128, one graph per robot) is
for larger banks: at 100k items 2.8 ms per query batched and 7 ms single (3.7x and 10x numpy),
recall@5 0.998 on structured synthetic data, after a 25 s build. Filtering the own robot through a
global graph (an IDSelector) would make the search walk the excluded neighbourhood; one graph per
robot avoids that. For a single query faiss's flat scan (no BLAS below 20 queries) is no faster
than numpy's matrix-vector product.
"""

from __future__ import annotations

import os
import secrets
import zipfile
from collections.abc import Mapping, Set
from pathlib import Path

import faiss
import numpy as np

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

_FORMAT_VERSION = 1
_META_FILE = "meta.npz"

__all__ = ["BLOCKS", "IndexType", "RetrievalWeights", "SearchResult", "WeightedCosineIndex", "brute_force_search"]


class WeightedCosineIndex:
    """Faiss index over the memory bank answering S_i = alpha cos(v) + beta cos(q) + gamma cos(b) top-k.

    Args:
        blocks: ``{"visual": (N, d_v), "language": (N, d_q), "embodiment": (N, d_b)}`` item features;
            normalized per block here (all-zero rows stay zero).
        weights: alpha, beta, gamma (default all 1).
        groups: (N,) int episode id of each item; a query never retrieves items of its own episode.
        robots: (N,) int robot id of each item.
        index_type: ``"flat"`` (exact, default) or ``"hnsw"`` (approximate, one graph per robot).
        hnsw_m, hnsw_ef_construction, hnsw_ef_search: HNSW graph degree and beam widths
            (the search beam is at least the number of items fetched).

    Raises:
        ValueError: empty bank ("memory bank is empty"), bad shapes, non-finite features.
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
    ):
        if index_type not in ("flat", "hnsw"):
            raise ValueError(f"index_type must be 'flat' or 'hnsw', got {index_type!r}")
        bank = ItemBank.build(blocks, weights or RetrievalWeights(), groups, robots)
        self.index_type = index_type
        self.hnsw_params = (int(hnsw_m), int(hnsw_ef_construction), int(hnsw_ef_search))
        dim = bank.X.shape[1]
        if index_type == "flat":
            flat = faiss.IndexFlatIP(dim)
            flat.add(bank.X)
            self._faiss = [flat]
            bank.X = _flat_view(flat)  # the index's own storage: one copy of the bank in memory
        else:
            self._faiss = []
            for r in range(len(bank.shard_robots)):
                h = faiss.IndexHNSWFlat(dim, self.hnsw_params[0], faiss.METRIC_INNER_PRODUCT)
                h.hnsw.efConstruction = self.hnsw_params[1]
                h.add(bank.X[bank.offsets[r] : bank.offsets[r + 1]])
                self._faiss.append(h)
        self._bank = bank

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
        for a in range(0, n_q, QUERY_CHUNK):
            q = np.arange(a, min(n_q, a + QUERY_CHUNK))
            idx[q], sco[q], comp[q] = self._search_chunk(qw, qunit, ex, k, q)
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
        """Write the index to a directory: faiss files plus ``meta.npz``, replaced atomically.

        The faiss files get fresh names and ``meta.npz`` (which names them) is written last through a
        temporary file and ``os.replace``, so ``load`` sees either the old index or the new one;
        files of the previous save are removed afterwards (a load that read the old ``meta.npz``
        just before then fails with FileNotFoundError rather than mixing the two).
        """
        path = Path(path_dir)
        path.mkdir(parents=True, exist_ok=True)
        token = secrets.token_hex(8)
        if self.index_type == "flat":
            names = [f"items-{token}.faiss"]
        else:
            names = [f"shard-{token}-{r:04d}.faiss" for r in range(len(self._faiss))]
        for name, index in zip(names, self._faiss):
            tmp = path / f".{name}.tmp"
            faiss.write_index(index, str(tmp))
            os.replace(tmp, path / name)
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
            )
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path / _META_FILE)
        for old in path.glob("*.faiss"):
            if (old.name.startswith("items-") or old.name.startswith("shard-")) and old.name not in names:
                old.unlink()
        return path

    @classmethod
    def load(cls, path_dir: str | os.PathLike) -> WeightedCosineIndex:
        """Read an index written by ``save``.

        Raises:
            FileNotFoundError: the directory, its ``meta.npz`` or a faiss file it names is missing.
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
        except (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile) as e:
            raise ValueError(f"{meta_path} is not a readable memory-bank index file: {e}") from e
        if version != _FORMAT_VERSION:
            raise ValueError(f"{meta_path}: format_version {version}, expected {_FORMAT_VERSION}")
        n = len(ids)
        if (
            index_type not in ("flat", "hnsw")
            or len(dims) != 3
            or groups.shape != (n,)
            or robots.shape != (n,)
            or not np.array_equal(np.sort(ids), np.arange(n))
            or np.any(np.diff(robots) < 0)
        ):
            raise ValueError(f"{meta_path}: inconsistent fields (index_type {index_type!r}, dims {dims}, {n} items)")
        indexes = []
        for name in files:
            fp = path / name
            if not fp.is_file():
                raise FileNotFoundError(f"{fp} is missing (named by {meta_path})")
            try:
                indexes.append(faiss.read_index(str(fp)))
            except RuntimeError as e:
                raise ValueError(f"{fp} is not a readable faiss index: {e}") from e
        if len(w) != 3:
            raise ValueError(f"{meta_path}: weights has {len(w)} entries, expected 3")
        weights = RetrievalWeights(*(float(x) for x in w))
        sizes = np.unique(robots, return_counts=True)[1]  # shard sizes, robots in ascending order
        expect = [n] if index_type == "flat" else [int(s) for s in sizes]
        got = [int(ix.ntotal) for ix in indexes]
        if got != expect or any(ix.d != sum(dims) for ix in indexes):
            raise ValueError(
                f"{path}: faiss files hold {got} items of dimension {[ix.d for ix in indexes]}, "
                f"{meta_path} expects {expect} of dimension {sum(dims)}"
            )
        if index_type == "flat":
            X = _flat_view(indexes[0])
        else:
            X = np.concatenate([_flat_view(faiss.downcast_index(ix.storage)) for ix in indexes], axis=0)
        self = cls.__new__(cls)
        self.index_type = index_type
        self.hnsw_params = hnsw_params
        self._faiss = indexes
        bank = ItemBank(X, dims, weights, ids.astype(np.int64), groups.astype(np.int64), robots.astype(np.int64))
        self._bank = bank
        return self


def _flat_view(index: faiss.IndexFlat) -> np.ndarray:
    """Read-only (ntotal, d) numpy view of a flat index's vectors (no copy; valid while the index lives)."""
    view = faiss.rev_swig_ptr(index.get_xb(), index.ntotal * index.d).reshape(index.ntotal, index.d)
    view.flags.writeable = False
    return view
