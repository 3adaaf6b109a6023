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

``"ivfpq"`` (``faiss.IndexIVFPQ``) is for banks of 100k items and more; ``"auto"`` picks it from
``AUTO_APPROX_ITEMS`` = 100k items on and ``"flat"`` below (``resolve_index_type``).

* Build (``IVFPQParams``): one set of inverted lists over all robots, nlist = 2^round(log2 sqrt N)
  (1,024 at 1M items), trained on ``train_items`` = 65,536 rows drawn uniformly (seeded). The
  centroids are L2 k-means means: faiss's IVF trains unit centroids for inner product, far from
  items of norm up to sqrt 3, which would leave PQ large residuals. Residual PQ, 8 bits per
  sub-vector of 8 dims; each block is zero-padded to whole sub-vectors, and the visual block is
  spread over at least ``visual_subs`` = 16 (1-2 dims each for the 28-d scene key): within one
  instruction and robot it is what tells items apart, and with its 4 natural sub-vectors recall@5
  at 1M items was 0.900 (rerank 256) instead of 1.000.
* Search: the weighted query against the centroids scores each list; lists with no item of a robot
  the query may retrieve from are closed (robot exclusion stays structural: no probe is spent on
  the own robot's lists), the best ``nprobe`` = 32 open lists are scanned (``search_preassigned``),
  the best ``rerank`` = 256 candidates by PQ score (plus the own episode's size, whose items come
  first) are kept, ineligible ones (own episode, an excluded robot's item in a mixed list) dropped,
  and the rest rescored from the stored float32 vectors as above. What it returns therefore has
  exact scores and components, in exact order, ties by item index; only which items become
  candidates is approximate. A query left with fewer than k eligible candidates searches again
  with twice the lists and candidates, and by exact brute force once every open list is scanned.
* Memory: the index holds the PQ codes (71 B per item with the shared keys, 71 MB at 1M), ids and
  centroids. The float32 vectors live in a ``.npy`` beside it, memory-mapped (page cache, shared
  and reclaimable, not the process's own memory), of which a search reads only its candidates'
  rows; ``brute_force_search`` on such a bank scans it in 64 MiB row chunks read with plain file
  reads.
* ``WeightedCosineIndex.from_chunks`` builds any type from a stream of chunks in flat memory: it
  appends each chunk to one file per robot, copies them sorted into the ``.npy`` (sampling the
  training rows on the way), trains, and fills the index chunk by chunk; the result equals the
  constructor's for the same items.

``benchmarks/retrieval_index.py --streaming`` (the policy's shared keys, 28 + 384 + 54 dims; a
structured synthetic bank of 7 robots x 30 instructions, episodes of 50 windows; top-5, own
episode excluded; 2 cores shared with another job, load average 1.5-8) measured at 10k / 100k /
1M items, ratios to the streamed exact scan in the same process: ``ivfpq`` with the defaults
0.95 / 1.3 / 2.0 ms per single query (7.5 / 36 / 208x exact; 1.9-2.2 ms at 1M over four runs)
and 0.28 / 0.57 / 1.3-1.5 ms per query in batches of 256 (the batch figure is the one the other
job hits hardest: 5.4 ms at 100k and 14 ms at 1M in runs under load 7), recall@5 1.000 / 1.000 / 1.000, and
1.000 / 1.000 / 0.998 with the own robot excluded too; build 10 / 17 / 51-100 s, peak resident
memory +70 / +475 / +528-595 MiB over the process's 86-157 MiB: one 50k-item chunk and the
65k-row training sample, the same at every size from 65k items on, plus what grows with N, the
codes and ids (~100 MB at 1M). The exact scan at 1M: 27-30 ms per query batched, 386-428 ms
single. ``nprobe`` 16 / ``rerank`` 128 gives 1.000 / 0.998 at 1.4 ms, 8 / 64 0.999 / 0.965 at
1.0 ms. HNSW (per robot, M 16, efSearch 128) at 1M: recall@5 0.839 (0.787 cross-robot) at 3.1 ms
single after a 167 s build at +3.8 GB (the vectors twice, graph storage and the rescoring copy);
at 100k 2.3 ms and 0.998. So ivfpq is the large-bank type, and ``"auto"`` switches to it at 100k:
exact flat search costs 4.2 / 8.4 / 14 / 26 ms per single query at 25k / 50k / 100k / 200k items
of these dims, so every bank of today's profiles (10-50k items) stays exact and under 10 ms.
With the 1280-d frozen image keys (``--keys frozen``, 1280 + 384 + 54 dims) at 100k: 215 B of
codes per item, 2.3 ms single at recall@5 1.000 (1.000 cross-robot), but +2.0 GB peak build memory
(chunk and sample are 3.7x wider) and a 6.9 GB vectors file at 1M, which needs to stay in the page
cache for the rescoring reads to be fast.
"""

from __future__ import annotations

import os
import secrets
import shutil
import zipfile
from collections.abc import Iterable, Mapping, Set
from dataclasses import astuple, dataclass, replace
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
    _read_blocks,
    _read_ids,
    brute_force_search,
    check_k,
    next_pow2,
    search_result,
)

_FORMAT_VERSION = 2  # 2: adds index_type "ivfpq" (ivfpq_params, a vectors file); version 1 files still load
_META_FILE = "meta.npz"
INDEX_TYPES = ("flat", "hnsw", "ivfpq", "auto")
AUTO_APPROX_ITEMS = 100_000  # index_type="auto": "flat" below this many items, "ivfpq" from it on
_ADD_ROWS = 1 << 16  # rows per step when a faiss index is filled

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
        self._fill(bank.X[_sample_rows(bank.n, self.ivfpq)] if self.index_type == "ivfpq" else None)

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
            for _, x in bank.row_chunks(_ADD_ROWS):
                flat.add(x)
            self._faiss = [flat]
            bank.X = _flat_view(flat)  # the index's own storage: one copy of the bank in memory
        elif self.index_type == "hnsw":
            self._faiss = []
            for _ in range(len(bank.shard_robots)):
                h = faiss.IndexHNSWFlat(dim, self.hnsw_params[0], faiss.METRIC_INNER_PRODUCT)
                h.hnsw.efConstruction = self.hnsw_params[1]
                self._faiss.append(h)
            if isinstance(bank.X, np.memmap):  # streamed: each chunk's rows go to their shards' graphs
                for a, x in bank.row_chunks(_ADD_ROWS):
                    for r in range(len(bank.shard_robots)):
                        lo, hi = max(a, bank.offsets[r]), min(a + len(x), bank.offsets[r + 1])
                        if lo < hi:
                            self._faiss[r].add(x[lo - a : hi - a])
            else:
                for r, h in enumerate(self._faiss):
                    h.add(bank.X[bank.offsets[r] : bank.offsets[r + 1]])
        else:
            self._train_ivfpq(sample)
            for _, x in bank.row_chunks(_ADD_ROWS):
                self._faiss[0].add(self._pad(x))
            self._ivf_tables()

    # IVF-PQ.

    def _train_ivfpq(self, sample: np.ndarray) -> None:
        """k-means (L2, mean centroids) and residual PQ on the sample rows, zero-padded per block."""
        p = self.ivfpq
        self._cols, self._dpad = _pad_columns(self._bank.dims, p.dsub, p.visual_subs)
        xs = self._pad(np.asarray(sample, dtype=np.float32))
        nlist = p.nlist or _auto_nlist(self._bank.n)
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
        self._cols, self._dpad = _pad_columns(bank.dims, self.ivfpq.dsub, self.ivfpq.visual_subs)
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
            _write_npy(path / names[1], (self._bank.n, self._bank.X.shape[1]), self._bank.row_chunks())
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
        dim = _pad_columns(dims, ivfpq.dsub, ivfpq.visual_subs)[1] if index_type == "ivfpq" else sum(dims)
        if got != expect or any(ix.d != dim for ix in indexes):
            raise ValueError(
                f"{path}: faiss files hold {got} items of dimension {[ix.d for ix in indexes]}, "
                f"{meta_path} expects {expect} of dimension {dim}"
            )
        if index_type == "flat":
            X = _flat_view(indexes[0])
        elif index_type == "hnsw":
            X = np.concatenate([_flat_view(faiss.downcast_index(ix.storage)) for ix in indexes], axis=0)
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
            dims, item_ids, item_groups = _append_by_robot(chunks, work)
            n = sum(sum(len(a) for a in arrays) for arrays, _ in item_ids.values())
            if n == 0:
                raise ValueError("memory bank is empty: the chunks hold 0 items")
            self = cls.__new__(cls)
            self._setup(resolve_index_type(index_type, n), (hnsw_m, hnsw_ef_construction, hnsw_ef_search), ivfpq)
            ids, groups, robots, sample = _write_sorted(
                work, path / vec_name, dims, item_ids, item_groups, _sample_rows(n, self.ivfpq)
            )
            X = np.load(path / vec_name, mmap_mode="r")
            self._bank = ItemBank(X, dims, weights, ids, groups, robots)
            self._fill(sample if self.index_type == "ivfpq" else None)
            if self.index_type != "ivfpq":
                self.save(path)  # the faiss storage holds the vectors; the file goes (save removes it)
                if self.index_type == "hnsw":  # as load has it: the graphs' storage, concatenated
                    storages = [_flat_view(faiss.downcast_index(ix.storage)) for ix in self._faiss]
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


def _auto_nlist(n: int) -> int:
    """2^round(log2 sqrt n), at most n / 39 (faiss's minimum of training points per centroid), at least 1."""
    nlist = 1 << int(round(0.5 * np.log2(max(n, 1))))
    while nlist > 1 and n / nlist < 39:
        nlist //= 2
    return nlist


def _sample_rows(n: int, p: IVFPQParams) -> np.ndarray:
    """The storage rows ivfpq trains on: all of them, or ``train_items`` drawn uniformly (seeded), sorted."""
    if n <= p.train_items:
        return np.arange(n)
    return np.sort(np.random.default_rng(p.seed).choice(n, size=p.train_items, replace=False))


def _pad_columns(dims: tuple[int, ...], dsub: int, visual_subs: int) -> tuple[np.ndarray, int]:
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


def _write_npy(path: Path, shape: tuple[int, int], chunks: Iterable[tuple[int, np.ndarray]]) -> None:
    """A float32 ``.npy`` of ``shape`` written from (first row, rows) chunks, through a temporary file."""
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        np.lib.format.write_array_header_1_0(f, {"descr": "<f4", "fortran_order": False, "shape": shape})
        for _, x in chunks:
            f.write(np.ascontiguousarray(x, dtype=np.float32).tobytes())
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _append_by_robot(chunks, work: Path):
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
            unit = _read_blocks(blocks, f"chunk {c} blocks", dims)
            dims = tuple(int(u.shape[1]) for u in unit)
            m = unit[0].shape[0]
            groups = _read_ids(groups, f"chunk {c} groups", m)
            robots = _read_ids(robots, f"chunk {c} robots", m)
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


def _write_sorted(work: Path, out: Path, dims, item_ids, item_groups, sample_rows: np.ndarray):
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
        buf = np.empty((_ADD_ROWS, d), dtype=np.float32)
        for file_no, perm in perms:
            fd = os.open(work / f"robot-{file_no}.f32", os.O_RDONLY)
            try:
                for a in range(0, len(perm), _ADD_ROWS):
                    p = perm[a : a + _ADD_ROWS]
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

    _write_npy(out, (n, d), rows())
    return np.concatenate(ids), np.concatenate(groups), np.concatenate(robots), sample


def _flat_view(index: faiss.IndexFlat) -> np.ndarray:
    """Read-only (ntotal, d) numpy view of a flat index's vectors (no copy; valid while the index lives)."""
    view = faiss.rev_swig_ptr(index.get_xb(), index.ntotal * index.d).reshape(index.ntotal, index.d)
    view.flags.writeable = False
    return view
