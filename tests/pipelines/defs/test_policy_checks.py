"""The policies asset's metric check fails on a non-finite metric a method must have, and only then."""

import json
import math

from pipelines.defs.policy import policy_metrics_finite
from pipelines.defs.resources import DatasetResource, ProjectResource, StorageResource


def _write(tmp_path, runs):
    p = tmp_path / "prepared" / "tiny"
    p.mkdir(parents=True, exist_ok=True)
    (p / "policies.json").write_text(json.dumps({"parent_run": "x", "runs": runs}, allow_nan=True))


def _run(method, ape=0.5, ceg=0.1, rcs=0.5, seed=0):
    return {"run_id": f"{method}{seed}", "method": method, "seed": seed, "ape": ape, "ceg": ceg, "rcs": rcs}


def test_rcs_may_be_missing_only_without_retrieval(tmp_path):
    project = ProjectResource(storage=StorageResource(root=str(tmp_path)), dataset=DatasetResource(profile="tiny"))
    _write(tmp_path, [_run("BC-VLA", rcs=math.nan), _run("Proposed Method")])
    assert policy_metrics_finite(project=project).passed
    _write(tmp_path, [_run("BC-VLA", rcs=math.nan), _run("Proposed Method", rcs=math.nan)])
    res = policy_metrics_finite(project=project)
    assert not res.passed and res.metadata["non_finite"].value == ["Proposed Method seed 0: rcs = nan"]
    _write(tmp_path, [_run("BC-VLA", ape=math.inf, rcs=math.nan)])
    assert not policy_metrics_finite(project=project).passed
