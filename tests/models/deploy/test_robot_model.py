"""The logged policy model takes what a robot has (a frame, the instruction, the joint state) and answers the
chunk the engine answers for the training features of the same inputs, in-process and served over HTTP."""

import numpy as np
import pytest

from models.ravla.configuration_ravla import RAVLAConfig
from models.ravla.pyfunc import predict_frame
from models.ravla.windows import PolicyInputError

CFG = RAVLAConfig(chunk_size=4, d_model=16, d_item=16, top_k=3, epochs=1, dropout=0.0)
ROBOTS = ("panda", "ur5", "so101")
Q0 = np.array([0.1, 0.4, -0.5, 0.3, 0.2])  # so101, inside its joint limits


@pytest.fixture(scope="module")
def logged(logged_policy):
    return logged_policy


def _frame(q=Q0, gripper=1.0):
    from pydrake.math import RigidTransform

    from assets.generator.scene import scene_for

    poses = {"cube_red": RigidTransform([0.22, 0.06, 0.02]), "target_blue": RigidTransform([0.24, -0.08, 0.002])}
    return scene_for("so101").render(np.asarray(q, float), gripper, poses)


def _rows():
    """Two so101 rows: the bare minimum (tool pose by FK, no motion, registered camera), and a full one."""
    import pandas as pd

    from models.deploy.observation import encode_image, tool_pose

    q1 = Q0 + 0.05
    return pd.DataFrame(
        [
            {
                "robot": "so101",
                "image": encode_image(_frame()),
                "instruction": "put the red cube on the blue plate",
                "state": Q0.tolist(),
            },
            {
                "robot": "so101",
                "image": encode_image(_frame(q1, 0.4)),
                "instruction": "push the red cube to the left",
                "state": q1.tolist(),
                "ee_pose": tool_pose("so101", q1).tolist(),
                "previous_ee_pose": tool_pose("so101", Q0).tolist(),
                "gripper_command": 0.4,
            },
        ]
    )


def _check_chunks(out, n):
    from sim_eval.robots.descriptor import descriptor_for

    d = descriptor_for("so101")
    assert len(out["actions"]) == n and len(out["actions_clipped"]) == n
    for raw, clipped in zip(out["actions"], out["actions_clipped"]):
        raw, clipped = np.asarray(list(raw), float), np.asarray(list(clipped), float)
        assert raw.shape == clipped.shape == (CFG.chunk_size, 6) and np.isfinite(clipped).all()
        assert (clipped[:, :5] >= np.asarray(d.joint_lower) - 1e-12).all()
        assert (clipped[:, :5] <= np.asarray(d.joint_upper) + 1e-12).all()
        assert np.allclose(clipped, np.clip(raw, d.joint_lower + [-np.inf], d.joint_upper + [np.inf]))


def test_the_logged_model_predicts_from_raw_rows_as_the_engine_does_from_their_features(synthetic, logged):
    import mlflow
    import pandas as pd

    from models.deploy.robot_model import RobotPolicy
    from models.encoders.frozen import image_encoder, text_encoder

    rows = _rows()
    out = mlflow.pyfunc.load_model(logged["uri"]).predict(rows)
    _check_chunks(out, 2)
    # the features of the model's own encoder copies are the installed encoders' features
    rp = RobotPolicy.from_model_dir(logged["dir"])
    obs = rp.observations(rows)
    feats = rp.features(obs)
    frames = [o.frame for o in obs]
    assert np.array_equal(np.stack(feats["image_features"].to_list()), image_encoder().encode(frames))
    texts = [o.instruction for o in obs]
    assert np.array_equal(np.stack(feats["instruction_features"].to_list()), text_encoder().encode(texts))
    here = predict_frame(logged["model"], CFG, synthetic["stats"], logged["prompts"], logged["bank"], feats)
    for key in ("actions", "actions_clipped"):
        for a, b in zip(out[key], here[key]):
            assert np.allclose(np.asarray(list(a), float), np.asarray(b, float), atol=1e-6)
    again = rp.predict_chunks(rows)
    assert set(rp.last_timing) == {"inputs", "encoders", "features", "policy", "total"}
    assert rp.last_timing["total"] >= rp.last_timing["encoders"] + rp.last_timing["policy"]
    assert np.allclose(again["actions"], here["actions"], atol=1e-6)
    # an instruction is encoded once
    calls = []
    encode = rp.encoders.text.encode
    rp.encoders.text.encode = lambda t: calls.append(list(t)) or encode(t)
    rp.predict_chunks(pd.concat([rows, rows.assign(instruction="pick the red cube")]))
    assert calls == [["pick the red cube"]]


def test_bad_raw_input_is_named(logged):
    import mlflow
    from mlflow.exceptions import MlflowException

    from models.deploy.robot_model import RobotInputError, RobotPolicy

    rows = _rows()
    loaded = mlflow.pyfunc.load_model(logged["uri"])
    with pytest.raises(MlflowException, match="state"):  # the signature's check names the column
        loaded.predict(rows.drop(columns=["state"]))
    with pytest.raises(RobotInputError, match="row 1, column 'robot': unknown robot 'r2d2'"):
        loaded.predict(rows.assign(robot=["so101", "r2d2"]))
    with pytest.raises(RobotInputError, match="row 0, column 'image': not a base64 string"):
        loaded.predict(rows.assign(image=["@@", rows["image"][1]]))
    rp = RobotPolicy.from_model_dir(logged["dir"], warm_up=False)
    with pytest.raises(PolicyInputError, match="column 'state': robot 'so101' records 5 joint positions, got 3"):
        rp.predict_chunks(rows.assign(state=[[0.0] * 3, [0.0] * 3]))
    with pytest.raises(PolicyInputError, match=r"missing column\(s\) \['instruction'\]"):
        rp.predict_chunks(rows.drop(columns=["instruction"]))
    with pytest.raises(FileNotFoundError, match="no MLmodel file"):
        RobotPolicy.from_model_dir(logged["dir"] + "/nothing")


@pytest.mark.slow
def test_the_served_model_answers_a_real_frame(tmp_path, logged):
    from models.deploy.robot_model import RobotPolicy
    from models.deploy.serving import post_json, served_model

    log = tmp_path / "serve.log"
    with served_model(logged["uri"], log, logged["cl"].tracking_uri, start_timeout_s=150) as (base, _up_s):
        rows = _rows()
        split = rows.astype(object).where(rows.notna(), None).to_dict(orient="split", index=False)
        status, body = post_json(f"{base}/invocations", {"dataframe_split": split})
        assert status == 200, body
        pred = body["predictions"]
        served = {k: [p[k] for p in pred] for k in ("actions", "actions_clipped")}
        _check_chunks(served, 2)
        here = RobotPolicy.from_model_dir(logged["dir"]).predict_chunks(rows)
        for key in ("actions", "actions_clipped"):
            assert np.allclose(np.asarray(served[key], float), np.asarray(here[key], float), atol=1e-5)
        bad = {"dataframe_split": {**split, "data": [[*split["data"][0][:1], "@@", *split["data"][0][2:]]]}}
        status, body = post_json(f"{base}/invocations", bad)
        assert status == 400 and "column 'image': not a base64 string" in body["message"]
