"""The logged policy model takes what a robot has (a frame, the instruction, the joint state) and answers the
chunk the engine answers for the training features of the same inputs, in-process and served over HTTP."""

import numpy as np
import pytest

from models.experiment import tracking as T
from models.experiment.policy_experiment import policy_input_example
from models.ravla.configuration_ravla import RAVLAConfig
from models.ravla.memory_bank import MemoryBank
from models.ravla.pyfunc import log_policy_model, predict_frame
from models.ravla.training import retrieve, train
from models.ravla.windows import PolicyInputError, episode_tensors, window_set

CFG = RAVLAConfig(chunk_size=4, d_model=16, d_item=16, top_k=3, epochs=1, dropout=0.0)
ROBOTS = ("panda", "ur5", "so101")
Q0 = np.array([0.1, 0.4, -0.5, 0.3, 0.2])  # so101, inside its joint limits


@pytest.fixture(scope="module")
def logged(synthetic, tmp_path_factory):
    """A tiny policy trained on the synthetic episodes (so101 the target), logged to a sqlite MLflow."""
    import mlflow

    from sim_eval.robots.descriptor import descriptor_for

    tensors = {e.uid: episode_tensors(e, synthetic["info"], synthetic["stats"], CFG) for e in synthetic["episodes"]}

    def role(platform, split):
        chosen = []
        for uid, t in tensors.items():
            s = synthetic["splits"][uid]
            if s["platform"] == platform and s["split"] == split:
                chosen.append(t)
        return chosen

    feats = synthetic["features"]
    bank = MemoryBank.build(window_set(role("source", "train"), 4, feats, CFG))
    train_ws = window_set(role("source", "train"), 2, feats, CFG)
    model, _ = train(CFG, train_ws, retrieve(train_ws, bank, CFG), bank, seed=0)
    targets = window_set(role("target", "test"), 8, feats, CFG)
    prompts = {r: feats.t(descriptor_for(r).to_prompt()) for r in ROBOTS}
    root = tmp_path_factory.mktemp("mlflow")
    cfg = T.TrackingConfig(root / "mlflow")
    cl = T.client(cfg)
    with T.tracked_run(cl, T.experiment_id(cl, "policies", cfg), "policy", {T.POLICY_TAG: "policy"}) as rid:
        uri = log_policy_model(cl, rid, model, CFG, synthetic["stats"], bank, prompts, policy_input_example(targets))
    local = mlflow.artifacts.download_artifacts(artifact_uri=uri, dst_path=str(root / "model"))
    return {"cl": cl, "uri": uri, "dir": local, "model": model, "bank": bank, "prompts": prompts, "targets": targets}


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


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _post(url: str, payload: dict, timeout: float = 120.0):
    import json
    import urllib.error
    import urllib.request

    req = urllib.request.Request(
        url, data=json.dumps(payload).encode(), headers={"Content-Type": "application/json"}, method="POST"
    )
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read())


@pytest.mark.slow
def test_the_served_model_answers_a_real_frame(tmp_path, logged):
    import os
    import signal
    import subprocess
    import sys
    import time
    import urllib.request
    from pathlib import Path

    from models.deploy.robot_model import RobotPolicy

    port = _free_port()
    mlflow_cli = Path(sys.executable).parent / "mlflow"  # what `uv run mlflow` runs, without a re-sync
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MLFLOW_TRACKING_URI": logged["cl"].tracking_uri}
    cmd = [str(mlflow_cli), "models", "serve", "-m", logged["uri"], "--env-manager", "local"]
    log = open(tmp_path / "serve.log", "w")
    proc = subprocess.Popen(
        [*cmd, "-h", "127.0.0.1", "-p", str(port)],
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 150
        while True:
            assert proc.poll() is None, "the server exited:\n" + (tmp_path / "serve.log").read_text()[-3000:]
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/ping", timeout=2) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            assert time.monotonic() < deadline, "no /ping in time:\n" + (tmp_path / "serve.log").read_text()[-3000:]
            time.sleep(0.5)
        rows = _rows()
        split = rows.astype(object).where(rows.notna(), None).to_dict(orient="split", index=False)
        status, body = _post(f"http://127.0.0.1:{port}/invocations", {"dataframe_split": split})
        assert status == 200, body
        pred = body["predictions"]
        served = {k: [p[k] for p in pred] for k in ("actions", "actions_clipped")}
        _check_chunks(served, 2)
        here = RobotPolicy.from_model_dir(logged["dir"]).predict_chunks(rows)
        for key in ("actions", "actions_clipped"):
            assert np.allclose(np.asarray(served[key], float), np.asarray(here[key], float), atol=1e-5)
        bad = {"dataframe_split": {**split, "data": [[*split["data"][0][:1], "@@", *split["data"][0][2:]]]}}
        status, body = _post(f"http://127.0.0.1:{port}/invocations", bad)
        assert status == 400 and "column 'image': not a base64 string" in body["message"]
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        log.close()
