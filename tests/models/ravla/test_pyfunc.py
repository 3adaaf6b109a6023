"""A trained policy logged as an MLflow model reloads with mlflow.pyfunc and, from raw robot rows (a rendered
frame, the instruction, the joint state), predicts the actions the engine predicts from the same rows' features."""

from dataclasses import replace

import numpy as np
import pytest

from models.experiment import tracking as T
from models.experiment.policy_experiment import policy_input_example
from models.ravla.configuration_ravla import RAVLAConfig
from models.ravla.pyfunc import log_policy_model, predict_frame
from models.ravla.training import predict, retrieve
from models.ravla.windows import denormalize_actions

CFG = RAVLAConfig(chunk_size=4, d_model=16, d_item=16, top_k=3, epochs=1, dropout=0.0, action_space="tool")


@pytest.fixture(scope="module")
def trained(tiny_policy):
    p = tiny_policy
    return p["model"], p["bank"], p["targets"], p["prompts"], p["history"]


def _prompts():
    from sim_eval.robots.descriptor import descriptor_for

    return {r: descriptor_for(r).to_prompt() for r in ("panda", "ur5", "so101")}


def test_training_logs_losses_and_is_seeded(synthetic, trained):
    model, bank, targets, _, hist = trained
    assert len(hist.train_loss) == 1 and hist.steps > 0 and np.isfinite(hist.train_loss[0])
    a, w = predict(model, targets, retrieve(targets, bank, CFG), bank, synthetic["stats"])
    assert a.shape == (len(targets), 4, CFG.action_width) and w.shape == (len(targets), 3)


def feature_example(ws, n: int):
    """Rows of the engine's feature input (``INPUT_COLUMNS`` + ``SHARED_COLUMNS``) from ``ws``'s own arrays."""
    import pandas as pd

    from assets.core.feature_keys import EE_POSE, OBS_STATE

    rows = []
    for r in range(min(n, len(ws))):
        e = ws.episodes[ws.episode[r]]
        s = int(ws.start[r])
        rows.append(
            {
                "robot": e.robot,
                "image_features": ws.arrays["image"][r].tolist(),
                "instruction_features": ws.arrays["instruction"][r].tolist(),
                "state": e.raw.features[OBS_STATE][s].tolist(),
                "ee_pose": e.raw.features[EE_POSE][s].tolist(),
                "scene_features": ws.arrays["scene"][r].tolist(),
                "motion_features": ws.arrays["motion_in"][r].tolist(),
            }
        )
    return pd.DataFrame(rows)


def test_mlflow_model_reloads_and_predicts_the_same_actions(tmp_path, synthetic, trained, featurized):
    import mlflow

    from models.ravla.pyfunc import RAW_COLUMNS

    model, bank, targets, prompts, _ = trained
    cfg = T.TrackingConfig(tmp_path / "mlflow")
    cl = T.client(cfg)
    exp = T.experiment_id(cl, "policies", cfg)
    example = policy_input_example(targets, n=3)
    assert set(RAW_COLUMNS) <= set(example.columns) and example["previous_ee_pose"].iloc[0] is None
    with T.tracked_run(cl, exp, "policy", {T.POLICY_TAG: "policy"}) as rid:
        uri = log_policy_model(cl, rid, model, CFG, synthetic["stats"], bank, prompts, example)
    assert cl.get_run(rid).data.tags[T.MODEL_URI_TAG] == uri
    assert cl.get_run(rid).info.status == "FINISHED"
    loaded = mlflow.pyfunc.load_model(uri)
    out = loaded.predict(example)
    feats = featurized(example, synthetic["stats"])
    here = predict_frame(model, CFG, synthetic["stats"], prompts, bank, feats)
    for a, b in zip(out["actions"], here["actions"]):
        assert np.allclose(np.asarray(a, float), np.asarray(b, float), atol=1e-6)
    # and both equal the chunk the experiment decodes for a window with the same features
    ws = targets.subset(np.arange(len(example)))
    for key, col in (("image", "image_features"), ("instruction", "instruction_features")):
        ws.arrays[key] = np.stack(feats[col].to_list()).astype(np.float32)
    ws.arrays["scene"] = np.stack(feats["scene_features"].to_list())
    ws.arrays["motion_in"] = np.stack(feats["motion_features"].to_list())
    pred, _ = predict(model, ws, retrieve(ws, bank, CFG), bank, synthetic["stats"])
    for r in range(len(ws)):
        e = ws.episodes[ws.episode[r]]
        assert np.allclose(
            np.asarray(out["actions"][r], float), denormalize_actions(e, pred[r], synthetic["stats"]), atol=1e-5
        )
    version = T.register_version(cl, "xembody-policy", rid)
    assert cl.get_model_version("xembody-policy", version).source == uri


def test_logging_wants_raw_rows(tmp_path, synthetic, trained):
    model, bank, targets, prompts, _ = trained
    cl = T.client(T.TrackingConfig(tmp_path / "mlflow"))
    with pytest.raises(ValueError, match=r"lacks the raw column\(s\) \['image', 'instruction'\]"):
        log_policy_model(cl, "r", model, CFG, synthetic["stats"], bank, prompts, feature_example(targets, 1))


def test_model_input_errors_are_named(synthetic, trained):
    model, bank, targets, prompts, _ = trained
    example = feature_example(targets, n=1)
    from models.ravla.windows import PolicyInputError

    with pytest.raises(PolicyInputError, match=r"missing column\(s\) \['ee_pose'\]"):
        predict_frame(model, CFG, synthetic["stats"], prompts, bank, example.drop(columns=["ee_pose"]))
    no_stats = {"groups": {k: v for k, v in synthetic["stats"]["groups"].items() if not k.startswith("so101")}}
    with pytest.raises(PolicyInputError, match="no normalization stats for robot 'so101'"):
        predict_frame(model, CFG, no_stats, prompts, bank, example)
    narrow = replace(CFG, action_width=5)
    with pytest.raises(PolicyInputError, match="acts in 6 dims > action_width 5"):
        predict_frame(model, narrow, synthetic["stats"], prompts, bank, example)


def test_a_policy_folder_keeps_what_decoding_reads_of_the_statistics(tmp_path, synthetic, trained):
    """The body clock's speed model and the keypose timing law travel with the weights: a served tool-space
    policy runs on the clock it was trained and scored on (before, the folder kept the groups only)."""
    from models.ravla.body_speed import BODY_CLOCK_KEY, clock_factor
    from models.ravla.keypose import LAW_KEY, law_of
    from models.ravla.pyfunc import PolicyFolder

    model, bank, _, prompts, _ = trained
    clock = {"slope": 0.5, "intercept": -1.0, "reference": 0.3, "clamp": False, "measured": {"panda": 0.2}}
    stats = {**synthetic["stats"], BODY_CLOCK_KEY: clock, LAW_KEY: {"scale": 3.1, "floor_s": 0.4, "dwell_s": 0.3}}
    before = clock_factor(stats, "so101")
    assert before != 1.0
    PolicyFolder(model, CFG, stats, prompts, bank).save(tmp_path / "p")
    back = PolicyFolder.load(tmp_path / "p").stats
    assert clock_factor(back, "so101") == pytest.approx(before)
    assert law_of(back).scale == 3.1 and law_of(back).floor_s == 0.4
    assert back["groups"] == synthetic["stats"]["groups"]
