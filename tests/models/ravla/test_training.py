"""The training entry (``models.ravla.training``) under torchrun: data-parallel over two CPU processes,
every rank ends with the same parameters and only rank 0 logs."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pipelines.app.ui import group_alive, stop_groups

REPO = Path(__file__).resolve().parents[3]


def _stop(proc: subprocess.Popen) -> None:
    """End the process group of ``proc``, then check that no process of it is left."""
    stop_groups([proc], timeout_s=30)
    assert not group_alive(proc.pid), f"process group {proc.pid} outlived torchrun"


# -- torchrun: the training entry, data-parallel over two CPU processes -------------------------------------
DDP_WORKER = r"""
import hashlib, json, sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from benchmarks.policy_training import FULL, setup
from models.ravla.modeling_ravla import RAVLAPolicy
from models.ravla.training import distributed, train

out = Path(sys.argv[1])
ws, bank, ret = setup(0)  # synthetic windows with the real shapes, a real memory bank and top-k retrieval
rows = np.arange(0, len(ws), 41)[:100]
cfg = replace(FULL, epochs=2, batch_size=16)


def digest(model):
    return hashlib.sha256(b"".join(p.detach().numpy().tobytes() for p in model.parameters())).hexdigest()


torch.manual_seed(3)
initial = digest(RAVLAPolicy(cfg))
logged = []
model, hist = train(
    cfg, ws.subset(rows), ret.subset(rows), bank, seed=3, val=(ws.subset(rows[:20]), ret.subset(rows[:20])),
    log_metrics=lambda m, step: logged.append([step, m]),
)
rank, world = distributed()
doc = {"world": world, "initial": initial, "final": digest(model), "loss": hist.train_loss,
       "val": hist.val_loss, "steps": hist.steps, "logged": logged}
(out / f"rank{rank}.json").write_text(json.dumps(doc))
dist.destroy_process_group()
"""


@pytest.mark.slow
def test_torchrun_trains_data_parallel_and_every_rank_ends_with_the_same_parameters(tmp_path):
    import json

    script = tmp_path / "ddp_worker.py"
    script.write_text(DDP_WORKER)
    cmd = [
        str(Path(sys.executable).with_name("torchrun")),
        "--standalone",
        "--nproc_per_node=2",
        str(script),
        str(tmp_path),
    ]
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True
    )
    try:
        output, _ = proc.communicate(timeout=300)
    finally:
        _stop(proc)
    assert proc.returncode == 0, output.decode()[-4000:]
    r0, r1 = (json.loads((tmp_path / f"rank{r}.json").read_text()) for r in (0, 1))
    assert r0["world"] == r1["world"] == 2
    assert r0["final"] == r1["final"] != r0["initial"]  # trained, and the ranks agree bit for bit
    assert r0["loss"] == r1["loss"] and all(
        math.isfinite(v) for v in r0["loss"]
    )  # the epoch loss averaged over the ranks
    # 90 of the 100 windows (train_fraction) split over 2 ranks at batch 16: 3 steps per epoch on each
    assert r0["steps"] == r1["steps"] == 2 * 3
    assert [s for s, _ in r0["logged"]] == [0, 1] and r1["logged"] == []  # only rank 0 logs
    assert r0["logged"][1][1]["train/loss"] == r0["loss"][1] and r0["val"] == r1["val"]
    print(f"\ntorchrun, 2 ranks, 2 epochs: {time.perf_counter() - t0:.1f} s")
