"""The retrieval-augmented VLA module: equations on hand-computed examples, shapes, masks, and that it learns."""

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from models.ravla.configuration_ravla import (
    EE_DELTA_DIM,
    EE_DIM,
    IMAGE_DIM,
    MOTION_DIM,
    SCENE_DIM,
    TEXT_DIM,
    TOOL_DIM,
    RAVLAConfig,
)
from models.ravla.modeling_ravla import RAVLAPolicy, compatibility_gate, fuse, masked_mean

# The equations are checked on the joint-space variant with today's VLA inputs; the tool-space policy
# on the shared inputs (the default) has its own tests at the end.
SMALL = RAVLAConfig(
    chunk_size=4, d_model=16, d_item=16, top_k=3, dropout=0.0, epochs=1, action_space="joint", inputs="vla"
)
TOOL = replace(SMALL, action_space="tool", inputs="shared")


def _batch(cfg: RAVLAConfig, B: int = 6, seed: int = 0, dof: int = 5) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    C, W, Ws, k = cfg.chunk_size, cfg.action_width, cfg.state_width, cfg.top_k
    r = lambda *s: torch.randn(*s, generator=g)  # noqa: E731
    amask = torch.zeros(B, C, W, dtype=torch.bool)
    amask[:, :, :dof] = True
    amask[:, :, W - 1] = True
    smask = torch.zeros(B, Ws, dtype=torch.bool)
    smask[:, :dof] = True
    q = {
        "image": r(B, IMAGE_DIM),
        "instruction": r(B, TEXT_DIM),
        "e_vec": r(B, cfg.descriptor_dim),
        "e_prompt": r(B, TEXT_DIM),
        "state": r(B, Ws) * smask,
        "state_mask": smask,
        "ee": r(B, EE_DIM),
        "actions": r(B, C, W).clamp(-1, 1) * amask,
        "action_mask": amask,
        "motion": r(B, C, EE_DELTA_DIM),
        "residual": torch.zeros(B, W),
        "disp": r(B, C, 3),
        "jmap": r(B, W, 3),
        "tool": r(B, C, TOOL_DIM) * 0.1,
        "scene": r(B, SCENE_DIM),
        "motion_in": r(B, MOTION_DIM),
    }
    for n, t in list(q.items()):
        q["item_" + n] = torch.stack([t.roll(j + 1, 0) for j in range(k)], 1)
    q["item_dq"] = torch.einsum("bwx,bkcx->bkcw", q["jmap"], q["item_disp"])
    q["item_score"] = r(B, k)
    q["item_label"] = torch.tensor([[1.0, 0.0, math.nan]] * B)[:, :k]
    return q


def test_gate_matches_the_equation_by_hand():
    lin = torch.nn.Linear(4, 1)
    with torch.no_grad():
        lin.weight.copy_(torch.tensor([[1.0, -2.0, 0.5, 3.0]]))
        lin.bias.fill_(-0.25)
    s_t, b = torch.tensor([[1.0]]), torch.tensor([[2.0]])
    s_i, b_i = torch.tensor([[[0.5], [0.0]]]), torch.tensor([[[0.0], [-1.0]]])
    g = compatibility_gate(lin, s_t, s_i, b, b_i)
    # item 0: 1*1 - 2*0.5 + 0.5*2 + 3*0 - 0.25 = 0.75 ; item 1: 1 - 0 + 1 - 3 - 0.25 = -1.25
    expect = [1 / (1 + math.exp(-0.75)), 1 / (1 + math.exp(1.25))]
    assert g.shape == (1, 2)
    assert g[0].tolist() == pytest.approx(expect, rel=1e-6)


def test_fusion_weights_are_gate_times_exp_score_normalized():
    g = torch.tensor([[0.5, 1.0, 0.25]])
    S = torch.tensor([[0.0, math.log(2.0), math.log(4.0)]])
    h = torch.eye(3)[None]
    r, w = fuse(g, S, h)
    # g * exp(S) = [0.5, 2, 1] -> [0.5, 2, 1] / 3.5
    assert w[0].tolist() == pytest.approx([0.5 / 3.5, 2 / 3.5, 1 / 3.5], rel=1e-6)
    assert r[0].tolist() == pytest.approx(w[0].tolist(), rel=1e-6)
    # a large score must not overflow (the softmax form of the same weights)
    _, w_big = fuse(torch.tensor([[1.0, 1.0]]), torch.tensor([[1000.0, 999.0]]), torch.eye(2)[None])
    assert w_big[0].tolist() == pytest.approx([1 / (1 + math.exp(-1)), 1 / (1 + math.exp(1))], rel=1e-6)


def test_a_closed_gate_removes_an_item_and_no_gate_means_softmax_of_scores():
    _, w = fuse(torch.tensor([[0.0, 1.0]]), torch.tensor([[5.0, 0.0]]), torch.eye(2)[None])
    assert w[0, 0] < 1e-3 and w[0, 1] > 0.999
    _, w1 = fuse(torch.ones(1, 2), torch.tensor([[1.0, 0.0]]), torch.eye(2)[None])
    assert w1[0].tolist() == pytest.approx(torch.softmax(torch.tensor([1.0, 0.0]), 0).tolist())


@pytest.mark.parametrize(
    "overrides",
    [{}, {"use_retrieval": False}, {"use_gate": False}, {"embodiment_decoder": False}, {"decoder": "flow"}],
)
def test_shapes_and_outputs_of_every_variant(overrides):
    cfg = replace(SMALL, **overrides)
    torch.manual_seed(0)
    model = RAVLAPolicy(cfg).eval()
    batch = _batch(cfg)
    with torch.no_grad():
        out = model(batch)
    assert out["actions"].shape == (6, cfg.chunk_size, cfg.action_width)
    k = cfg.top_k if cfg.use_retrieval else 0
    assert out["weights"].shape == (6, k) and out["gate"].shape == (6, k)
    if k:
        assert torch.allclose(out["weights"].sum(-1), torch.ones(6))
    if cfg.use_retrieval and not cfg.use_gate:
        assert torch.equal(out["gate"], torch.ones(6, k))
    losses = model.loss(batch)
    assert all(torch.isfinite(v) for v in losses.values())
    if not (cfg.use_retrieval and cfg.use_gate):
        assert float(losses["ret"]) == 0.0


def test_padding_never_changes_the_loss_and_the_residual_is_added():
    cfg = SMALL
    torch.manual_seed(0)
    model = RAVLAPolicy(cfg).eval()
    batch = _batch(cfg)
    base = model.loss(batch)["mse"]
    noisy = dict(batch)
    noisy["actions"] = batch["actions"] + 100.0 * (~batch["action_mask"])  # garbage on padded entries only
    assert model.loss(noisy)["mse"].item() == pytest.approx(base.item())
    with torch.no_grad():
        a0 = model(batch)["actions"]
        shifted = dict(batch, residual=batch["residual"] + 0.5)
        a1 = model(shifted)["actions"]
    assert torch.allclose(a1 - a0, torch.full_like(a0, 0.5), atol=1e-6)


def test_range_regularizer_is_zero_inside_the_range_and_grows_outside():
    m = torch.tensor([[True, True, False]])
    inside = torch.tensor([[0.9, -1.0, 0.0]])
    assert float(masked_mean(torch.relu(inside.abs() - 1) ** 2, m)) == 0.0
    outside = torch.tensor([[1.5, -1.0, 0.0]])
    assert float(masked_mean(torch.relu(outside.abs() - 1) ** 2, m)) == pytest.approx(0.125)


def test_gate_supervision_only_counts_labelled_items():
    cfg = SMALL
    torch.manual_seed(0)
    model = RAVLAPolicy(cfg)
    batch = _batch(cfg)
    batch["item_label"] = torch.full_like(batch["item_score"], math.nan)
    assert model.loss(batch)["ret"].item() == 0.0
    batch["item_label"][:, 0] = 1.0
    assert model.loss(batch)["ret"].item() > 0.0


def test_a_tiny_run_learns():
    cfg = replace(SMALL, lr=5e-3)
    torch.manual_seed(0)
    model = RAVLAPolicy(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr)
    batch = _batch(cfg, B=16)
    first = model.loss(batch)["mse"].item()
    for _ in range(60):
        loss = model.loss(batch)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert model.loss(batch)["mse"].item() < 0.3 * first


def test_config_rejects_bad_values_with_the_field_named():
    with pytest.raises(ValueError, match="retrieval weights"):
        RAVLAConfig(alpha=0.0, beta=0.0, gamma=0.0)
    with pytest.raises(ValueError, match="decoder"):
        RAVLAConfig(decoder="gru")
    with pytest.raises(ValueError, match="unknown field"):
        RAVLAConfig.from_dict({"chunk_size": 4, "nope": 1})
    assert RAVLAConfig(use_retrieval=False, alpha=0, beta=0, gamma=0).use_retrieval is False
    assert RAVLAConfig.from_dict(SMALL.to_dict()) == SMALL
    assert SMALL.flat_params()["policy.top_k"] == "3"
    assert np.isfinite(SMALL.lr)


@pytest.mark.parametrize("overrides", [{}, {"use_retrieval": False}, {"decoder": "flow"}, {"use_gate": False}])
def test_tool_space_policy_predicts_the_time_grid_and_reads_only_shared_inputs(overrides):
    cfg = replace(TOOL, **overrides)
    torch.manual_seed(0)
    model = RAVLAPolicy(cfg).eval()
    batch = _batch(cfg)
    out = model(batch)
    assert out["actions"].shape == (6, cfg.chunk_size, TOOL_DIM)  # tool motion, not joint commands
    # the images, the sentence, the joint state and the embodiment's vector never reach the chunk
    # except through the decoder's FiLM and the gate: without those, changing them changes nothing
    plain = replace(cfg, embodiment_decoder=False, use_gate=False)
    torch.manual_seed(0)
    m2 = RAVLAPolicy(plain).eval()
    other = dict(batch)
    for k in (
        "image",
        "instruction",
        "state",
        "e_vec",
        "e_prompt",
        "item_image",
        "item_instruction",
        "item_state",
        "item_e_vec",
        "item_e_prompt",
    ):
        other[k] = batch[k] + 1.0
    assert torch.allclose(m2(batch)["actions"], m2(other)["actions"], atol=1e-6)
    # ... while the scene vector does
    moved = dict(batch, scene=batch["scene"] + 1.0)
    assert not torch.allclose(m2(batch)["actions"], m2(moved)["actions"], atol=1e-4)
    loss = RAVLAPolicy(cfg).loss(batch)
    assert torch.isfinite(loss["loss"]) and loss["mse"] > 0


def test_tool_space_loss_is_the_mse_to_the_time_grid_and_learns():
    torch.manual_seed(0)
    cfg = replace(TOOL, use_retrieval=False, embodiment_decoder=False, lr=1e-2)
    model = RAVLAPolicy(cfg)
    batch = _batch(cfg)
    model.eval()
    with torch.no_grad():
        pred = model(batch)["actions"]
        mse = model.loss(batch)["mse"]
    assert torch.isclose(mse, ((pred - batch["tool"]) ** 2).mean(), atol=1e-6)  # every grid time counts
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    model.train()
    first = None
    for _ in range(60):
        loss = model.loss(batch)["loss"]
        first = loss.item() if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.2 * first
