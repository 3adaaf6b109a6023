"""Anchored keyposes: the anchors are the window's own inputs, an anchor the camera missed gets no weight, the
head adds the decoder's residual to the anchors it picks, and it places a rest at an object it never saw there."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from models.ravla.configuration_ravla import EE_DIM, PHASE_DIM, SCENE_DIM, RAVLAConfig
from models.ravla.keypose import KEYPOSES
from models.ravla.keypose_head import ANCHORS_XY, ANCHORS_Z, AnchoredKeyposes, keypose_anchors
from models.ravla.modeling_ravla import RAVLAPolicy

CFG = RAVLAConfig(
    chunk_size=4,
    d_model=16,
    d_item=16,
    top_k=3,
    dropout=0.0,
    action_space="keypose",
    keypose_head="anchored",
    use_retrieval=False,
    embodiment_decoder=False,
    use_gate=False,
)


def _inputs(B: int = 2) -> dict[str, torch.Tensor]:
    scene = torch.zeros(B, SCENE_DIM)
    scene[:, 2] = scene[:, 5] = 1.0  # object and plate found
    scene[:, 6:8] = torch.tensor([0.3, -0.1])  # object - tool [reach]
    scene[:, 8:10] = torch.tensor([-0.2, 0.4])  # plate - tool
    ee = torch.zeros(B, EE_DIM)
    ee[:, 2] = 0.25  # the tool a quarter reach above the table
    phase = torch.zeros(B, PHASE_DIM)
    phase[:, :3] = torch.tensor([0.05, 0.02, -0.1])  # the last rest, from the tool
    return {"scene": scene, "ee": ee, "phase": phase}


def test_the_anchors_are_the_windows_own_offsets():
    xy, found, z = keypose_anchors(_inputs())
    assert xy.shape == (2, len(ANCHORS_XY), 2) and z.shape == (2, len(ANCHORS_Z))
    torch.testing.assert_close(xy[0], torch.tensor([[0.0, 0.0], [0.3, -0.1], [-0.2, 0.4], [0.05, 0.02]]))
    torch.testing.assert_close(z[0], torch.tensor([0.0, -0.25, -0.1]))  # stay, down to the table, the last rest
    assert found.all()


def _head_picking(j_xy: int, j_z: int) -> AnchoredKeyposes:
    head = AnchoredKeyposes(3, CFG.chunk_size)
    with torch.no_grad():
        head.logits.weight.zero_()
        bias = torch.zeros(KEYPOSES, len(ANCHORS_XY) + len(ANCHORS_Z))
        bias[:, j_xy] = bias[:, len(ANCHORS_XY) + j_z] = 50.0
        head.logits.bias.copy_(bias.flatten())
    return head


def test_a_confident_head_places_every_rest_on_its_anchor_and_nothing_else():
    out = _head_picking(1, 1)(torch.zeros(2, 3), _inputs())  # the object, at the table's height
    assert out.shape == (2, CFG.chunk_size, 7)
    torch.testing.assert_close(out[:, :KEYPOSES, :3], torch.tensor([0.3, -0.1, -0.25]).expand(2, KEYPOSES, 3))
    assert not out[:, KEYPOSES:].any() and not out[..., 3:].any()  # rows past the keyposes, rotation, gripper


def test_an_anchor_the_camera_missed_gets_no_weight():
    batch = _inputs()
    batch["scene"][0, 2] = 0.0  # window 0: no object found (its offset is whatever the buffer held)
    batch["scene"][0, 6:8] = 9.0
    head = _head_picking(1, 0)  # the head wants the object
    w_xy, _ = head.weights(torch.zeros(2, 3), batch)
    assert w_xy[0, :, 1].max() == 0.0 and w_xy[1, :, 1].min() > 0.99
    out = head(torch.zeros(2, 3), batch)
    assert out[0, :KEYPOSES, :2].abs().max() < 1.0  # the missing object's 9.0 does not leak in
    # found exactly at the flag's threshold side: 0.5 is not found, anything above is
    batch["scene"][0, 2] = 0.5
    assert head.weights(torch.zeros(2, 3), batch)[0][0, :, 1].max() == 0.0
    batch["scene"][0, 2] = 0.51
    assert head.weights(torch.zeros(2, 3), batch)[0][0, :, 1].min() > 0.99


def test_the_policy_adds_its_residual_to_the_anchors():
    torch.manual_seed(0)
    model = RAVLAPolicy(CFG).eval()
    batch = _keypose_batch(torch.Generator().manual_seed(0), 5)
    with torch.no_grad():
        c = model.condition(batch)
        expected = model.anchors(c["z"], batch) + model.decoder(c["z"], c["b"])
        torch.testing.assert_close(model(batch)["actions"], expected)
    with pytest.raises(ValueError, match="conditioning z"):
        model.base(batch)


def _keypose_batch(g: torch.Generator, B: int, spread: float = 0.3) -> dict[str, torch.Tensor]:
    """Windows whose first rest is at the object, the second at the plate, the third where the tool is."""
    from models.ravla.configuration_ravla import MOTION_DIM, TEXT_DIM

    r = lambda *s: torch.randn(*s, generator=g)  # noqa: E731
    scene = torch.zeros(B, SCENE_DIM)
    scene[:, 2] = scene[:, 5] = 1.0
    scene[:, 6:10] = spread * r(B, 4)
    ee = torch.zeros(B, EE_DIM)
    ee[:, 2] = 0.2 + 0.05 * r(B)
    tool = torch.zeros(B, CFG.chunk_size, 7)
    tool[:, 0, :2], tool[:, 1, :2] = scene[:, 6:8], scene[:, 8:10]
    tool[:, 0, 2] = tool[:, 1, 2] = -ee[:, 2]
    mask = torch.zeros(B, CFG.chunk_size, 7, dtype=torch.bool)
    mask[:, :KEYPOSES, :3] = mask[:, :KEYPOSES, 6] = True
    return {
        "scene": scene,
        "ee": ee,
        "phase": torch.zeros(B, PHASE_DIM),
        "motion_in": torch.zeros(B, MOTION_DIM),
        "e_vec": torch.zeros(B, CFG.descriptor_dim),
        "e_prompt": torch.zeros(B, TEXT_DIM),
        "tool": tool,
        "tool_mask": mask,
    }


def _fit(cfg: RAVLAConfig, train: dict, steps: int = 300) -> RAVLAPolicy:
    torch.manual_seed(0)
    model = RAVLAPolicy(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _ in range(steps):
        loss = model.loss(train)["mse"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    return model.eval()


def test_it_places_a_rest_at_an_object_further_away_than_any_it_trained_on():
    """Trained on objects within 0.1 reach of the tool, scored on objects 0.5 reach away: the direct head must
    extrapolate its regression, the anchored one only picks the object as it did in training."""
    train = _keypose_batch(torch.Generator().manual_seed(1), 64, spread=0.1)
    test = _keypose_batch(torch.Generator().manual_seed(2), 64, spread=0.5)
    err = {}
    for head in ("direct", "anchored"):
        model = _fit(replace(CFG, keypose_head=head), train)
        with torch.no_grad():
            err[head] = float(((model(test)["actions"] - test["tool"])[test["tool_mask"]] ** 2).mean().sqrt())
    assert err["anchored"] < 0.5 * err["direct"], err
    assert err["anchored"] < 0.05, err


def test_the_head_places_keyposes_only():
    assert RAVLAConfig().anchored  # the default: anchored keyposes
    for space in ("tool", "joint"):  # the head is not read there: no anchors, the time grid or joints as before
        cfg = replace(RAVLAConfig(action_space=space), inputs="shared" if space == "tool" else "vla")
        assert not cfg.anchored and RAVLAPolicy(cfg).anchors is None
    assert RAVLAPolicy(replace(CFG, keypose_head="direct")).anchors is None
    with pytest.raises(ValueError, match="keypose_head must be"):
        RAVLAConfig(keypose_head="pointer")


def test_a_keypose_model_saved_before_the_head_existed_loads_as_it_was_trained():
    saved = {k: v for k, v in replace(CFG, keypose_head="direct").to_dict().items() if k != "keypose_head"}
    old = RAVLAConfig.from_dict(saved)
    assert old.keypose_head == "direct" and RAVLAPolicy(old).anchors is None
    assert RAVLAConfig.from_dict(CFG.to_dict()).anchored  # a config that names its head keeps it
