"""Benchmark: memory-bank top-5 retrieval, faiss index vs numpy brute force, at 1k / 10k / 100k items;
with ``--streaming``, a streamed bank of 10k / 100k / 1M items, approximate (IVF-PQ, HNSW) vs exact.

Run: ``uv run python benchmarks/retrieval_index.py [--sizes 1000 10000 100000] [--batch 256]``
and ``uv run python benchmarks/retrieval_index.py --streaming [--sizes 10000 100000 1000000]``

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

``--streaming`` measures what a million-item bank needs. The bank has the policy's default keys
(``--keys shared``: the 28-d scene key of ``models/ravla/memory_bank.py``, language 384, embodiment
54 = ``VECTOR_DIM``; ``--keys frozen`` puts the 1280-d image features in the visual block). It is
generated and built in chunks of 1,000 episodes (``WeightedCosineIndex.from_chunks``), never held
whole in memory, and per size it prints

* the build: seconds and resident memory (VmRSS and its anonymous part, sampled every 10 ms in a
  thread) before and at its peak, so flat RSS shows as a peak that does not grow with the bank;
* ``exact``: the streamed exact scan (``brute_force_search`` over the memory-mapped float32
  vectors, read in 64 MiB row chunks) - the baseline of the ratios;
* ``ivfpq`` at several (nprobe, rerank) settings and ``hnsw`` (up to ``--hnsw-max`` items): top-5
  latency per query in a batch of ``--batch`` (on ``--threads``) and single (median over
  ``--single``, 1 thread), recall@5 against exact with the own episode excluded, and recall@5 with
  the own robot excluded too (cross-embodiment retrieval);
* the load average of the machine before and after, since it is shared.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits  # installed with the project's dependencies (via scikit-learn)

from benchmarks.timing import time_call
from models.retrieval.index import BLOCKS, IVFPQParams, RetrievalWeights, WeightedCosineIndex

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


KEY_DIMS = {  # the policy's bank: RAVLAConfig.retrieval_keys = "shared" (scene key) or "frozen" (image features)
    "shared": {"visual": 28, "language": 384, "embodiment": 54},
    "frozen": {"visual": 1280, "language": 384, "embodiment": 54},
}
EPISODES_PER_CHUNK = 1_000
IVF_SETTINGS = [(8, 64), (16, 128), (32, 256), (32, 512), (64, 1024)]  # (nprobe, rerank) measured per size


def bank_chunks(n: int, dims: dict[str, int], seed: int):
    """The structured synthetic bank of ``synthetic_bank`` with ``dims``, as (blocks, groups, robots) chunks
    of ``EPISODES_PER_CHUNK`` episodes; every chunk's noise has its own seed, so any chunk can be remade."""
    rng = np.random.default_rng(seed)
    n_ep = -(-n // EPISODE_LEN)
    ep_robot = rng.integers(0, N_ROBOTS, n_ep)
    ep_task = rng.integers(0, N_TASKS, n_ep)
    instructions = unit(rng.standard_normal((N_TASKS * PARAPHRASES, dims["language"]), dtype=np.float32))
    task_lang = unit(rng.standard_normal((N_TASKS, dims["language"]), dtype=np.float32))
    instructions = unit(instructions + 2.0 * np.repeat(task_lang, PARAPHRASES, axis=0))
    ep_lang = ep_task * PARAPHRASES + rng.integers(0, PARAPHRASES, n_ep)
    robot_emb = unit(rng.standard_normal((N_ROBOTS, dims["embodiment"]), dtype=np.float32))
    task_vis = unit(rng.standard_normal((N_TASKS, dims["visual"]), dtype=np.float32))
    for c, e0 in enumerate(range(0, n_ep, EPISODES_PER_CHUNK)):
        crng = np.random.default_rng([seed, c])
        eps = np.arange(e0, min(n_ep, e0 + EPISODES_PER_CHUNK))
        m = min(n, (eps[-1] + 1) * EPISODE_LEN) - e0 * EPISODE_LEN
        ep_vis = unit(task_vis[ep_task[eps]] + 0.7 * unit(crng.standard_normal((len(eps), dims["visual"]), np.float32)))
        drift = unit(crng.standard_normal((len(eps), dims["visual"]), dtype=np.float32))
        local = np.repeat(np.arange(len(eps)), EPISODE_LEN)[:m]
        t = np.tile(np.arange(EPISODE_LEN, dtype=np.float32), len(eps))[:m]
        noise = unit(crng.standard_normal((m, dims["visual"]), dtype=np.float32))
        visual = ep_vis[local] + 0.02 * t[:, None] * drift[local] + 0.3 * noise
        episode = eps[local]
        blocks = {
            "visual": visual,
            "language": instructions[ep_lang[episode]],
            "embodiment": robot_emb[ep_robot[episode]],
        }
        yield blocks, episode.astype(np.int64), ep_robot[episode].astype(np.int64)


def rss_mib() -> tuple[float, float]:
    """(VmRSS, RssAnon) of this process in MiB."""
    fields = {}
    with open("/proc/self/status") as f:
        for line in f:
            key, _, value = line.partition(":")
            if key in ("VmRSS", "RssAnon"):
                fields[key] = int(value.split()[0]) / 1024
    return fields["VmRSS"], fields["RssAnon"]


class PeakRSS:
    """Peak (VmRSS, RssAnon) over a ``with`` block, sampled every 10 ms in a thread."""

    def __enter__(self):
        self.before = rss_mib()
        self.peak = self.before
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def _run(self):
        while not self._stop.wait(0.01):
            now = rss_mib()
            self.peak = (max(self.peak[0], now[0]), max(self.peak[1], now[1]))

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        now = rss_mib()
        self.peak = (max(self.peak[0], now[0]), max(self.peak[1], now[1]))


def loadavg() -> str:
    with open("/proc/loadavg") as f:
        return " ".join(f.read().split()[:3])


def run_streaming(n: int, args, workdir: Path) -> None:
    dims = KEY_DIMS[args.keys]
    rng = np.random.default_rng(args.seed + n)
    pick = np.sort(rng.choice(n, size=args.batch, replace=False))
    got: dict[str, list] = {b: [] for b in (*BLOCKS, "groups", "robots")}

    def chunks():  # the bank, keeping the query items as they stream past
        at = 0
        for blocks, g, r in bank_chunks(n, dims, args.seed):
            sel = pick[(pick >= at) & (pick < at + len(g))] - at
            for b in BLOCKS:
                got[b].append(blocks[b][sel])
            got["groups"].append(g[sel])
            got["robots"].append(r[sel])
            at += len(g)
            yield blocks, g, r

    load0 = loadavg()
    with PeakRSS() as mem:
        t0 = time.perf_counter()
        ivf = WeightedCosineIndex.from_chunks(chunks(), workdir / f"ivfpq-{n}", ivfpq=IVFPQParams())
        build_s = time.perf_counter() - t0
    queries = {b: np.concatenate(got[b]) for b in BLOCKS}
    qg, qr = np.concatenate(got["groups"]), np.concatenate(got["robots"])
    p = ivf.ivfpq
    print(
        f"\n{n:,} items x {sum(dims.values())} dims ({args.keys} keys), load average {load0}; ivfpq nlist {p.nlist}, "
        f"{p.nbits}-bit PQ of {ivf._dpad // p.dsub} sub-vectors ({p.visual_subs} visual)"
    )
    print(
        f"  build ivfpq (streamed): {build_s:.1f} s; RSS before {mem.before[0]:.0f} MiB (anon {mem.before[1]:.0f}), "
        f"peak {mem.peak[0]:.0f} MiB (anon {mem.peak[1]:.0f}): +{mem.peak[0] - mem.before[0]:.0f} MiB"
    )

    exact_fn = lambda q, g, r=None: ivf.brute_force_search(q, K, exclude_groups=g, exclude_robots=r)  # noqa: E731
    exact = exact_fn(queries, qg).indices
    cross_exact = exact_fn(queries, qg, qr).indices
    n_single = max(3, args.single // 4) if n >= 1_000_000 else args.single
    reps = 1 if n >= 1_000_000 else 3
    with threadpool_limits(args.threads):
        base_b = best_s(lambda: exact_fn(queries, qg), reps) / args.batch * 1e3
    with threadpool_limits(1):
        base_1 = single_ms(exact_fn, queries, qg, n_single)
    print(f"  {'method':<28} {'batch ms/q':>10} {'ratio':>7}   {'single ms':>9} {'ratio':>7}   recall@5  cross-robot")
    print(f"  {'exact (streamed scan)':<28} {base_b:>10.3f} {1:>7.2f}   {base_1:>9.3f} {1:>7.2f}   exact     exact")

    def report(name, index):
        fn = lambda q, g, r=None: index.search(q, K, exclude_groups=g, exclude_robots=r)  # noqa: E731
        rec = recall(fn(queries, qg).indices, exact)
        cross = recall(fn(queries, qg, qr).indices, cross_exact)
        with threadpool_limits(args.threads):
            b = best_s(lambda: fn(queries, qg), 3) / args.batch * 1e3
        with threadpool_limits(1):
            one = single_ms(fn, queries, qg, args.single)
        print(
            f"  {name:<28} {b:>10.3f} {base_b / b:>7.1f}   {one:>9.3f} {base_1 / one:>7.1f}   {rec:.3f}     {cross:.3f}"
        )

    for nprobe, rerank in IVF_SETTINGS:
        ivf.set_search(nprobe=nprobe, rerank=rerank)
        report(f"ivfpq nprobe {nprobe} rerank {rerank}", ivf)
    ivf.set_search(nprobe=IVFPQParams.nprobe, rerank=IVFPQParams.rerank)
    if n <= args.hnsw_max:
        with PeakRSS() as hmem:
            t0 = time.perf_counter()
            hnsw = WeightedCosineIndex.from_chunks(
                bank_chunks(n, dims, args.seed), workdir / f"hnsw-{n}", index_type="hnsw"
            )
            hbuild = time.perf_counter() - t0
        print(
            f"  build hnsw (streamed, M 16, efConstruction 40): {hbuild:.1f} s; "
            f"RSS peak +{hmem.peak[0] - hmem.before[0]:.0f} MiB (anon +{hmem.peak[1] - hmem.before[1]:.0f})"
        )
        report("hnsw efSearch 128", hnsw)
        del hnsw
    print(f"  RSS now {rss_mib()[0]:.0f} MiB (anon {rss_mib()[1]:.0f}); load average {load0} -> {loadavg()}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=None)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--single", type=int, default=16, help="single-query searches timed per method")
    ap.add_argument("--threads", type=int, default=os.cpu_count(), help="BLAS/OpenMP threads for the batches")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--streaming", action="store_true", help="streamed banks, approximate vs streamed exact")
    ap.add_argument("--keys", choices=sorted(KEY_DIMS), default="shared", help="--streaming: the bank's keys")
    ap.add_argument("--hnsw-max", type=int, default=100_000, help="--streaming: largest bank HNSW is built for")
    ap.add_argument("--workdir", type=Path, default=None, help="--streaming: where the banks are written")
    args = ap.parse_args()
    t0 = time.perf_counter()
    if args.streaming:
        print(
            f"top-{K} retrieval from streamed banks; batches of {args.batch} on {args.threads} threads, single queries "
            "on 1 thread; ratio = exact latency / method latency (> 1: faster than exact)"
        )
        with tempfile.TemporaryDirectory(dir=args.workdir) as tmp:
            for n in args.sizes or [10_000, 100_000, 1_000_000]:
                run_streaming(n, args, Path(tmp))
        print(f"\ntotal {time.perf_counter() - t0:.0f} s")
        return
    rng = np.random.default_rng(args.seed)
    print(
        f"top-{K} retrieval, batches of {args.batch} on {args.threads} threads, single queries on 1 thread; "
        "ratio = numpy matmul latency / method latency (> 1: faster than numpy)"
    )
    for n in args.sizes or [1_000, 10_000, 100_000]:
        run_size(n, args.batch, args.single, args.threads, rng)
    print(f"\ntotal {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
