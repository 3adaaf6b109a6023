"""Benchmark: one training step of the full retrieval-augmented VLA against one BC step.

Run: ``uv run python benchmarks/policy_training.py [--rounds 15] [--steps 6] [--skip-single-thread] [--decompose]
[--items]``

A step is what ``models/ravla/training.py:train`` does per batch: gather the batch (``batch_arrays`` +
``as_torch``: the query windows and, for the full method, their retrieved memory items) from a
``WindowSet`` and a ``MemoryBank``, then ``training_step`` (loss, backward, gradient clipping, AdamW)
at batch 32. The data are synthetic with the real shapes (1280-d visual, 384-d language and
embodiment prompt, the descriptor vector of ``sim_eval.robots.descriptor``, chunk 16, unified width
8) and a small-profile-like structure (7 robots x 5 task families x 6 episodes of 44 ticks, 2 of the
robots targets, so the bank holds 1650 source windows at stride 4 and 4620 windows train at stride 2);
retrieval is the real top-5 ``MemoryBank.retrieve``.

It prints, all measured in this process:

* a check that the step computes what the step before the speed work computed (``Stepper`` with
  ``reference=True``: the model's plain formulas (``RAVLAPolicy.fast = False``: two state-encoder passes,
  the embodiment encoder on every row and even where nothing reads its output (BC-VLA), the gate and item encoder
  on concatenated inputs), per-parameter AdamW
  and clipping, the einsum gather),
  from the same initialization on the same batches and dropout masks (``check_equal``);
* per device setting (CPU at torch's default thread count, CPU on one thread, CUDA when available:
  batch gathered on the CPU and copied over), ms per step and windows/s of the full method
  (``RAVLAConfig()``) and BC (``RAVLAConfig(use_retrieval=False, embodiment_decoder=False)``), before
  and after, and ``full/BC``: the median over interleaved rounds of (full step) / (BC step), goal <= 1.3;
* with ``--decompose``, what each part of the full method adds: BC, BC with the FiLM decoder, retrieval
  without gate and FiLM (the retrieved items' encoding and the fusion), retrieval with the gate, the full method;
* with ``--items``, the full method with each item encoding (``RAVLAConfig.item_encoding``) against BC, the lagged
  one's once-an-epoch rebuild of its ``ItemCache`` (the whole bank through the state encoder) timed apart and
  spread over an epoch's steps (``train_fraction`` of the training windows over the batch size).
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import replace

import numpy as np
import torch

from benchmarks.timing import time_rounds
from models.ravla.configuration_ravla import (
    EE_DELTA_DIM,
    EE_DIM,
    IMAGE_DIM,
    MOTION_DIM,
    PHASE_DIM,
    SCENE_DIM,
    TEXT_DIM,
    TOOL_DIM,
    RAVLAConfig,
)
from models.ravla.keypose import KEYPOSES
from models.ravla.memory_bank import EpisodeStub, MemoryBank
from models.ravla.modeling_ravla import RAVLAPolicy
from models.ravla.training import (
    ItemCache,
    Retrieved,
    batch_arrays,
    lagged_items,
    make_optimizer,
    retrieve,
    training_step,
)
from models.ravla.windows import WindowSet, as_torch

N_ROBOTS, N_TARGET, N_TASKS, EPISODES_PER_TASK, TICKS = 7, 2, 5, 6, 44
TRAIN_STRIDE, MEMORY_STRIDE = 2, 4
FULL = RAVLAConfig()
BC = RAVLAConfig(use_retrieval=False, embodiment_decoder=False)
ITEMS = {  # the full method with each item encoding (``--items``)
    f"full, {mode} items": replace(FULL, item_encoding=mode) for mode in ("per_window", "lagged")
}


def _unit(a: np.ndarray) -> np.ndarray:
    return (a / np.linalg.norm(a, axis=-1, keepdims=True)).astype(np.float32)


def synthetic_windows(cfg: RAVLAConfig, seed: int = 0) -> tuple[WindowSet, WindowSet]:
    """(training windows of every robot at stride 2, memory items: source-robot windows at stride 4)."""
    rng = np.random.default_rng(seed)
    C, W, Ws = cfg.chunk_size, cfg.action_width, cfg.state_width
    dofs = rng.integers(5, Ws, N_ROBOTS)  # arm dims; the gripper takes the last column
    e_vec = rng.normal(size=(N_ROBOTS, cfg.descriptor_dim)).astype(np.float32)
    e_prompt = _unit(rng.normal(size=(N_ROBOTS, TEXT_DIM)))
    task_v = _unit(rng.normal(size=(N_TASKS, IMAGE_DIM)))
    instr = _unit(rng.normal(size=(N_TASKS, 3, TEXT_DIM)))  # 3 paraphrases per task family
    episodes, rows = [], []
    for r in range(N_ROBOTS):
        for t in range(N_TASKS):
            for n in range(EPISODES_PER_TASK):
                episodes.append(EpisodeStub(f"robot{r}/ep{t * EPISODES_PER_TASK + n}", f"robot{r}", f"task{t}"))
                rows += [(len(episodes) - 1, r, t, s) for s in range(0, TICKS, TRAIN_STRIDE)]
    ep, robot, task, start = (np.array(c, np.int64) for c in zip(*rows))
    N = len(ep)
    drift = np.cumsum(rng.normal(0, 0.05, (N, IMAGE_DIM)), 0).astype(np.float32)
    valid = (start[:, None] + np.arange(C)[None]) < TICKS  # (N, C) chunk steps inside the episode
    a_cols = np.zeros((N, W), bool)
    a_cols[:, W - 1] = True
    a_cols[np.arange(W)[None] < dofs[robot][:, None]] = True
    s_mask = np.arange(Ws)[None] < dofs[robot][:, None]
    arrays = {
        "image": np.maximum(task_v[task] + 0.3 * _unit(drift), 0).astype(np.float32),
        "instruction": instr[task, ep % 3],
        "e_vec": e_vec[robot],
        "e_prompt": e_prompt[robot],
        "state": (rng.normal(0, 0.5, (N, Ws)) * s_mask).astype(np.float32),
        "state_mask": s_mask,
        "ee": rng.normal(0, 0.3, (N, EE_DIM)).astype(np.float32),
        "action_mask": valid[:, :, None] & a_cols[:, None, :],
        "motion": (rng.normal(0, 0.3, (N, C, EE_DELTA_DIM)) * valid[:, :, None]).astype(np.float32),
        "residual": (rng.normal(0, 0.5, (N, W)) * a_cols).astype(np.float32),
        "disp": (rng.normal(0, 0.05, (N, C, 3)) * valid[:, :, None]).astype(np.float32),
        "jmap": (rng.normal(0, 1.0, (N, W, 3)) * a_cols[:, :, None]).astype(np.float32),
        "tool": rng.normal(0, 0.05, (N, C, TOOL_DIM)).astype(np.float32),  # tool motion, or keyposes packed
        "scene": rng.normal(0, 0.3, (N, SCENE_DIM)).astype(np.float32),
        "motion_in": rng.normal(0, 0.3, (N, MOTION_DIM)).astype(np.float32),
        "phase": rng.normal(0, 0.3, (N, PHASE_DIM)).astype(np.float32),  # the last rest (keyposes)
        "tool_mask": np.ones((N, C, TOOL_DIM), bool),  # every time of the grid is a target
    }
    if cfg.action_space == "keypose":  # only the packed keyposes' entries (keypose.pack)
        arrays["tool_mask"][:] = False
        arrays["tool_mask"][:, :KEYPOSES, [0, 1, 2, 6]] = True
    arrays["actions"] = (rng.uniform(-1, 1, (N, C, W)) * arrays["action_mask"]).astype(np.float32)
    ws = WindowSet(ep, start, arrays, episodes)
    items = ws.subset(np.flatnonzero((robot >= N_TARGET) & (start % MEMORY_STRIDE == 0)))
    return ws, items


def setup(seed: int = 0) -> tuple[WindowSet, MemoryBank, Retrieved]:
    """Training windows, the memory bank and each window's top-k items, with half the gate labels known."""
    ws, items = synthetic_windows(FULL, seed)
    bank = MemoryBank.build(items)
    ret = retrieve(ws, bank, FULL)
    label = np.random.default_rng(seed).integers(0, 2, ret.label.shape).astype(np.float32)
    label[np.random.default_rng(seed + 1).random(label.shape) < 0.5] = np.nan
    return ws, bank, Retrieved(ret.idx, ret.score, label)


# -- the step, as train() takes it, and the reference it replaced ---------------------------------
def reference_batch(ws: WindowSet, rows: np.ndarray, bank: MemoryBank | None, ret: Retrieved | None) -> dict:
    """The batch as the gather path computed it before the speed work (``item_dq`` by ``np.einsum``)."""
    out = batch_arrays(ws, rows, bank, ret)
    if "item_dq" in out:
        out["item_dq"] = np.einsum("bwx,bkcx->bkcw", out["jmap"], out["item_disp"]).astype(np.float32)
    return out


class Stepper:
    """One method's model, optimizer and batch stream; ``reference``: the pre-speed-work step (the model's
    plain formulas, per-parameter AdamW and clipping, the einsum gather). With lagged item encodings the
    items' encodings come from an ``ItemCache`` as in ``train``, which rebuilds it once an epoch
    (``steps_per_epoch`` steps); ``refresh`` rebuilds it here."""

    def __init__(self, cfg: RAVLAConfig, data, reference: bool, device: str = "cpu", seed: int = 0):
        self.cfg, self.reference, self.device = cfg, reference, torch.device(device)
        self.ws, self.bank, self.ret = data
        torch.manual_seed(seed)
        self.model = RAVLAPolicy(cfg).to(self.device).train()
        self.model.fast = not reference
        if reference:
            self.opt = torch.optim.AdamW(self.model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        else:
            self.opt = make_optimizer(self.model, cfg)
        self.rng = np.random.default_rng(seed)
        self.lagged = lagged_items(cfg, self.bank, self.ret)
        self.steps_per_epoch = max(1, int(np.ceil(cfg.train_fraction * len(self.ws) / cfg.batch_size)))
        self.cache = ItemCache(self.model, self.bank) if self.lagged else None

    def refresh(self) -> None:
        self.cache = ItemCache(self.model, self.bank)

    def batch(self, rows: np.ndarray | None = None) -> dict:
        rows = self.rng.choice(len(self.ws), self.cfg.batch_size, replace=False) if rows is None else rows
        bank, ret = (self.bank, self.ret) if self.cfg.use_retrieval else (None, None)
        if self.lagged:
            arrays = batch_arrays(self.ws, rows, bank, ret, lagged=True)
        else:
            arrays = (reference_batch if self.reference else batch_arrays)(self.ws, rows, bank, ret)
        batch = as_torch(arrays)
        batch = batch if self.device.type == "cpu" else {k: v.to(self.device) for k, v in batch.items()}
        return self.cache.add(batch) if self.cache is not None else batch

    def step(self, rows: np.ndarray | None = None) -> float:
        batch = self.batch(rows)
        if not self.reference:
            return training_step(self.model, self.opt, self.cfg, batch)
        out = self.model.loss(batch)
        self.opt.zero_grad(set_to_none=True)
        out["loss"].backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.grad_clip)
        self.opt.step()
        return out["loss"].item()


def check_equal(data, device: str = "cpu", steps: int = 4) -> dict[str, float]:
    """The step against the reference, from the same initialization on the same batches and dropout
    masks: the gathered batches bit for bit; the loss terms, losses, clipped gradients and parameters of
    every step and the trained model's predictions to float rounding (one state-encoder pass sums the
    weights' gradients in another order). Returns the largest differences and whether the first step's
    loss terms were bit-equal."""
    ws, bank, ret = data
    rows = [np.random.default_rng(100 + i).choice(len(ws), FULL.batch_size, replace=False) for i in range(steps)]
    a, b = Stepper(FULL, data, False, device), Stepper(FULL, data, True, device)
    for k, v in batch_arrays(ws, rows[0], bank, ret).items():
        ref = reference_batch(ws, rows[0], bank, ret)[k]
        assert v.dtype == ref.dtype and np.array_equal(v, ref, equal_nan=True), f"batch key {k}: differs"
    diff = {"loss": 0.0, "grad": 0.0, "param": 0.0, "prediction": 0.0}
    torch.manual_seed(7)
    ta = a.model.loss(a.batch(rows[0]))
    torch.manual_seed(7)
    tb = b.model.loss(b.batch(rows[0]))
    bit_equal = all(torch.equal(ta[n], tb[n]) for n in tb)
    for n in tb:
        d = abs(ta[n].item() - tb[n].item())
        assert d <= 1e-6 * (1 + abs(tb[n].item())), f"loss term {n}: {ta[n].item()} vs {tb[n].item()}"
        diff["loss"] = max(diff["loss"], d)
    for i, r in enumerate(rows):
        torch.manual_seed(1000 + i)  # the same dropout masks in both
        la = a.step(r)
        torch.manual_seed(1000 + i)
        lb = b.step(r)
        a.model.requires_grad_(False), b.model.requires_grad_(False)  # plain tensors to compare
        assert abs(la - lb) <= 1e-5 * (1 + abs(lb)), f"step {i}: loss {la} vs {lb}"
        diff["loss"] = max(diff["loss"], abs(la - lb))
        for (n, pa), pb in zip(a.model.named_parameters(), b.model.parameters()):
            if pb.grad is None:
                assert pa.grad is None, f"{n}: a gradient where the reference has none"
                continue
            d = float((pa.grad - pb.grad).abs().max())
            assert d <= 1e-4 * (1e-3 + float(pb.grad.abs().max())), f"step {i}: gradient of {n} differs by {d}"
            diff["grad"] = max(diff["grad"], d)
            d = float((pa - pb).abs().max())
            # AdamW's first steps divide a gradient by its own size: an element whose gradient is near 0
            # moves by a visible share of lr on rounding alone (1e-5 measured, lr 1e-3)
            assert d <= 0.05 * FULL.lr, f"step {i}: parameter {n} differs by {d}"
            diff["param"] = max(diff["param"], d)
        a.model.requires_grad_(True), b.model.requires_grad_(True)
    a.model.eval(), b.model.eval()
    with torch.no_grad():
        pa, pb = a.model(a.batch(rows[0])), b.model(b.batch(rows[0]))
    for n in pa:
        d = float((pa[n] - pb[n]).abs().max())
        assert d <= 1e-4, f"predicted {n} differs by {d}"
        diff["prediction"] = max(diff["prediction"], d)
    return {**diff, "first-step loss bit-equal": float(bit_equal)}


# -- timing ---------------------------------------------------------------------------------------
def _sync(device: str) -> None:
    if device == "cuda":
        torch.cuda.synchronize()


def interleaved(runs: dict, device: str, rounds: int, steps: int, warmup: int = 3) -> dict:
    """Seconds per step of each ``Stepper`` of ``runs`` (by key), ``steps`` steps a round, in interleaved rounds
    (the order rotates every round), after ``warmup`` untimed steps each."""
    for s in runs.values():
        for _ in range(warmup):
            s.step()

    def steps_of(s: Stepper):
        def run() -> None:
            for _ in range(steps):
                s.step()
            _sync(device)

        return run

    timings = time_rounds(
        {key: steps_of(s) for key, s in runs.items()}, rounds, rotate=True, before=lambda: _sync(device)
    )
    out = {key: [t / steps for t in timing.times_s] for key, timing in timings.items()}
    for key, s in runs.items():  # an epoch's cache rebuild, spread over its steps
        if s.lagged:
            per_step = refresh_seconds(s, device) / s.steps_per_epoch
            out[key] = [t + per_step for t in out[key]]
    return out


def refresh_seconds(s: Stepper, device: str, repeats: int = 5) -> float:
    """Median seconds of one ``ItemCache`` rebuild (the whole bank through the state encoder)."""
    times = []
    for _ in range(repeats):
        _sync(device)
        t0 = time.perf_counter()
        s.refresh()
        _sync(device)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def time_steps(data, device: str, rounds: int, steps: int) -> dict[tuple[str, bool], list[float]]:
    """Seconds per step of (method, reference?) in interleaved rounds."""
    runs = {
        (name, ref): Stepper(cfg, data, ref, device)
        for name, cfg in (("full", FULL), ("bc", BC))
        for ref in (False, True)
    }
    return interleaved(runs, device, rounds, steps)


def summarize(label: str, t: dict[str, list[float]], batch: int) -> list[str]:
    """Table rows: ms per step and windows/s of each method, before and after, with the ratios."""
    med = {k: statistics.median(v) for k, v in t.items()}
    rows = []
    for ref, when in ((True, "before"), (False, "after")):
        ratio = statistics.median(f / b for f, b in zip(t[("full", ref)], t[("bc", ref)]))
        rows.append(
            f"{label:<22} {when:<7} {1e3 * med[('full', ref)]:>9.1f} {1e3 * med[('bc', ref)]:>9.1f} "
            f"{batch / med[('full', ref)]:>11.0f} {batch / med[('bc', ref)]:>11.0f} {ratio:>10.2f}"
        )
    rows.append(
        f"{label:<22} {'speedup':<7} {med[('full', True)] / med[('full', False)]:>8.2f}x "
        f"{med[('bc', True)] / med[('bc', False)]:>8.2f}x   (before / after, per step)"
    )
    return rows


# What each part of the full method adds to a BC step (``--decompose``): each variant is the full method with
# the parts named after it taken out, BC first.
PARTS = {
    "BC": BC,
    "BC + FiLM decoder": replace(BC, embodiment_decoder=True),
    "retrieval: items, fusion": replace(FULL, use_gate=False, embodiment_decoder=False),
    "retrieval + gate": replace(FULL, embodiment_decoder=False),
    "full (retrieval + gate + FiLM)": FULL,
}


def compare_items(data, rounds: int, steps: int) -> list[str]:
    """ms per step of BC and of the full method with each item encoding (``ITEMS``), interleaved, the lagged one's
    cache rebuild spread over an epoch's steps, and each one's median per-round ratio to BC."""
    runs = {"BC": Stepper(BC, data, False), **{name: Stepper(cfg, data, False) for name, cfg in ITEMS.items()}}
    lines = against_bc(interleaved(runs, "cpu", rounds, steps))
    lag = runs["full, lagged items"]
    lines.append(
        f"(the lagged cache: {len(data[1])} items rebuilt once an epoch of {lag.steps_per_epoch} steps, included above)"
    )
    return lines


def decompose(data, rounds: int, steps: int) -> list[str]:
    """ms per step (gather included) of each of ``PARTS``, interleaved, and its median per-round ratio to BC."""
    return against_bc(
        interleaved({name: Stepper(cfg, data, False) for name, cfg in PARTS.items()}, "cpu", rounds, steps)
    )


def against_bc(t: dict[str, list[float]]) -> list[str]:
    """A row per run of ``interleaved``'s timings: median ms per step and the median per-round ratio to ``t["BC"]``."""
    return [
        f"{name:<32} {1e3 * statistics.median(v):>8.2f} ms "
        f"{statistics.median(a / b for a, b in zip(v, t['BC'])):>8.2f} x BC"
        for name, v in t.items()
    ]


def _fmt(diff: dict[str, float]) -> str:
    bits = "yes" if diff.pop("first-step loss bit-equal") else "no"
    return (
        "largest |difference| over 4 steps: "
        + ", ".join(f"{k} {v:.1e}" for k, v in diff.items())
        + f"; first-step loss terms bit-equal: {bits}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--steps", type=int, default=6, help="steps per method per round")
    ap.add_argument("--skip-single-thread", action="store_true")
    ap.add_argument("--decompose", action="store_true", help="also time the full method's parts one by one (CPU)")
    ap.add_argument(
        "--items", action="store_true", help="also time the full method with each item encoding against BC (CPU)"
    )
    args = ap.parse_args()

    t0 = time.perf_counter()
    data = setup()
    ws, bank, ret = data
    print(
        f"{len(ws)} training windows, a bank of {len(bank)} items, top-{FULL.top_k}; "
        f"batch {FULL.batch_size}, chunk {FULL.chunk_size}, width {FULL.action_width}, "
        f"descriptor {FULL.descriptor_dim}-d ({time.perf_counter() - t0:.1f} s to build)"
    )
    default_threads = torch.get_num_threads()
    print("equal to the reference step: " + _fmt(check_equal(data)))
    settings = [(f"cpu, {default_threads} threads", "cpu", default_threads)]
    if not args.skip_single_thread and default_threads != 1:
        settings.append(("cpu, 1 thread", "cpu", 1))
    if torch.cuda.is_available():
        settings.append((f"cuda ({torch.cuda.get_device_name()})", "cuda", default_threads))
    header = (
        f"{'device':<22} {'step':<7} {'full ms':>9} {'BC ms':>9} {'full win/s':>11} {'BC win/s':>11} {'full/BC':>10}"
    )
    lines = [header, "-" * len(header)]
    for label, device, threads in settings:
        torch.set_num_threads(threads)
        if device == "cuda":
            print("cuda: equal to the reference step: " + _fmt(check_equal(data, "cuda")))
        lines += summarize(label, time_steps(data, device, args.rounds, args.steps), FULL.batch_size)
    torch.set_num_threads(default_threads)
    if not torch.cuda.is_available():
        lines.append("no GPU")
    print("\n".join(lines))
    print("full/BC: median over rounds of (full-method step) / (BC step), gather included; goal <= 1.3")
    if args.items:
        print(f"item encodings (cpu, {default_threads} threads, {args.rounds} rounds of {args.steps} steps):")
        print("\n".join(compare_items(data, args.rounds, args.steps)))
    if args.decompose:
        print(f"each part added to BC (cpu, {default_threads} threads, {args.rounds} rounds of {args.steps} steps):")
        print("\n".join(decompose(data, args.rounds, args.steps)))


if __name__ == "__main__":
    main()
