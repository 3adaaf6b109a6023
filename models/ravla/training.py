"""Training and evaluation of the retrieval-augmented VLA; runs without Dagster or MLflow.

``train`` takes a ``log_metrics(metrics, step)`` callable (per-epoch ``train/loss`` and
``val/loss``), so the same function backs the Dagster asset, the benchmarks and the tests.

Under ``torchrun`` (``WORLD_SIZE`` > 1) ``train`` is data-parallel: it starts the gloo process group
(once; the caller ends it), wraps the loss in ``DistributedDataParallel`` (rank 0's initial
parameters broadcast, gradients averaged in every backward pass), gives each rank its share of every
epoch's shuffled windows (``DistributedSampler``'s split, padded to equal length), averages the
epoch losses over the ranks and calls ``log_metrics`` on rank 0 only; every rank ends with the same
parameters. Validation is not split: each rank scores the whole set. Without torchrun nothing of this
runs and training is what it always was.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from models.ravla.compatibility import CompatibilityOracle
from models.ravla.configuration_ravla import RAVLAConfig
from models.ravla.memory_bank import MemoryBank
from models.ravla.windows import WindowSet, as_torch
from models.retrieval.index import RetrievalWeights

LogFn = Callable[[dict[str, float], int], None]


@dataclass
class Retrieved:
    """The top-k memory items of each window of a set (fixed: retrieval is not learned)."""

    idx: np.ndarray  # (N, k) item indices
    score: np.ndarray  # (N, k) S_i
    label: np.ndarray  # (N, k) Drake compatibility for the gate: 1, 0 or NaN (not computed)

    def subset(self, rows: np.ndarray) -> Retrieved:
        return Retrieved(self.idx[rows], self.score[rows], self.label[rows])


def retrieve(ws: WindowSet, bank: MemoryBank, cfg: RAVLAConfig) -> Retrieved | None:
    if not cfg.use_retrieval:
        return None
    idx, score = bank.retrieve(
        ws, RetrievalWeights(cfg.alpha, cfg.beta, cfg.gamma), cfg.top_k, per_episode=cfg.items_per_episode
    )
    return Retrieved(idx, score.astype(np.float32), np.full(idx.shape, np.nan, np.float32))


def label_gate(
    ws: WindowSet, ret: Retrieved, bank: MemoryBank, oracle: CompatibilityOracle, budget: int, seed: int = 0
) -> Retrieved:
    """Drake labels for ``budget`` (query, item) pairs of randomly chosen windows (all k items of each)."""
    k = ret.idx.shape[1]
    n_q = min(len(ws), max(0, budget // max(k, 1)))
    rows = np.sort(np.random.default_rng(seed).choice(len(ws), n_q, replace=False)) if n_q else np.zeros(0, int)
    label = ret.label.copy()
    for r in rows:
        q_ep = ws.episodes[ws.episode[r]]
        for j, it in enumerate(ret.idx[r]):
            i_ep = bank.items.episodes[bank.items.episode[it]]
            label[r, j] = float(oracle(q_ep, int(ws.start[r]), i_ep, int(bank.items.start[it])))
    return Retrieved(ret.idx, ret.score, label)


LAGGED_ITEM_KEYS = ("motion", "tool")  # what a lagged item contributes besides its cached encoding


def batch_arrays(
    ws: WindowSet, rows: np.ndarray, bank: MemoryBank | None, ret: Retrieved | None, lagged: bool = False
) -> dict:
    """The arrays of windows ``rows`` and, with retrieval, of their top-k items (``item_*``, (B, k, ...)), their
    scores, gate labels and bank indices (``item_idx``). ``lagged``: of the items only ``LAGGED_ITEM_KEYS``
    (their state encodings come from an ``ItemCache``)."""
    out = {k: v[rows] for k, v in ws.arrays.items()}
    if ret is not None and bank is not None:
        idx = ret.idx[rows]  # (B, k)
        for k, v in bank.items.arrays.items():
            if not lagged or k in LAGGED_ITEM_KEYS:
                out["item_" + k] = v[idx]
        out["item_score"] = ret.score[rows]
        out["item_label"] = ret.label[rows]
        out["item_idx"] = idx.astype(np.int64)
        if not lagged:
            # each item's tool motion expressed on the query's body: (B, W, 3) x (B, k, C, 3) -> (B, k, C, W)
            out["item_dq"] = map_displacements(out["jmap"], out["item_disp"])
    return out


class ItemCache:
    """Every memory item's state encoding s_i and embodiment embedding b_i by ``model`` as it is now, without a
    gradient (``RAVLAConfig.item_encoding == "lagged"``: built at each epoch's start; ``add`` puts a batch's
    items' rows into it as ``item_s``, ``item_b``)."""

    def __init__(self, model, bank: MemoryBank, chunk: int = 8192):
        import torch

        device = next(model.parameters()).device
        keys = model.state_encoder.keys
        s, b = [], []
        with torch.no_grad():
            for a in range(0, len(bank.items), chunk):
                x = {n: torch.from_numpy(np.ascontiguousarray(bank.items.arrays[n][a : a + chunk])).to(device)
                     for n in keys}  # fmt: skip
                s_i, b_i = model.state_encoder(x)
                s.append(s_i)
                b.append(b_i)
        self.s, self.b = torch.cat(s), torch.cat(b)

    def add(self, batch: dict) -> dict:
        idx = batch["item_idx"].to(self.s.device)
        batch["item_s"], batch["item_b"] = self.s[idx], self.b[idx]
        return batch


def lagged_items(cfg: RAVLAConfig, bank: MemoryBank | None, ret: Retrieved | None) -> bool:
    """Whether training batches take their items' encodings from an ``ItemCache``."""
    return cfg.use_retrieval and cfg.item_encoding == "lagged" and bank is not None and ret is not None


def map_displacements(jmap: np.ndarray, disp: np.ndarray) -> np.ndarray:
    """``einsum("bwx,bkcx->bkcw", jmap, disp)`` in float32, bit for bit (the three products summed in the
    same order), in a fifth of the time: the broadcast runs along the long k C axis, not along W."""
    B, k, C, _ = disp.shape
    d = disp.reshape(B, k * C, 3)
    out = jmap[:, :, 0, None] * d[:, None, :, 0]  # (B, W, k C)
    out += jmap[:, :, 1, None] * d[:, None, :, 1]
    out += jmap[:, :, 2, None] * d[:, None, :, 2]
    return np.ascontiguousarray(out.transpose(0, 2, 1), np.float32).reshape(B, k, C, jmap.shape[1])


@dataclass
class History:
    train_loss: list[float] = field(default_factory=list)
    val_loss: list[float] = field(default_factory=list)
    seconds: float = 0.0
    steps: int = 0


def make_optimizer(model, cfg: RAVLAConfig):
    """AdamW of the training preset. ``fused``: the update of every parameter in one kernel (CPU and CUDA),
    the same update as torch's per-parameter loop to float rounding (benchmarks/policy_training.py checks it)
    and 12-18 % off a training step on 2 CPU cores against the ``foreach`` form."""
    import torch

    return torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, fused=True)


def training_step(model, opt, cfg: RAVLAConfig, batch: dict) -> float:
    """One optimizer step on a batch of tensors (loss, backward, gradient clipping, AdamW); returns the loss."""
    import torch

    out = model.loss(batch)
    opt.zero_grad(set_to_none=True)
    out["loss"].backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip, foreach=True)  # bit-equal to the loop
    opt.step()
    return out["loss"].item()


def distributed() -> tuple[int, int]:
    """(rank, world size): under torchrun (``WORLD_SIZE`` > 1) with the gloo process group started if it
    was not; otherwise (0, 1), and torch.distributed is not touched."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group("gloo")  # CPU tensors; rendezvous from torchrun's MASTER_ADDR / MASTER_PORT
    return dist.get_rank(), dist.get_world_size()


class _DataParallel:
    """``model`` as ``training_step`` sees it, its loss through DistributedDataParallel (torchrun only)."""

    def __init__(self, model, rank: int, world: int):
        import torch
        from torch.nn.parallel import DistributedDataParallel

        class LossModule(torch.nn.Module):  # DDP syncs gradients of what runs through its forward
            def __init__(self, m):
                super().__init__()
                self.m = m

            def forward(self, batch):
                return self.m.loss(batch)

        self.model, self.rank, self.world = model, rank, world
        # find_unused_parameters: a batch may leave a branch unused (e.g. the gate without known labels)
        self.ddp = DistributedDataParallel(LossModule(model), find_unused_parameters=True)

    def loss(self, batch):
        return self.ddp(batch)

    def parameters(self):
        return self.model.parameters()

    def train(self, mode: bool = True):
        self.model.train(mode)
        return self

    def shard(self, order: np.ndarray) -> np.ndarray:
        """This rank's share of an epoch's order, as ``DistributedSampler`` (no shuffle: ``order`` is)."""
        from torch.utils.data import DistributedSampler

        return order[list(DistributedSampler(order, num_replicas=self.world, rank=self.rank, shuffle=False))]

    def mean(self, value: float) -> float:
        import torch
        import torch.distributed as dist

        t = torch.tensor([value], dtype=torch.float64)
        dist.all_reduce(t)
        return float(t.item()) / self.world


def _epochs(
    model, opt, cfg: RAVLAConfig, ws, ret, bank, rows: np.ndarray, epochs: int, rng, val, hist, log, step0, dp=None
):
    net = model if dp is None else dp
    lagged = lagged_items(cfg, bank, ret)
    for ep in range(epochs):
        net.train()
        order = rng.permutation(rows)
        if dp is not None:
            order = dp.shard(order)
        losses = []
        cache = ItemCache(model, bank) if lagged else None
        for b in range(0, len(order), cfg.batch_size):
            batch = as_torch(batch_arrays(ws, order[b : b + cfg.batch_size], bank, ret, lagged))
            if cache is not None:
                cache.add(batch)
            losses.append(training_step(net, opt, cfg, batch))
            hist.steps += 1
        hist.train_loss.append(float(np.mean(losses)) if losses else float("nan"))
        if dp is not None:
            hist.train_loss[-1] = dp.mean(hist.train_loss[-1])
        metrics = {"train/loss": hist.train_loss[-1]}
        if val is not None:
            hist.val_loss.append(validation_loss(model, *val, bank))
            metrics["val/loss"] = hist.val_loss[-1]
        if log is not None and (dp is None or dp.rank == 0):
            log(metrics, step0 + ep)


def train(
    cfg: RAVLAConfig,
    train_ws: WindowSet,
    train_ret: Retrieved | None,
    bank: MemoryBank | None,
    seed: int,
    val: tuple[WindowSet, Retrieved | None] | None = None,
    fine_tune: tuple[WindowSet, Retrieved | None] | None = None,
    log_metrics: LogFn | None = None,
):
    """A fresh policy trained on ``train_ws`` (seed: initialization, data order and the 90 % sample),
    then fine-tuned on ``fine_tune`` for ``cfg.fine_tune_epochs`` when given. Returns (model, history).
    Under torchrun: data-parallel over the ranks, ``log_metrics`` called on rank 0 (module docstring)."""
    import torch

    from models.ravla.modeling_ravla import RAVLAPolicy

    if len(train_ws) == 0:
        raise ValueError("no training windows: the source robots' train split is empty")
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    model = RAVLAPolicy(cfg)
    rank, world = distributed()
    dp = _DataParallel(model, rank, world) if world > 1 else None
    opt = make_optimizer(model, cfg)
    n = len(train_ws)
    rows = np.sort(rng.permutation(n)[: max(1, int(round(cfg.train_fraction * n)))])
    hist = History()
    t0 = time.perf_counter()
    _epochs(model, opt, cfg, train_ws, train_ret, bank, rows, cfg.epochs, rng, val, hist, log_metrics, 0, dp)
    if fine_tune is not None and cfg.fine_tune_epochs > 0:
        ft_ws, ft_ret = fine_tune
        if len(ft_ws) == 0:
            raise ValueError("fine-tuning asked for, but the target robots have no few-shot windows")
        _epochs(
            model,
            opt,
            cfg,
            ft_ws,
            ft_ret,
            bank,
            np.arange(len(ft_ws)),
            cfg.fine_tune_epochs,
            rng,
            val,
            hist,
            log_metrics,
            cfg.epochs,
            dp,
        )
    hist.seconds = time.perf_counter() - t0
    model.eval()
    return model, hist


def predict_raw(model, ws: WindowSet, ret: Retrieved | None, bank: MemoryBank | None, batch: int = 512):
    """(chunks in the policy's action space (N, C, W) or (N, C, 7) as decoded, fusion weights (N, k) or (N, 0))."""
    import torch

    from models.ravla.modeling_ravla import out_width

    model.eval()
    acts, weights = [], []
    with torch.no_grad():
        for b in range(0, len(ws), batch):
            rows = np.arange(b, min(b + batch, len(ws)))
            out = model(as_torch(batch_arrays(ws, rows, bank, ret)))
            acts.append(out["actions"].numpy())
            weights.append(out["weights"].numpy())
    if not acts:
        return np.zeros((0, model.cfg.chunk_size, out_width(model.cfg)), np.float32), np.zeros((0, 0), np.float32)
    return np.concatenate(acts), np.concatenate(weights)


def predict(
    model, ws: WindowSet, ret: Retrieved | None, bank: MemoryBank | None, stats: dict | None = None, batch: int = 512
):
    """(normalized chunks (N, C, W) of each window's own robot as decoded, fusion weights (N, k) or (N, 0)).
    A tool-space policy's chunks are decoded through each robot's kinematics (``stats`` required)."""
    acts, weights = predict_raw(model, ws, ret, bank, batch)
    if model.cfg.action_space == "keypose":
        from models.ravla.keypose import decode_keypose_windows

        if stats is None:
            raise ValueError("decoding a keypose policy's chunks needs the normalization statistics")
        acts = decode_keypose_windows(ws, acts, stats) if len(ws) else np.zeros((0, *ws.arrays["actions"].shape[1:]))
    elif model.cfg.action_space == "tool":
        from models.ravla.tool_space import decode_policy_chunks

        if stats is None:
            raise ValueError("decoding a tool-space policy's chunks needs the normalization statistics")
        acts = (
            decode_policy_chunks(ws, acts, stats, model.cfg.ik_orientation)
            if len(ws)
            else np.zeros((0, *ws.arrays["actions"].shape[1:]))
        )
    return acts.astype(np.float32), weights


def window_ape(pred: np.ndarray, ws: WindowSet) -> np.ndarray:
    """(N,) RMS error of each normalized chunk over its valid entries, unclipped."""
    m = ws.arrays["action_mask"]
    sq = ((pred - ws.arrays["actions"]) ** 2) * m
    return np.sqrt(sq.sum((1, 2)) / np.maximum(m.sum((1, 2)), 1))


def validation_loss(model, ws: WindowSet, ret: Retrieved | None, bank: MemoryBank | None) -> float:
    """Masked MSE of the chunks as decoded, in the policy's action space (comparable across decoders)."""
    if len(ws) == 0:
        return float("nan")
    pred, _ = predict_raw(model, ws, ret, bank)
    if model.cfg.tool_like:  # a window set without a mask (built by hand) targets every entry
        goal = ws.arrays["tool"]
        m = ws.arrays["tool_mask"] if "tool_mask" in ws.arrays else np.ones_like(goal, bool)
    else:
        goal, m = ws.arrays["actions"], ws.arrays["action_mask"]
    model.train()
    return float((((pred - goal) ** 2) * m).sum() / max(m.sum(), 1))


def weighted_rcs(
    ws: WindowSet, ret: Retrieved, weights: np.ndarray | None, bank: MemoryBank, oracle: CompatibilityOracle, rows
) -> float:
    """Share of the retrieved experience a prediction used that is compatible with the target (same
    task family and Drake-valid retargeted motion), weighted by the fusion weights (uniform when None)."""
    vals = []
    for r in rows:
        q_ep = ws.episodes[ws.episode[r]]
        k = ret.idx.shape[1]
        w = np.full(k, 1.0 / k) if weights is None or weights.shape[1] == 0 else weights[r]
        comp = np.zeros(k)
        for j, it in enumerate(ret.idx[r]):
            i_ep = bank.items.episodes[bank.items.episode[it]]
            if i_ep.task is not None and i_ep.task == q_ep.task:
                comp[j] = float(oracle(q_ep, int(ws.start[r]), i_ep, int(bank.items.start[it])))
        vals.append(float((w * comp).sum() / max(w.sum(), 1e-12)))
    return float(np.mean(vals)) if vals else float("nan")


def rcs_rows(ws: WindowSet, per_robot: int) -> np.ndarray:
    """A fixed, evenly spread choice of ``per_robot`` windows of each robot of ``ws``."""
    robots = np.array(ws.robots)
    out = []
    for r in sorted(set(robots)):
        idx = np.flatnonzero(robots == r)
        take = np.unique(np.linspace(0, len(idx) - 1, min(per_robot, len(idx))).round().astype(int))
        out.extend(idx[take])
    return np.array(sorted(out), np.int64)
