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

import math
import os
import secrets
import zipfile
from collections.abc import Mapping, Set
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import faiss
import numpy as np

BLOCKS = ("visual", "language", "embodiment")  # order of the weights and of SearchResult.components
IndexType = Literal["flat", "hnsw"]

_FORMAT_VERSION = 1
_META_FILE = "meta.npz"
_ROUNDING = 2.0**-24  # unit roundoff of float32
_RESCORE_CHUNK = 1 << 22  # float64 elements gathered per rescoring step (32 MiB)
_QUERY_CHUNK = 4096  # queries per search step, bounds the candidate and score buffers
_BRUTE_CELLS = 1 << 26  # (queries x items) float32 scores per brute-force matmul (256 MiB)


@dataclass(frozen=True)
class RetrievalWeights:
    """Weights of the visual, language and embodiment cosines in S_i (each >= 0, not all 0)."""

    alpha: float = 1.0  # visual
    beta: float = 1.0  # language
    gamma: float = 1.0  # embodiment (0: not embodiment-aware)

    def __post_init__(self) -> None:
        for name in ("alpha", "beta", "gamma"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
                raise ValueError(f"RetrievalWeights.{name} must be a number, got {value!r}")
            if not math.isfinite(value) or value < 0:
                raise ValueError(f"RetrievalWeights.{name} must be a finite number >= 0, got {value}")
        if self.alpha == 0 and self.beta == 0 and self.gamma == 0:
            raise ValueError("RetrievalWeights: alpha, beta and gamma are all 0; at least one must be > 0")

    def as_array(self) -> np.ndarray:
        """The weights as a float64 array in ``BLOCKS`` order."""
        return np.array([self.alpha, self.beta, self.gamma], dtype=np.float64)


@dataclass(frozen=True)
class SearchResult:
    """Top-k memory items per query, best first."""

    indices: np.ndarray  # (Q, k) int64 item indices into the bank
    scores: np.ndarray  # (Q, k) float32 S_i
    components: np.ndarray  # (Q, k, 3) float32 cosines per block in BLOCKS order; scores = components @ weights


def _unit_rows(a: np.ndarray) -> np.ndarray:
    """Rows scaled to unit L2 norm in float32; all-zero rows stay zero."""
    a = np.asarray(a, dtype=np.float32)
    norms = np.linalg.norm(a, axis=1, keepdims=True)
    return a / np.where(norms > 0, norms, np.float32(1.0))


def _read_blocks(blocks: Mapping[str, np.ndarray], what: str, dims: tuple[int, ...] | None = None) -> list[np.ndarray]:
    """The three feature blocks of ``what`` as unit-row float32 arrays, checked for names and shapes."""
    if not isinstance(blocks, Mapping) or set(blocks) != set(BLOCKS):
        got = sorted(blocks) if isinstance(blocks, Mapping) else type(blocks).__name__
        raise ValueError(f"{what} must be a dict with keys {list(BLOCKS)}, got {got}")
    out, n = [], None
    for b, name in enumerate(BLOCKS):
        a = np.asarray(blocks[name])
        if a.ndim != 2 or not np.issubdtype(a.dtype, np.number):
            raise ValueError(
                f"{what}[{name!r}] must be a 2-D numeric array (N, d), got shape {a.shape} dtype {a.dtype}"
            )
        if n is not None and a.shape[0] != n:
            raise ValueError(f"{what}[{name!r}] has {a.shape[0]} rows but {what}[{BLOCKS[0]!r}] has {n}")
        if dims is not None and a.shape[1] != dims[b]:
            raise ValueError(f"{what}[{name!r}] has dimension {a.shape[1]}, expected {dims[b]} (the bank's)")
        if a.shape[1] == 0:
            raise ValueError(f"{what}[{name!r}] has dimension 0")
        if not np.isfinite(a).all():
            raise ValueError(f"{what}[{name!r}] contains NaN or infinite values")
        n = a.shape[0]
        out.append(_unit_rows(a))
    return out


def _read_ids(a: np.ndarray, name: str, n: int) -> np.ndarray:
    """An (n,) integer array as int64."""
    a = np.asarray(a)
    if a.shape != (n,) or not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"{name} must be an integer array of shape ({n},), got shape {a.shape} dtype {a.dtype}")
    return a.astype(np.int64, copy=False)


def _next_pow2(x: np.ndarray) -> np.ndarray:
    """Smallest power of two >= x, elementwise, at least 16."""
    x = np.maximum(np.asarray(x, dtype=np.int64), 16)
    return (1 << np.ceil(np.log2(x)).astype(np.int64)).astype(np.int64)


@dataclass
class _Exclusions:
    """Per query of a batch: robot shards it may search, its own group, eligible-item count."""

    allowed: np.ndarray  # (Q, R) bool: may retrieve from shard r
    groups: np.ndarray | None  # (Q,) int64 group (episode) whose items are excluded, or None
    own: np.ndarray  # (Q,) int64 items of the own group inside the allowed shards
    eligible: np.ndarray  # (Q,) int64


class _Bank:
    """The normalized item vectors in robot-sorted storage order, with exact scoring and brute force."""

    def __init__(
        self,
        X: np.ndarray,
        dims: tuple[int, int, int],
        weights: RetrievalWeights,
        ids: np.ndarray,
        groups: np.ndarray,
        robots: np.ndarray,
    ):
        self.X = X  # (N, D) float32 unit blocks, storage order (rows sorted by robot, group, index)
        self.dims = dims
        self.weights = weights
        self.w = weights.as_array()
        self.ids = ids  # (N,) item index of each storage row
        self.groups = groups  # (N,) storage order
        self.robots = robots  # (N,) storage order
        self.n = int(X.shape[0])
        cuts = np.cumsum((0, *dims))
        self.slices = [slice(int(a), int(b)) for a, b in zip(cuts[:-1], cuts[1:])]
        self.shard_robots, starts = np.unique(robots, return_index=True)
        self.offsets = np.append(starts, self.n).astype(np.int64)  # shard r = rows offsets[r]:offsets[r+1]
        self.shard_of_row = np.repeat(np.arange(len(self.shard_robots)), np.diff(self.offsets))
        # |fl(x . y) - x . y| <= D u sum_b w_b |q_b| |x_b| for float32 dot products of length D
        # (Higham, Accuracy and Stability, 3.1); 1.25 covers the weighted query's own rounding.
        self.tol = 1.25 * sum(dims) * _ROUNDING * float(self.w.sum())

    @classmethod
    def build(
        cls, blocks: Mapping[str, np.ndarray], weights: RetrievalWeights, groups: np.ndarray, robots: np.ndarray
    ) -> _Bank:
        """Normalize and concatenate the blocks, store them sorted by (robot, group, index)."""
        if not isinstance(weights, RetrievalWeights):
            raise TypeError(f"weights must be a RetrievalWeights, got {type(weights).__name__}")
        unit = _read_blocks(blocks, "blocks")
        n = unit[0].shape[0]
        if n == 0:
            raise ValueError("memory bank is empty: blocks have 0 items")
        groups = _read_ids(groups, "groups", n)
        robots = _read_ids(robots, "robots", n)
        perm = np.lexsort((np.arange(n), groups, robots))
        X = np.concatenate([u[perm] for u in unit], axis=1)
        dims = tuple(int(u.shape[1]) for u in unit)
        return cls(X, dims, weights, perm.astype(np.int64), groups[perm], robots[perm])

    # Queries and exclusions.

    def queries(self, queries: Mapping[str, np.ndarray]) -> tuple[np.ndarray, list[np.ndarray]]:
        """Weighted query concatenation (Q, D) and the unit query blocks (Q, d_b), float32."""
        unit = _read_blocks(queries, "queries", self.dims)
        qw = np.concatenate([np.float32(w) * u for w, u in zip(self.w, unit)], axis=1)
        return np.ascontiguousarray(qw), unit

    def exclusions(
        self, n_queries: int, exclude_groups: np.ndarray | None, exclude_robots: np.ndarray | Set[int] | None
    ) -> _Exclusions:
        """Which shards each query may search and how many items it may retrieve."""
        n_shards = len(self.shard_robots)
        if exclude_robots is None:
            allowed = np.ones((n_queries, n_shards), dtype=bool)
        elif isinstance(exclude_robots, np.ndarray):
            per_query = _read_ids(exclude_robots, "exclude_robots", n_queries)
            allowed = self.shard_robots[None, :] != per_query[:, None]
        elif isinstance(exclude_robots, Set):
            banned = np.array(sorted(int(r) for r in exclude_robots), dtype=np.int64)
            allowed = np.broadcast_to(~np.isin(self.shard_robots, banned), (n_queries, n_shards))
        else:
            raise TypeError(
                "exclude_robots must be None, an int array of shape (Q,) (one robot per query) or a set of "
                f"robot ids (for all queries), got {type(exclude_robots).__name__}"
            )
        sizes = np.diff(self.offsets)
        own_by_shard = np.zeros((n_queries, n_shards), dtype=np.int64)
        groups = None
        if exclude_groups is not None:
            groups = _read_ids(exclude_groups, "exclude_groups", n_queries)
            for r in range(n_shards):  # rows of a shard are sorted by group
                g = self.groups[self.offsets[r] : self.offsets[r + 1]]
                own_by_shard[:, r] = np.searchsorted(g, groups, "right") - np.searchsorted(g, groups, "left")
        own = (own_by_shard * allowed).sum(1)
        eligible = ((sizes[None, :] - own_by_shard) * allowed).sum(1)
        return _Exclusions(np.ascontiguousarray(allowed), groups, own, eligible)

    def check_eligible(self, ex: _Exclusions, k: int) -> None:
        """Raise if some query has fewer than k items it may retrieve."""
        short = np.flatnonzero(ex.eligible < k)
        if short.size:
            q = int(short[0])
            raise ValueError(
                f"only {int(ex.eligible[q])} items are eligible for query {q} (k={k}): the bank holds {self.n} "
                f"items, {int(ex.own[q])} of the query's own episode and "
                f"{self.n - int(ex.eligible[q]) - int(ex.own[q])} of excluded robots; "
                f"{short.size} of {len(ex.eligible)} queries have fewer than k eligible items"
            )

    def ineligible(self, rows: np.ndarray, ex: _Exclusions, q: np.ndarray) -> np.ndarray:
        """Mask of candidate ``rows`` (A, C) that query ``q`` (A,) may not retrieve."""
        bad = ~ex.allowed[q[:, None], self.shard_of_row[rows]]
        if ex.groups is not None:
            bad |= self.groups[rows] == ex.groups[q][:, None]
        return bad

    # Exact selection.

    def select(
        self, rows: np.ndarray, approx: np.ndarray, bound: np.ndarray, k: int, qunit: list[np.ndarray], q: np.ndarray
    ) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray, np.ndarray] | None]:
        """Exact top-k among candidates where provably complete.

        Args:
            rows: (A, C) storage rows of eligible candidates, -1 where none.
            approx: (A, C) float32 candidate scores from the search.
            bound: (A,) an upper bound on the search score of every eligible item not among the candidates.
            k: items per query.
            qunit: unit query blocks (Q, d_b) float32.
            q: (A,) query positions of the rows.

        Returns:
            done (A,) bool, and for the done rows (item indices (n, k), scores (n, k) float64,
            components (n, k, 3) float64), or None when none is done.
        """
        valid = rows >= 0
        if rows.shape[1] < k:
            return np.zeros(len(rows), dtype=bool), None
        approx = np.where(valid, approx, -np.inf).astype(np.float64)
        kth = np.partition(approx, rows.shape[1] - k, axis=1)[:, rows.shape[1] - k]  # k-th largest
        # Items unfetched score <= bound + tol exactly; the k-th candidate scores >= kth - tol exactly.
        done = (valid.sum(1) >= k) & (bound.astype(np.float64) < kth - 2 * self.tol)
        if not done.any():
            return done, None
        rows, approx, kth, q = rows[done], approx[done], kth[done], q[done]
        keep = approx >= (kth - 2 * self.tol)[:, None]  # contains the exact top k
        width = int(keep.sum(1).max())
        order = np.argsort(~keep, axis=1, kind="stable")[:, :width]
        rows = np.take_along_axis(rows, order, 1)
        keep = np.take_along_axis(keep, order, 1)
        comps = self.components(np.where(keep, rows, 0), qunit, q).astype(np.float64)  # (n, width, 3)
        score = comps[..., 0] * self.w[0] + comps[..., 1] * self.w[1] + comps[..., 2] * self.w[2]
        score = np.where(keep, score, -np.inf)
        item = np.where(keep, self.ids[rows], np.iinfo(np.int64).max)
        best = np.lexsort((item, -score), axis=1)[:, :k]  # score descending, then lower item index
        return done, (
            np.take_along_axis(item, best, 1),
            np.take_along_axis(score, best, 1),
            np.take_along_axis(comps, best[..., None], 1),
        )

    def components(self, rows: np.ndarray, qunit: list[np.ndarray], q: np.ndarray) -> np.ndarray:
        """Per-block cosines (A, W, 3) of storage ``rows`` (A, W) for queries ``q`` (A,).

        Elementwise float32 products, then numpy's pairwise sum over each contiguous block: the same
        operations in the same order for every (query, item) pair, whichever search fetched it, so
        equal vectors give bit-equal scores.
        """
        out = np.empty((*rows.shape, 3), dtype=np.float32)
        step = max(1, _RESCORE_CHUNK // max(1, rows.shape[1] * self.X.shape[1]))
        for a in range(0, len(rows), step):
            x = self.X[rows[a : a + step]]  # (a, W, D) float32
            for b, sl in enumerate(self.slices):
                out[a : a + step, :, b] = (x[..., sl] * qunit[b][q[a : a + step], None, :]).sum(-1)
        return out

    # Brute force.

    def brute_force(
        self,
        qw: np.ndarray,
        qunit: list[np.ndarray],
        ex: _Exclusions,
        k: int,
        q: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact top-k of queries ``q`` by one float32 matmul per query chunk and argpartition."""
        idx = np.empty((len(q), k), dtype=np.int64)
        sco = np.empty((len(q), k), dtype=np.float64)
        comp = np.empty((len(q), k, 3), dtype=np.float64)
        step = max(1, _BRUTE_CELLS // self.n)
        for a in range(0, len(q), step):
            qs = q[a : a + step]
            cost = qw[qs] @ self.X.T  # (A, N) float32, one BLAS call
            np.negative(cost, out=cost)  # argpartition puts the smallest first
            if not ex.allowed[qs].all():
                cost[~ex.allowed[qs][:, self.shard_of_row]] = np.inf
            if ex.groups is not None:
                cost[self.groups[None, :] == ex.groups[qs][:, None]] = np.inf
            todo = np.arange(len(qs))
            depth = int(_next_pow2(2 * k)[()])
            while todo.size:
                c = cost if todo.size == len(qs) else cost[todo]
                kk = min(depth, self.n)
                if kk >= self.n:
                    rows = np.broadcast_to(np.arange(self.n), c.shape)
                    bound = np.full(todo.size, -np.inf, dtype=np.float32)
                else:
                    part = np.argpartition(c, kk, axis=1)[:, : kk + 1]
                    rows, bound = part[:, :kk], -np.take_along_axis(c, part[:, kk : kk + 1], 1)[:, 0]
                approx = -np.take_along_axis(c, rows, 1)
                rows = np.where(np.isneginf(approx), -1, rows)
                done, res = self.select(rows, approx, bound, k, qunit, qs[todo])
                if res is not None:
                    out = a + todo[done]
                    idx[out], sco[out], comp[out] = res
                if kk >= self.n and not done.all():  # cannot happen: eligibility was checked
                    raise AssertionError("brute force found fewer than k eligible items")
                todo, depth = todo[~done], depth * 2
        return idx, sco, comp


def _result(idx: np.ndarray, sco: np.ndarray, comp: np.ndarray) -> SearchResult:
    return SearchResult(idx.astype(np.int64), sco.astype(np.float32), comp.astype(np.float32))


def _check_k(k: int) -> int:
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"k must be an integer >= 1, got {k!r}")
    return int(k)


def brute_force_search(
    blocks: Mapping[str, np.ndarray],
    queries: Mapping[str, np.ndarray],
    k: int,
    *,
    groups: np.ndarray,
    robots: np.ndarray,
    weights: RetrievalWeights | None = None,
    exclude_groups: np.ndarray | None = None,
    exclude_robots: np.ndarray | Set[int] | None = None,
) -> SearchResult:
    """Top-k items by S_i in numpy alone, with ``WeightedCosineIndex.search``'s semantics.

    Normalizes ``blocks`` on each call; to search a built bank repeatedly without faiss use
    ``WeightedCosineIndex.brute_force_search``.
    """
    bank = _Bank.build(blocks, weights or RetrievalWeights(), groups, robots)
    k = _check_k(k)
    qw, qunit = bank.queries(queries)
    ex = bank.exclusions(len(qw), exclude_groups, exclude_robots)
    bank.check_eligible(ex, k)
    return _result(*bank.brute_force(qw, qunit, ex, k, np.arange(len(qw))))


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
        bank = _Bank.build(blocks, weights or RetrievalWeights(), groups, robots)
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
        bank = self._bank
        k = _check_k(k)
        qw, qunit = bank.queries(queries)
        ex = bank.exclusions(len(qw), exclude_groups, exclude_robots)
        bank.check_eligible(ex, k)
        n_q = len(qw)
        idx = np.empty((n_q, k), dtype=np.int64)
        sco = np.empty((n_q, k), dtype=np.float64)
        comp = np.empty((n_q, k, 3), dtype=np.float64)
        for a in range(0, n_q, _QUERY_CHUNK):
            q = np.arange(a, min(n_q, a + _QUERY_CHUNK))
            idx[q], sco[q], comp[q] = self._search_chunk(qw, qunit, ex, k, q)
        return _result(idx, sco, comp)

    def brute_force_search(
        self,
        queries: Mapping[str, np.ndarray],
        k: int,
        exclude_groups: np.ndarray | None = None,
        exclude_robots: np.ndarray | Set[int] | None = None,
    ) -> SearchResult:
        """``search`` by numpy brute force over this bank's stored vectors (the reference; no faiss)."""
        bank = self._bank
        k = _check_k(k)
        qw, qunit = bank.queries(queries)
        ex = bank.exclusions(len(qw), exclude_groups, exclude_robots)
        bank.check_eligible(ex, k)
        return _result(*bank.brute_force(qw, qunit, ex, k, np.arange(len(qw))))

    def _segments(self, ex: _Exclusions, q: np.ndarray) -> list[tuple[int, int, int, np.ndarray]]:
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
        self, qw: np.ndarray, qunit: list[np.ndarray], ex: _Exclusions, k: int, q: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        bank = self._bank
        idx = np.empty((len(q), k), dtype=np.int64)
        sco = np.empty((len(q), k), dtype=np.float64)
        comp = np.empty((len(q), k, 3), dtype=np.float64)
        pos = np.full(len(qw), -1, dtype=np.int64)
        pos[q] = np.arange(len(q))
        depth = _next_pow2(k + ex.own[q] + max(k, 8))  # (A,) items fetched per searched range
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
        bank = _Bank(X, dims, weights, ids.astype(np.int64), groups.astype(np.int64), robots.astype(np.int64))
        self._bank = bank
        return self


def _flat_view(index: faiss.IndexFlat) -> np.ndarray:
    """Read-only (ntotal, d) numpy view of a flat index's vectors (no copy; valid while the index lives)."""
    view = faiss.rev_swig_ptr(index.get_xb(), index.ntotal * index.d).reshape(index.ntotal, index.d)
    view.flags.writeable = False
    return view
