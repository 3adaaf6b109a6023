"""The numpy side of the memory-bank index: weights, unit blocks, robot shards, exclusions, exact scoring.

``models/retrieval/index.py`` puts faiss in front of this for the candidate search; everything
that decides which items are eligible and what their scores are lives here, so the faiss index
and ``brute_force_search`` answer with the same semantics by construction.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Set
from dataclasses import dataclass
from typing import Literal

import numpy as np

BLOCKS = ("visual", "language", "embodiment")  # order of the weights and of SearchResult.components
IndexType = Literal["flat", "hnsw", "ivfpq", "auto"]

_ROUNDING = 2.0**-24  # unit roundoff of float32
_RESCORE_CHUNK = 1 << 22  # float64 elements gathered per rescoring step (32 MiB)
QUERY_CHUNK = 4096  # queries per search step, bounds the candidate and score buffers
_BRUTE_CELLS = 1 << 26  # (queries x items) float32 scores per brute-force matmul (256 MiB)
_SCAN_FLOATS = 1 << 24  # float32 item entries read per step of the row-chunked exact scan (64 MiB)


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


def read_blocks(blocks: Mapping[str, np.ndarray], what: str, dims: tuple[int, ...] | None = None) -> list[np.ndarray]:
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


def read_ids(a: np.ndarray, name: str, n: int) -> np.ndarray:
    """An (n,) integer array as int64."""
    a = np.asarray(a)
    if a.shape != (n,) or not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"{name} must be an integer array of shape ({n},), got shape {a.shape} dtype {a.dtype}")
    return a.astype(np.int64, copy=False)


def next_pow2(x: np.ndarray) -> np.ndarray:
    """Smallest power of two >= x, elementwise, at least 16."""
    x = np.maximum(np.asarray(x, dtype=np.int64), 16)
    return (1 << np.ceil(np.log2(x)).astype(np.int64)).astype(np.int64)


@dataclass
class QueryExclusions:
    """Per query of a batch: robot shards it may search, its own group, eligible-item count."""

    allowed: np.ndarray  # (Q, R) bool: may retrieve from shard r
    groups: np.ndarray | None  # (Q,) int64 group (episode) whose items are excluded, or None
    own: np.ndarray  # (Q,) int64 items of the own group inside the allowed shards
    eligible: np.ndarray  # (Q,) int64


class ItemBank:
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
    ) -> ItemBank:
        """Normalize and concatenate the blocks, store them sorted by (robot, group, index)."""
        if not isinstance(weights, RetrievalWeights):
            raise TypeError(f"weights must be a RetrievalWeights, got {type(weights).__name__}")
        unit = read_blocks(blocks, "blocks")
        n = unit[0].shape[0]
        if n == 0:
            raise ValueError("memory bank is empty: blocks have 0 items")
        groups = read_ids(groups, "groups", n)
        robots = read_ids(robots, "robots", n)
        perm = np.lexsort((np.arange(n), groups, robots))
        X = np.concatenate([u[perm] for u in unit], axis=1)
        dims = tuple(int(u.shape[1]) for u in unit)
        return cls(X, dims, weights, perm.astype(np.int64), groups[perm], robots[perm])

    # Queries and exclusions.

    def queries(self, queries: Mapping[str, np.ndarray]) -> tuple[np.ndarray, list[np.ndarray]]:
        """Weighted query concatenation (Q, D) and the unit query blocks (Q, d_b), float32."""
        unit = read_blocks(queries, "queries", self.dims)
        qw = np.concatenate([np.float32(w) * u for w, u in zip(self.w, unit)], axis=1)
        return np.ascontiguousarray(qw), unit

    def exclusions(
        self, n_queries: int, exclude_groups: np.ndarray | None, exclude_robots: np.ndarray | Set[int] | None
    ) -> QueryExclusions:
        """Which shards each query may search and how many items it may retrieve."""
        n_shards = len(self.shard_robots)
        if exclude_robots is None:
            allowed = np.ones((n_queries, n_shards), dtype=bool)
        elif isinstance(exclude_robots, np.ndarray):
            per_query = read_ids(exclude_robots, "exclude_robots", n_queries)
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
            groups = read_ids(exclude_groups, "exclude_groups", n_queries)
            for r in range(n_shards):  # rows of a shard are sorted by group
                g = self.groups[self.offsets[r] : self.offsets[r + 1]]
                own_by_shard[:, r] = np.searchsorted(g, groups, "right") - np.searchsorted(g, groups, "left")
        own = (own_by_shard * allowed).sum(1)
        eligible = ((sizes[None, :] - own_by_shard) * allowed).sum(1)
        return QueryExclusions(np.ascontiguousarray(allowed), groups, own, eligible)

    def check_eligible(self, ex: QueryExclusions, k: int) -> None:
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

    def ineligible(self, rows: np.ndarray, ex: QueryExclusions, q: np.ndarray) -> np.ndarray:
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
        ex: QueryExclusions,
        k: int,
        q: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact top-k of queries ``q`` by one float32 matmul per query chunk and argpartition.

        A bank whose vectors live on disk (a memory map) is scanned in row chunks read with plain file
        reads instead (``brute_force_chunked``), so the scan holds one chunk in memory, not the bank.
        """
        if isinstance(self.X, np.memmap):
            return self.brute_force_chunked(qw, qunit, ex, k, q)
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
            depth = int(next_pow2(2 * k)[()])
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

    def row_chunks(self, rows: int | None = None):
        """(first row, (c, D) float32 rows) over the whole bank in storage order, ``rows`` per chunk.

        A memory-mapped bank is read with ``readinto`` into one reused buffer (no mapping, so resident
        memory stays one chunk whatever the bank's size); an in-memory one is sliced.
        """
        d = self.X.shape[1]
        rows = rows or max(1, _SCAN_FLOATS // d)
        if not isinstance(self.X, np.memmap):
            for a in range(0, self.n, rows):
                yield a, self.X[a : a + rows]
            return
        buf = np.empty((rows, d), dtype=np.float32)
        with open(self.X.filename, "rb", buffering=0) as f:
            f.seek(self.X.offset)
            for a in range(0, self.n, rows):
                c = min(rows, self.n - a)
                view = memoryview(buf[:c]).cast("B")
                got = 0
                while got < view.nbytes:
                    n = f.readinto(view[got:])
                    if not n:
                        raise OSError(f"{self.X.filename}: ends after {a + got // (4 * d)} of {self.n} rows")
                    got += n
                yield a, buf[:c]

    def brute_force_chunked(
        self, qw: np.ndarray, qunit: list[np.ndarray], ex: QueryExclusions, k: int, q: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``brute_force`` by one pass over row chunks of the bank per round: each chunk keeps its best
        ``depth`` eligible rows per query and the score of its next one, the largest of which bounds
        every row not kept; ``select`` finishes where that bound proves the top k complete, the rest
        scan again with twice the depth. Exact, with the same tie order."""
        idx = np.empty((len(q), k), dtype=np.int64)
        sco = np.empty((len(q), k), dtype=np.float64)
        comp = np.empty((len(q), k, 3), dtype=np.float64)
        chunk = max(1, _SCAN_FLOATS // self.X.shape[1])
        step = max(1, (_BRUTE_CELLS >> 2) // chunk)  # queries per scan: (step, chunk) scores of 64 MiB
        for b in range(0, len(q), step):
            todo = np.arange(b, min(len(q), b + step))
            depth = int(next_pow2(2 * k)[()])
            while todo.size:
                qs = q[todo]
                found_rows, found_scores = [], []
                bound = np.full(todo.size, -np.inf, dtype=np.float32)
                for a, x in self.row_chunks(chunk):
                    c = len(x)
                    s = qw[qs] @ x.T  # (A, c) float32
                    if not ex.allowed[qs].all():
                        s[~ex.allowed[qs][:, self.shard_of_row[a : a + c]]] = -np.inf
                    if ex.groups is not None:
                        s[self.groups[None, a : a + c] == ex.groups[qs][:, None]] = -np.inf
                    kk = min(depth, c)
                    if kk < c:
                        part = np.argpartition(-s, kk, axis=1)[:, : kk + 1]
                        nxt = np.take_along_axis(s, part[:, kk : kk + 1], 1)[:, 0]
                        bound = np.maximum(bound, nxt)  # every row of the chunk not kept scores <= nxt
                        part = part[:, :kk]
                    else:
                        part = np.broadcast_to(np.arange(c), s.shape)
                    top = np.take_along_axis(s, part, 1)
                    found_rows.append(np.where(np.isneginf(top), -1, part + a))
                    found_scores.append(top)
                rows, approx = np.concatenate(found_rows, 1), np.concatenate(found_scores, 1)
                done, res = self.select(rows, approx, bound, k, qunit, qs)
                if res is not None:
                    idx[todo[done]], sco[todo[done]], comp[todo[done]] = res
                if depth >= self.n and not done.all():  # cannot happen: eligibility was checked
                    raise AssertionError("brute force found fewer than k eligible items")
                todo, depth = todo[~done], depth * 2
        return idx, sco, comp

    def dot(self, rows: np.ndarray, qw: np.ndarray, q: np.ndarray) -> np.ndarray:
        """(A, W) float32 inner products of storage ``rows`` (A, W) (-1: none, scored -inf) with the
        weighted queries ``q`` (A,), gathered from the stored vectors in steps."""
        out = np.full(rows.shape, -np.inf, dtype=np.float32)
        step = max(1, _RESCORE_CHUNK // max(1, rows.shape[1] * self.X.shape[1]))
        for a in range(0, len(rows), step):
            r = rows[a : a + step]
            x = self.X[np.maximum(r, 0)]  # (a, W, D)
            s = np.einsum("awd,ad->aw", x, qw[q[a : a + step]])
            out[a : a + step] = np.where(r >= 0, s, -np.inf)
        return out


def search_result(idx: np.ndarray, sco: np.ndarray, comp: np.ndarray) -> SearchResult:
    """A ``SearchResult`` in its public dtypes (int64 indices, float32 scores and components)."""
    return SearchResult(idx.astype(np.int64), sco.astype(np.float32), comp.astype(np.float32))


def check_k(k: int) -> int:
    """``k`` as an int; ``ValueError`` unless it is an integer >= 1."""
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
    bank = ItemBank.build(blocks, weights or RetrievalWeights(), groups, robots)
    k = check_k(k)
    qw, qunit = bank.queries(queries)
    ex = bank.exclusions(len(qw), exclude_groups, exclude_robots)
    bank.check_eligible(ex, k)
    return search_result(*bank.brute_force(qw, qunit, ex, k, np.arange(len(qw))))
