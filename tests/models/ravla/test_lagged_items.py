"""Lagged item encodings (``RAVLAConfig.item_encoding = "lagged"``): the item path's equation, the cache that
``train`` rebuilds once an epoch, what a lagged batch gathers, and that the lagged model learns."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from models.ravla.configuration_ravla import RAVLAConfig
from models.ravla.memory_bank import MemoryBank
from models.ravla.modeling_ravla import RAVLAPolicy, compatibility_gate, fuse
from models.ravla.training import ItemCache, batch_arrays, retrieve, train
from models.ravla.windows import as_torch, episode_tensors, window_set

CFG = RAVLAConfig(chunk_size=4, d_model=16, d_item=16, top_k=3, dropout=0.0, epochs=2, item_encoding="lagged")


@pytest.fixture(scope="module")
def data(synthetic):
    tensors = [
        episode_tensors(e, synthetic["info"], synthetic["stats"], CFG)
        for e in synthetic["episodes"]
        if synthetic["splits"][e.uid]["platform"] == "source" and synthetic["splits"][e.uid]["split"] == "train"
    ]
    bank = MemoryBank.build(window_set(tensors, 4, synthetic["features"], CFG))
    ws = window_set(tensors, 2, synthetic["features"], CFG)
    return ws, bank, retrieve(ws, bank, CFG)


def test_the_item_path_is_the_linear_map_of_the_fused_items_with_the_state_encoder_as_it_is(data):
    ws, bank, ret = data
    torch.manual_seed(0)
    model = RAVLAPolicy(CFG).eval()
    batch = as_torch(batch_arrays(ws, np.arange(5), bank, ret))
    s_t, b = model.encode_state(batch)
    r_t, g, w = model.retrieve(batch, s_t, b)
    # by hand: every item through the state encoder, x_i = [s_i; its ee motion; its tool motion], h_i = W x_i,
    # r_t = sum_i w_i h_i with the fusion weights of the gate and the scores
    B, k = ret.idx[:5].shape
    with torch.no_grad():
        items = {n: v.reshape(B * k, *v.shape[2:]) for n, v in batch.items() if n.startswith("item_")}
        s_i, b_i = model.encode_state(items, "item_")
        s_i, b_i = s_i.view(B, k, -1), b_i.view(B, k, -1)
        g_hand = compatibility_gate(model.gate, s_t, s_i, b, b_i, split=False)
        x = torch.cat([s_i, batch["item_motion"].reshape(B, k, -1), batch["item_tool"].reshape(B, k, -1)], -1)
        _, w_hand = fuse(g_hand, batch["item_score"], x)
        r_hand = (w_hand[..., None] * model.item_encoder(x)).sum(1)
    assert torch.allclose(g, g_hand, atol=1e-6) and torch.allclose(w, w_hand, atol=1e-6)
    assert torch.allclose(r_t, r_hand, atol=1e-5)
    # the items' encodings carry no gradient: with the query's own encoding held fixed, r_t reaches the item
    # encoder and the gate but not the state encoder
    model.zero_grad()
    r_items, _, _ = model.retrieve(batch, s_t.detach(), b.detach())
    r_items.sum().backward()
    assert model.item_encoder.weight.grad is not None and model.gate.weight.grad is not None
    assert all(p.grad is None for p in model.state_encoder.parameters())


def test_a_lagged_batch_gathers_the_items_tool_motion_and_indices_and_the_cache_their_encodings(data):
    ws, bank, ret = data
    rows = np.array([0, 3, 4])
    full, lagged = batch_arrays(ws, rows, bank, ret), batch_arrays(ws, rows, bank, ret, lagged=True)
    items = sorted(k for k in lagged if k.startswith("item_"))
    assert items == ["item_idx", "item_label", "item_motion", "item_score", "item_tool"]  # no joint actions, no dq
    assert "item_dq" in full and np.array_equal(lagged["item_idx"], ret.idx[rows])
    torch.manual_seed(0)
    model = RAVLAPolicy(CFG).eval()
    cache = ItemCache(model, bank)
    assert cache.s.shape == (len(bank), model.state_encoder.out_dim) and not cache.s.requires_grad
    with torch.no_grad():  # with the weights the cache was built with, cached and fresh encodings agree
        fresh = model(as_torch(full))["actions"]
        cached = model(cache.add(as_torch(lagged)))["actions"]
    assert torch.allclose(fresh, cached, atol=1e-6)


def test_training_rebuilds_the_cache_once_an_epoch_and_learns(data, monkeypatch):
    ws, bank, ret = data
    import models.ravla.training as T

    built = []

    class Counting(T.ItemCache):
        def __init__(self, model, bank):
            built.append(1)
            super().__init__(model, bank)

    monkeypatch.setattr(T, "ItemCache", Counting)
    model, hist = train(replace(CFG, epochs=6, lr=3e-3), ws, ret, bank, seed=0)
    assert len(built) == 6  # once per epoch, not per step
    assert hist.steps > 6 and hist.train_loss[-1] < hist.train_loss[0]


def test_item_encoding_is_validated_with_the_field_named():
    with pytest.raises(ValueError, match="item_encoding"):
        RAVLAConfig(item_encoding="per_item")
