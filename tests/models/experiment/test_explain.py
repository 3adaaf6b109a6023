"""`xembody explain`: the numbers are the model's own retrieval, gate and fusion weights, drawn in one image."""

from dataclasses import replace

import numpy as np
import pytest

from models.experiment.explain import (
    DPI,
    PANEL_IN,
    _tick_list,
    download_policy,
    explain_window,
    format_explanation,
    load_policy,
    render_explanation,
)
from models.ravla.configuration_ravla import RAVLAConfig
from models.ravla.memory_bank import MemoryBank
from models.ravla.pyfunc import save_policy_folder
from models.ravla.training import batch_arrays, predict_raw, retrieve, train
from models.ravla.windows import as_torch, episode_tensors, window_set
from models.retrieval.index import RetrievalWeights

CFG = RAVLAConfig(chunk_size=4, d_model=16, d_item=16, top_k=3, epochs=1, dropout=0.0, alpha=1.0, beta=0.5, gamma=2.0)


def _prompts(feats):
    from sim_eval.robots.descriptor import descriptor_for

    return {r: feats.t(descriptor_for(r).to_prompt()) for r in ("panda", "ur5", "so101")}


@pytest.fixture(scope="module")
def trained(synthetic, tmp_path_factory):
    """A policy trained one epoch on the synthetic source robots, saved as a model folder and reloaded."""
    tensors = {e.uid: episode_tensors(e, synthetic["info"], synthetic["stats"], CFG) for e in synthetic["episodes"]}

    def role(platform, split):
        s = synthetic["splits"]
        return [t for u, t in tensors.items() if s[u]["platform"] == platform and s[u]["split"] == split]

    feats = synthetic["features"]
    bank = MemoryBank.build(window_set(role("source", "train"), 4, feats, CFG))
    train_ws = window_set(role("source", "train"), 2, feats, CFG)
    model, _ = train(CFG, train_ws, retrieve(train_ws, bank, CFG), bank, seed=0)
    targets = window_set(role("target", "test"), 8, feats, CFG)
    folder = tmp_path_factory.mktemp("model") / "policy"
    save_policy_folder(folder, model, CFG, synthetic["stats"], bank, _prompts(feats))
    return model, bank, targets, load_policy(folder)


def test_numbers_are_the_models_retrieval_gate_and_fusion_weights(synthetic, trained):
    import torch

    model, bank, targets, policy = trained
    row = 1
    ex = explain_window(policy, targets, row, synthetic["info"])
    assert ex.uid == targets.episodes[targets.episode[row]].uid and ex.tick == int(targets.start[row])
    assert ex.robot == "so101" and ex.instruction == synthetic["info"][ex.uid]["instruction"]
    assert (ex.alpha, ex.beta, ex.gamma) == (1.0, 0.5, 2.0) and ex.use_gate
    # the items are what the bank retrieves for this window at test time (own robot and episode excluded) ...
    idx, S = bank.retrieve(targets, RetrievalWeights(1.0, 0.5, 2.0), CFG.top_k, per_episode=CFG.items_per_episode)
    assert [it.item for it in ex.items] == idx[row].tolist()
    assert np.allclose([it.score for it in ex.items], S[row], atol=1e-6)
    assert all(it.robot != "so101" for it in ex.items)
    # ... S_i is its weighted cosines ...
    comps = np.array([[it.visual, it.language, it.embodiment] for it in ex.items])
    assert np.all(np.abs(comps) <= 1 + 1e-6)
    assert np.allclose(comps @ [1.0, 0.5, 2.0], S[row], atol=1e-5)
    for it in ex.items:
        assert it.uid == bank.uids[it.item] and it.tick == int(bank.items.start[it.item])
        assert it.instruction == synthetic["info"][it.uid]["instruction"]
    # ... and g_i, w_i are the trained model's (the in-memory one, not the reloaded copy)
    ret = retrieve(targets, bank, CFG)
    with torch.no_grad():
        out = model(as_torch(batch_arrays(targets, np.array([row]), bank, ret)))
    gate = np.array([it.gate for it in ex.items])
    weight = np.array([it.weight for it in ex.items])
    assert np.allclose(gate, out["gate"][0].numpy(), atol=1e-6)
    _, w = predict_raw(model, targets, ret, bank)
    assert np.allclose(weight, w[row], atol=1e-6) and np.isclose(weight.sum(), 1.0)
    assert np.allclose(weight, gate * np.exp(S[row]) / (gate * np.exp(S[row])).sum(), atol=1e-5)


def test_image_shows_the_query_and_every_item(tmp_path, synthetic, trained):
    from matplotlib.image import imread

    _, _, targets, policy = trained
    ex = explain_window(policy, targets, 0, synthetic["info"])
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 255, (96, 128, 3), dtype=np.uint8) for _ in range(3)] + [None]  # last: no camera
    out = render_explanation(ex, frames, tmp_path / "sub/explain.png", title="run abc")
    img = imread(out)
    k = CFG.top_k
    assert img.shape[:2] == (round(PANEL_IN[1] * DPI), round(PANEL_IN[0] * DPI) * (k + 1))
    assert img[..., :3].std() > 0.05  # not blank: the frames are drawn
    with pytest.raises(ValueError, match=r"frames: expected 4 \(the query and 3 items\), got 2"):
        render_explanation(ex, frames[:2], tmp_path / "x.png")
    table = format_explanation({**ex.to_dict(), "image": str(out), "warnings": ["w1"]})
    assert all(f"{it.uid} @ {it.tick}" in table for it in ex.items)
    assert f"image: {out}" in table and "warning: w1" in table and f"{ex.items[0].weight:.3f}" in table


def test_errors_are_named(synthetic, trained):
    _, _, targets, policy = trained
    with pytest.raises(ValueError, match=r"row 99 is out of range: the window set has \d+ window"):
        explain_window(policy, targets, 99)

    class NoRetrieval:
        cfg = replace(CFG, use_retrieval=False)
        bank = None

    with pytest.raises(ValueError, match="does not retrieve"):
        explain_window(NoRetrieval(), targets, 0)
    assert _tick_list([0, 2, 4]) == "0, 2, 4"
    assert _tick_list(list(range(0, 40, 2))) == "0, 2, ..., 38 (every 2)"


@pytest.mark.slow
def test_model_downloaded_from_mlflow_explains_the_same(tmp_path, synthetic, trained, capsys):
    from models.experiment import tracking as T
    from models.experiment.policy_experiment import policy_input_example
    from models.ravla.pyfunc import log_policy_model
    from pipelines.app.cli import main

    model, bank, targets, policy = trained
    cfg = T.TrackingConfig(tmp_path / "mlflow")
    cl = T.client(cfg)
    exp = T.experiment_id(cl, "xembody", cfg)
    with T.tracked_run(cl, exp, "policy", {T.POLICY_TAG: "policy", T.METHOD_TAG: T.PROPOSED}) as rid:
        log_policy_model(
            cl,
            rid,
            model,
            CFG,
            synthetic["stats"],
            bank,
            _prompts(synthetic["features"]),
            policy_input_example(targets),
        )
    with T.tracked_run(cl, exp, "bc", {T.POLICY_TAG: "policy", T.METHOD_TAG: "BC-VLA"}) as bare:
        pass
    reloaded = load_policy(download_policy(cl, rid, tmp_path / "dl"))
    a, b = explain_window(reloaded, targets, 2), explain_window(policy, targets, 2)
    assert [it.item for it in a.items] == [it.item for it in b.items]
    for key in ("score", "gate", "weight"):
        assert np.allclose([getattr(it, key) for it in a.items], [getattr(it, key) for it in b.items], atol=1e-6)
    with pytest.raises(ValueError, match="run 'nope': no such MLflow run"):
        download_policy(cl, "nope", tmp_path / "dl2")
    with pytest.raises(ValueError, match=r"\(BC-VLA\) logged no policy model \(no 'xembody.model_uri' tag\)"):
        download_policy(cl, bare, tmp_path / "dl3")
    # the CLI prints the same message and exits 2
    (tmp_path / "data/prepared/small").mkdir(parents=True)
    argv = ["explain", bare, "so101/ep1", "0", "--data", str(tmp_path / "data"), "--tracking", str(tmp_path / "mlflow")]
    assert main(argv) == 2
    assert "logged no policy model" in capsys.readouterr().err
