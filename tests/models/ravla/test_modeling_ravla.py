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
    PHASE_DIM,
    SCENE_DIM,
    TEXT_DIM,
    TOOL_DIM,
    RAVLAConfig,
)
from models.ravla.modeling_ravla import (
    RAVLAPolicy,
    compatibility_gate,
    encode_item,
    fuse,
    gate_bce,
    masked_mean,
    per_distinct_row,
)

# The equations are checked on the joint-space variant with today's VLA inputs; the tool-space policy
# on the shared inputs (the default) has its own tests at the end.
# The item path of seed 000 (every (window, item) pair through the item encoder, the default); the lagged one has
# its own tests (test_lagged_items.py) and joins the fast-against-plain check below.
SMALL = RAVLAConfig(
    chunk_size=4,
    d_model=16,
    d_item=16,
    top_k=3,
    dropout=0.0,
    epochs=1,
    action_space="joint",
    inputs="vla",
    item_encoding="per_window",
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
        "phase": r(B, PHASE_DIM),
        "tool_mask": torch.rand(B, C, TOOL_DIM, generator=g) < 0.5,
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


# -- the speed-only forms compute the plain formulas -------------------------------------------------
def test_split_gate_and_item_encoder_equal_their_concatenated_forms_with_gradients():
    torch.manual_seed(0)
    ds, d, B, k = 6, 4, 5, 3
    gate = torch.nn.Linear(2 * ds + 2 * d, 1)
    parts = [torch.randn(B, ds), torch.randn(B, k, ds), torch.randn(B, d), torch.randn(B, k, d)]
    parts = [p.requires_grad_() for p in parts]
    plain = compatibility_gate(gate, *parts, split=False)
    grads_plain = torch.autograd.grad(plain.square().sum(), [*parts, gate.weight, gate.bias])
    split = compatibility_gate(gate, *parts, split=True)
    grads_split = torch.autograd.grad(split.square().sum(), [*parts, gate.weight, gate.bias])
    assert split.shape == (B, k) and torch.allclose(split, plain, atol=1e-6)
    assert all(torch.allclose(a, b, atol=1e-6) for a, b in zip(grads_split, grads_plain))

    enc = torch.nn.Sequential(torch.nn.Linear(ds + 9, 8), torch.nn.LayerNorm(8), torch.nn.GELU(), torch.nn.Linear(8, 3))
    s_i, recorded = torch.randn(B * k, ds, requires_grad=True), torch.randn(B * k, 9)
    outs = [encode_item(enc, s_i, recorded, split=flag) for flag in (False, True)]
    assert torch.allclose(outs[0], outs[1], atol=1e-6)
    grads = [torch.autograd.grad(o.sum(), [s_i, *enc.parameters()]) for o in outs]
    assert all(torch.allclose(a, b, atol=1e-6) for a, b in zip(*grads))


def test_per_distinct_row_runs_once_per_distinct_row_and_gives_every_rows_value():
    torch.manual_seed(0)
    f = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.LayerNorm(4))
    seen = []
    f.register_forward_hook(lambda _m, inp, _out: seen.append(inp[0].shape[0]))
    robots = torch.randn(3, 3)
    x = robots[torch.tensor([2, 0, 0, 1, 2, 2, 0])]
    y = per_distinct_row(f, x)
    assert seen == [3]  # three robots among seven rows
    assert torch.allclose(y, f(x), atol=1e-6)
    weights = torch.randn(7, 4)  # each row's output weighted differently: its gradient must reach f as its own
    grads = [torch.autograd.grad((out * weights).sum(), list(f.parameters())) for out in (y, f(x))]
    assert all(torch.allclose(a, b, atol=1e-5) for a, b in zip(*grads))
    with pytest.raises(ValueError, match="must not require a gradient"):
        per_distinct_row(f, x.clone().requires_grad_())


@pytest.mark.parametrize(
    "cfg",
    [
        SMALL,
        TOOL,
        replace(TOOL, use_gate=False),
        replace(SMALL, item_encoding="lagged"),
        replace(TOOL, item_encoding="lagged"),
        replace(TOOL, action_space="keypose", keypose_head="anchored"),
        replace(TOOL, action_space="keypose", use_retrieval=False, embodiment_decoder=False),  # BC-VLA: no b read
    ],
    ids=["vla", "tool", "tool-no-gate", "vla-lagged", "tool-lagged", "keypose-anchored", "keypose-bc"],
)
def test_the_fast_model_computes_what_the_plain_formulas_compute(cfg):
    torch.manual_seed(0)
    model = RAVLAPolicy(cfg).train()
    batch = _batch(cfg)
    batch["e_vec"], batch["e_prompt"] = batch["e_vec"][[0, 1, 0, 1, 0, 1]], batch["e_prompt"][[0, 1, 0, 1, 0, 1]]
    for n in ("e_vec", "e_prompt"):  # two robots, so the distinct rows are fewer than the rows
        batch["item_" + n] = torch.stack([batch[n].roll(j + 1, 0) for j in range(cfg.top_k)], 1)
    runs = []
    for fast in (False, True):
        model.fast = fast
        assert model.state_encoder.distinct_rows is fast
        model.zero_grad()
        loss = model.loss(batch)
        loss["loss"].backward()
        with torch.no_grad():
            out = model(batch)
        runs.append((loss, out, {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}))
    (l0, o0, g0), (l1, o1, g1) = runs
    assert l0["ret"].item() > 0 or not (cfg.use_retrieval and cfg.use_gate)  # the gate's labels were read
    assert all(torch.allclose(l0[n], l1[n], atol=1e-6) for n in l0)
    assert all(torch.allclose(o0[n], o1[n], atol=1e-5) for n in o0)
    assert g0.keys() == g1.keys() and all(torch.allclose(g0[n], g1[n], atol=1e-5) for n in g0)


def test_per_distinct_row_goes_the_plain_way_when_the_grouping_does_not_hold():
    f = torch.nn.Linear(3, 2)
    seen = []
    f.register_forward_hook(lambda _m, inp, _out: seen.append(inp[0].shape[0]))
    x = torch.ones(4, 3)
    x[1, 0] = math.nan  # a row that equals no row, itself included: the grouping cannot be verified
    y = per_distinct_row(f, x)
    assert seen == [4]
    assert torch.equal(y[[0, 2, 3]], f(torch.ones(3, 3)).detach()) and torch.isnan(y[1]).all()


def test_the_embodiment_encoder_runs_only_where_something_reads_its_output():
    seen = []
    for cfg, reads in (
        (replace(TOOL, use_retrieval=False, embodiment_decoder=False), False),  # BC-VLA on the shared inputs
        (replace(TOOL, use_retrieval=False), True),  # the FiLM decoder reads b
        (replace(TOOL, embodiment_decoder=False), True),  # the gate reads b and b_i
        (replace(TOOL, embodiment_decoder=False, use_gate=False), False),  # retrieval without gate nor FiLM
        (replace(SMALL, use_retrieval=False, embodiment_decoder=False), True),  # "vla" inputs: b is part of s
    ):
        torch.manual_seed(0)
        model = RAVLAPolicy(cfg).train()
        assert model.reads_embodiment is reads
        calls = []
        model.state_encoder.embodiment.register_forward_hook(lambda *_, calls=calls: calls.append(1))
        model.loss(_batch(cfg))
        seen.append(bool(calls))
        model.fast = False  # the plain formulas compute it either way
        calls.clear()
        model.loss(_batch(cfg))
        assert calls
    assert seen == [False, True, True, False, True]
    with pytest.raises(ValueError, match="part of s"):
        RAVLAPolicy(SMALL).state_encoder(_batch(SMALL), embodiment=False)


def test_gate_loss_is_the_mean_over_known_labels_and_zero_without_any():
    torch.manual_seed(0)
    g = torch.rand(4, 3).clamp(0.05, 0.95).requires_grad_()
    y = torch.tensor([[1.0, 0.0, math.nan]] * 4)
    y[0, 1] = math.nan
    known = torch.isfinite(y)
    loss = gate_bce(g, y)
    gk = g.detach()[known]
    by_hand = -(y[known] * gk.log() + (1 - y[known]) * (1 - gk).log()).mean()
    assert loss.item() == pytest.approx(by_hand.item(), rel=1e-6)
    loss.backward()
    assert torch.all(g.grad[~known] == 0) and torch.all(g.grad[known] != 0)
    assert gate_bce(g, torch.full_like(y, math.nan)).item() == 0.0  # no label known: nothing to learn
    one = torch.full_like(y, math.nan)
    one[2, 2] = 1.0  # exactly one known label: the loss is that element's own
    assert gate_bce(g, one).item() == pytest.approx(-math.log(g[2, 2].item()), rel=1e-6)
