"""Benchmark: memory-bank top-5 retrieval, faiss index vs numpy brute force, at 1k / 10k / 100k items.

Run: ``uv run python benchmarks/retrieval_index.py [--sizes 1000 10000 100000] [--batch 256]``

The bank is synthetic with the real feature sizes (EfficientNet-Lite0 visual 1280, MiniLM language
384, embodiment 64) and the real structure: 7 robots x 5 task families, episodes of 50 windows
whose visual features drift from an episode centre, one instruction per episode (6 paraphrases per
task family) and one embodiment vector per robot. Queries are bank items, each excluding its own
episode (leave-own-episode-out, as when the training windows retrieve from the bank).

Per size, all in this process, it prints the latency per query for a batch of ``--batch`` queries
(best of 2-5, on ``--threads`` BLAS/OpenMP threads for numpy and faiss alike) and for single
queries (median over ``--single``, on one thread: waking a second thread costs milliseconds on a
shared 2-core machine, more than a whole 1k-item search), for

* ``numpy matmul``: the strongest bare numpy top-5 (one float32 BLAS matmul over the whole batch,
  own episode masked, argpartition, sort of the 5) - the baseline of the ratios;
* ``numpy brute_force_search``: the module's numpy reference with the index's full semantics
  (float64 rescoring, per-block cosines, tie order, widening);
* ``faiss flat``: ``WeightedCosineIndex(index_type="flat")`` (exact; equals the reference);
* ``faiss hnsw``: ``index_type="hnsw"`` (M=16, efConstruction=40, efSearch=128), with recall@5
  against the exact result, and its build time;

as ratios baseline / method (> 1: the method is faster), and the batch once more with each query
also excluding its own robot (cross-embodiment retrieval).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
from threadpoolctl import threadpool_limits  # installed with the project's dependencies (via scikit-learn)

from benchmarks.timing import time_call
from models.retrieval.index import BLOCKS, RetrievalWeights, WeightedCosineIndex

DIMS = {"visual": 1280, "language": 384, "embodiment": 64}
N_ROBOTS, N_TASKS, PARAPHRASES, EPISODE_LEN = 7, 5, 6, 50
K = 5


def unit(a: np.ndarray) -> np.ndarray:
    return a / np.linalg.norm(a, axis=-1, keepdims=True)


def synthetic_bank(n: int, rng: np.random.Generator) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """Blocks (n, d) float32, episode ids and robot ids of a structured synthetic memory bank."""
    n_ep = -(-n // EPISODE_LEN)
    ep_robot = rng.integers(0, N_ROBOTS, n_ep)
    ep_task = rng.integers(0, N_TASKS, n_ep)
    instructions = unit(rng.standard_normal((N_TASKS * PARAPHRASES, DIMS["language"]), dtype=np.float32))
    task_lang = unit(rng.standard_normal((N_TASKS, DIMS["language"]), dtype=np.float32))
    instructions = unit(instructions + 2.0 * np.repeat(task_lang, PARAPHRASES, axis=0))  # paraphrases cluster
    ep_lang = instructions[ep_task * PARAPHRASES + rng.integers(0, PARAPHRASES, n_ep)]
    robot_emb = unit(rng.standard_normal((N_ROBOTS, DIMS["embodiment"]), dtype=np.float32))
    task_vis = unit(rng.standard_normal((N_TASKS, DIMS["visual"]), dtype=np.float32))
    ep_vis = unit(task_vis[ep_task] + 0.7 * unit(rng.standard_normal((n_ep, DIMS["visual"]), dtype=np.float32)))
    drift = unit(rng.standard_normal((n_ep, DIMS["visual"]), dtype=np.float32))
    episode = np.repeat(np.arange(n_ep), EPISODE_LEN)[:n]
    t = np.tile(np.arange(EPISODE_LEN, dtype=np.float32), n_ep)[:n]
    noise = unit(rng.standard_normal((n, DIMS["visual"]), dtype=np.float32))
    visual = ep_vis[episode] + 0.02 * t[:, None] * drift[episode] + 0.3 * noise
    blocks = {"visual": visual, "language": ep_lang[episode], "embodiment": robot_emb[ep_robot[episode]]}
    return blocks, episode.astype(np.int64), ep_robot[episode].astype(np.int64)


class NumpyMatmul:
    """Bare numpy top-k: one float32 matmul over the batch, own episode masked, argpartition."""

    def __init__(self, blocks: dict[str, np.ndarray], groups: np.ndarray, w: np.ndarray):
        self.X = np.concatenate([unit(blocks[b]).astype(np.float32) for b in BLOCKS], axis=1)
        self.groups, self.w = groups, w

    def search(self, queries: dict[str, np.ndarray], k: int, exclude_groups: np.ndarray) -> np.ndarray:
        qw = np.concatenate([np.float32(w) * unit(queries[b]) for w, b in zip(self.w, BLOCKS)], axis=1)
        S = qw @ self.X.T  # (Q, N)
        S[self.groups[None, :] == exclude_groups[:, None]] = -np.inf
        top = np.argpartition(-S, k, axis=1)[:, :k]
        order = np.argsort(-np.take_along_axis(S, top, 1), axis=1)
        return np.take_along_axis(top, order, 1)


def best_s(fn, repeats: int) -> float:
    return time_call(fn, repeats, warmup=1).best_s


def single_ms(fn, queries: dict[str, np.ndarray], groups: np.ndarray, n: int) -> float:
    """Median latency of one-query searches over the first n queries, in ms."""
    singles = [({b: queries[b][i : i + 1] for b in BLOCKS}, groups[i : i + 1]) for i in range(n)]
    return time_call(fn, inputs=singles, warmup=1).median_s * 1e3


def recall(found: np.ndarray, exact: np.ndarray) -> float:
    return float(np.mean([len(set(a) & set(b)) / exact.shape[1] for a, b in zip(found, exact)]))


def run_size(n: int, batch: int, n_single: int, threads: int, rng: np.random.Generator) -> None:
    blocks, groups, robots = synthetic_bank(n, rng)
    pick = rng.choice(n, size=batch, replace=False)
    queries = {b: blocks[b][pick] for b in BLOCKS}
    qg, qr = groups[pick], robots[pick]
    weights = RetrievalWeights()
    repeats = 2 if n >= 100_000 else 5

    t0 = time.perf_counter()
    flat = WeightedCosineIndex(blocks, weights, groups=groups, robots=robots, index_type="flat")
    build_flat = time.perf_counter() - t0
    t0 = time.perf_counter()
    hnsw = WeightedCosineIndex(blocks, weights, groups=groups, robots=robots, index_type="hnsw")
    build_hnsw = time.perf_counter() - t0
    raw = NumpyMatmul(blocks, groups, weights.as_array())

    exact = flat.search(queries, K, exclude_groups=qg)
    ref = flat.brute_force_search(queries, K, exclude_groups=qg)
    assert np.array_equal(exact.indices, ref.indices) and np.array_equal(exact.scores, ref.scores)
    raw_top = raw.search(queries, K, qg)
    raw_recall = recall(raw_top, exact.indices)
    hnsw_recall = recall(hnsw.search(queries, K, exclude_groups=qg).indices, exact.indices)

    methods = {
        "numpy matmul": lambda q, g: raw.search(q, K, g),
        "numpy brute_force_search": lambda q, g: flat.brute_force_search(q, K, exclude_groups=g),
        "faiss flat": lambda q, g: flat.search(q, K, exclude_groups=g),
        "faiss hnsw": lambda q, g: hnsw.search(q, K, exclude_groups=g),
    }
    with threadpool_limits(threads):
        batch_ms = {m: best_s(lambda: f(queries, qg), repeats) / batch * 1e3 for m, f in methods.items()}
    with threadpool_limits(1):
        one_ms = {m: single_ms(f, queries, qg, n_single) for m, f in methods.items()}
    cross = {  # each query also excludes its own robot
        "numpy brute_force_search": lambda: flat.brute_force_search(queries, K, exclude_groups=qg, exclude_robots=qr),
        "faiss flat": lambda: flat.search(queries, K, exclude_groups=qg, exclude_robots=qr),
        "faiss hnsw": lambda: hnsw.search(queries, K, exclude_groups=qg, exclude_robots=qr),
    }
    cross_exact = flat.search(queries, K, exclude_groups=qg, exclude_robots=qr).indices
    cross_recall = recall(hnsw.search(queries, K, exclude_groups=qg, exclude_robots=qr).indices, cross_exact)
    with threadpool_limits(threads):
        cross_ms = {m: best_s(f, repeats) / batch * 1e3 for m, f in cross.items()}

    base_b, base_1 = batch_ms["numpy matmul"], one_ms["numpy matmul"]
    print(f"\n{n:,} items x {sum(DIMS.values())} dims; build: flat {build_flat:.2f} s, hnsw {build_hnsw:.2f} s")
    print(f"  {'method':<26} {'batch ms/q':>10} {'ratio':>6}   {'single ms':>9} {'ratio':>6}   recall@5")
    recalls = {"numpy matmul": raw_recall, "faiss hnsw": hnsw_recall}
    for m in methods:
        rec = f"{recalls[m]:.3f}" if m in recalls else "exact"
        print(
            f"  {m:<26} {batch_ms[m]:>10.3f} {base_b / batch_ms[m]:>6.2f}   "
            f"{one_ms[m]:>9.3f} {base_1 / one_ms[m]:>6.2f}   {rec}"
        )
    ref_ms = cross_ms["numpy brute_force_search"]
    print(f"  own robot excluded too (batch ms/q, ratio to brute_force_search; hnsw recall@5 {cross_recall:.3f}):")
    print("  " + ", ".join(f"{m} {v:.3f} ({ref_ms / v:.2f})" for m, v in cross_ms.items()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1_000, 10_000, 100_000])
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--single", type=int, default=16, help="single-query searches timed per method")
    ap.add_argument("--threads", type=int, default=os.cpu_count(), help="BLAS/OpenMP threads for the batches")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    t0 = time.perf_counter()
    print(
        f"top-{K} retrieval, batches of {args.batch} on {args.threads} threads, single queries on 1 thread; "
        "ratio = numpy matmul latency / method latency (> 1: faster than numpy)"
    )
    for n in args.sizes:
        run_size(n, args.batch, args.single, args.threads, rng)
    print(f"\ntotal {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
