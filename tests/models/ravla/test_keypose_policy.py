"""A keypose policy end to end on the synthetic episodes: it trains on keyposes packed in the tool layout
(only their entries are targets), its chunks decode through each body's IK and the fitted timing law, and
the logged MLflow model, given the robot's joint log, answers what the experiment decodes for the window (with
the anchored head: the served model finds the same anchors in its observation)."""

from __future__ import annotations

import numpy as np
import pytest

from models.ravla.configuration_ravla import RAVLAConfig
from models.ravla.keypose import KEYPOSES, LAW_KEY

# the anchored head (the one the tables report; test_keypose_head.py covers the direct one's forward and loss)
CFG = RAVLAConfig(
    chunk_size=4, d_model=16, d_item=16, top_k=3, epochs=1, dropout=0.0, action_space="keypose", keypose_head="anchored"
)
LAW = {"scale": 3.1, "floor_s": 0.4, "dwell_s": 0.3}


@pytest.fixture(scope="module")
def law_stats(synthetic):
    return {**synthetic["stats"], LAW_KEY: LAW}


def test_only_the_keyposes_are_targets(tiny_policy):
    ws = tiny_policy["targets"]
    m = ws.arrays["tool_mask"]
    assert m[:, :KEYPOSES][..., [0, 1, 2, 6]].all() and not m[:, KEYPOSES:].any() and not m[..., 3:6].any()
    assert np.isfinite(tiny_policy["history"].train_loss).all()


def test_the_chunks_decode_through_each_body(tiny_policy, law_stats):
    from models.ravla.training import predict, retrieve

    model, bank, ws = tiny_policy["model"], tiny_policy["bank"], tiny_policy["targets"]
    pred, _ = predict(model, ws, retrieve(ws, bank, CFG), bank, law_stats)
    assert pred.shape == ws.arrays["actions"].shape and np.isfinite(pred).all()
    with pytest.raises(KeyError, match="timing law"):
        predict(model, ws, retrieve(ws, bank, CFG), bank, {k: v for k, v in law_stats.items() if k != LAW_KEY})


def test_the_logged_model_answers_what_the_experiment_decodes(tmp_path, tiny_policy, law_stats, featurized):
    import mlflow

    from models.experiment import tracking as T
    from models.experiment.policy_experiment import policy_input_example
    from models.ravla.pyfunc import log_policy_model
    from models.ravla.training import predict, retrieve
    from models.ravla.windows import denormalize_actions

    model, bank, targets, prompts = (tiny_policy[k] for k in ("model", "bank", "targets", "prompts"))
    rows = np.flatnonzero(targets.start > 8)[:3]  # windows with a joint log behind them
    ws = targets.subset(rows)
    example = policy_input_example(ws, n=3)
    cfg = T.TrackingConfig(tmp_path / "mlflow")
    cl = T.client(cfg)
    with T.tracked_run(cl, T.experiment_id(cl, "policies", cfg), "policy", {T.POLICY_TAG: "policy"}) as rid:
        uri = log_policy_model(cl, rid, model, CFG, law_stats, bank, prompts, example)
    out = mlflow.pyfunc.load_model(uri).predict(example)
    feats = featurized(example, law_stats)
    for key, col in (("image", "image_features"), ("instruction", "instruction_features")):
        ws.arrays[key] = np.stack(feats[col].to_list()).astype(np.float32)
    ws.arrays["scene"] = np.stack(feats["scene_features"].to_list())
    ws.arrays["motion_in"] = np.stack(feats["motion_features"].to_list())
    # the rest the served model finds in the joint log is the one training read: when, and the arm's joints there
    rest = np.stack(feats["rest_features"].to_list())
    np.testing.assert_allclose(rest[:, 3], ws.arrays["phase"][:, 3], atol=1e-6)
    for r in range(len(ws)):
        e, t = ws.episodes[ws.episode[r]], int(ws.arrays["rest_tick"][r])
        np.testing.assert_allclose(
            feats["rest_state"].iloc[r], e.raw.features["observation.state"][t, : len(feats["rest_state"].iloc[r])]
        )
    ws.arrays["phase"] = rest  # the synthetic tool poses are not their joints' FK: the offsets come from the FK
    pred, _ = predict(model, ws, retrieve(ws, bank, CFG), bank, law_stats)
    for r in range(len(ws)):
        e = ws.episodes[ws.episode[r]]
        np.testing.assert_allclose(
            np.asarray(out["actions"][r], float), denormalize_actions(e, pred[r], law_stats), atol=1e-4
        )


def test_rows_past_the_episodes_end_keep_to_the_velocity_limits(tiny_policy, law_stats, synthetic):
    """A window near its episode's end has rows past it (masked out of APE). They are decoded as the path goes
    on, not zeroed: a zero normalized action is the middle of every joint range, a jump the validator (and a
    robot) would see; that made every learned keypose method's chunks fail Drake at the same rate."""
    from assets.core.feature_keys import OBS_STATE
    from models.ravla.tool_space import VELOCITY_HEADROOM
    from models.ravla.training import predict, retrieve
    from models.ravla.windows import denormalize_actions, episode_tensors, window_set
    from sim_eval.kinematics import kinematics_for

    model, bank = tiny_policy["model"], tiny_policy["bank"]
    eps = [e for e in synthetic["episodes"] if e.robot == "so101"]
    ws = window_set([episode_tensors(e, synthetic["info"], law_stats, CFG) for e in eps], 2, synthetic["features"], CFG)
    past = np.flatnonzero(~ws.arrays["action_mask"][:, :, 0].all(1))
    assert len(past) >= len(eps)  # every episode's last windows run past its end
    ws = ws.subset(past)
    pred, _ = predict(model, ws, retrieve(ws, bank, CFG), bank, law_stats)
    for r in range(len(ws)):
        e = ws.episodes[ws.episode[r]]
        kin = kinematics_for(e.robot)
        q = denormalize_actions(e, pred[r], law_stats)[:, : kin.dof]
        q0 = e.raw.features[OBS_STATE][int(ws.start[r]), : kin.dof]
        speed = np.abs(np.diff(np.vstack([q0, q]), axis=0)) * e.rate_hz / kin.velocity
        assert speed.max() <= VELOCITY_HEADROOM + 1e-6, (e.uid, int(ws.start[r]), speed.max())
