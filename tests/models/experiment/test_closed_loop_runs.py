"""Closed-loop runs in MLflow: rates with Wilson intervals per robot, pooled seeds, GIFs and the plot."""

import io

import numpy as np
import pytest

from models.experiment import tracking as T
from models.experiment.closed_loop import (
    CLOSED_LOOP_PARENT,
    CLOSED_LOOP_RUN,
    EXPERT,
    HOLD,
    MethodOutcome,
    gif_bytes,
    method_metrics,
    pooled,
    rates_figure,
    reference_methods,
    run_closed_loop,
    summary_table,
)
from sim_eval.closed_loop import RolloutResult


def _res(robot, ok, share=1.0):
    return RolloutResult("t", robot, ok, "r", 10, share, 0, 0.1, {})


def test_method_metrics_per_robot_and_pooled():
    out = MethodOutcome(
        "m", {"so101": [_res("so101", True), _res("so101", False, 0.5)], "pepper_arm": [_res("pepper_arm", True)]}
    )
    m = method_metrics(out)
    assert m["closed_loop/success_rate/so101"] == 0.5 and m["closed_loop/scenes/so101"] == 2.0
    assert m["closed_loop/raw_ok_share/so101"] == 0.75
    assert m["closed_loop/ci_low/pepper_arm"] == pytest.approx(0.2065, abs=1e-4)  # Wilson, 1 of 1
    assert m["closed_loop/success_rate"] == pytest.approx(2 / 3)


def test_pooled_merges_the_seeds_of_a_method():
    a = MethodOutcome("BC", {"so101": [_res("so101", True)]})
    b = MethodOutcome("BC", {"so101": [_res("so101", False)]})
    c = MethodOutcome("hold", {"so101": [_res("so101", False)]})
    p = pooled([a, b, c])
    assert [o.method for o in p] == ["BC", "hold"] and p[0].rate("so101")[0] == 0.5 and p[0].rate("so101")[3] == 2
    table = summary_table(p, ["so101"])
    assert "| BC | 0.50 [0.09, 0.91] (n=2) |" in table


def test_the_plot_draws_rates_of_all_and_none():
    # 10 of 10: the Wilson bound and the rate are both exactly 1, so no error bar is negative
    full = MethodOutcome("expert", {"so101": [_res("so101", True)] * 10})
    none = MethodOutcome("hold", {"so101": [_res("so101", False)] * 10})
    fig = rates_figure([full, none], ["so101"])
    assert len(fig.axes[0].patches) == 2


def test_gif_bytes_is_an_animation_of_every_frame():
    from PIL import Image

    frames = [np.full((8, 8, 3), v, np.uint8) for v in (0, 128, 255)]
    img = Image.open(io.BytesIO(gif_bytes(frames)))
    assert img.format == "GIF" and img.n_frames == 3


def test_run_closed_loop_logs_references_with_intervals_videos_and_a_plot(tmp_path):
    from assets.generator.closed_loop import eval_scenes

    cfg = T.TrackingConfig(tmp_path / "mlflow")
    cl = T.client(cfg)
    exp = T.experiment_id(cl, "closed", cfg)
    scenes = {"pepper_arm": eval_scenes("pepper_arm", 2)}
    parent, outcomes = run_closed_loop(cl, exp, scenes, reference_methods(), "closed loop/test", {"k": "v"}, 1)
    assert [o.method for o in outcomes] == [EXPERT, HOLD]
    assert outcomes[0].rate("pepper_arm")[:1] == (1.0,) and outcomes[1].rate("pepper_arm")[0] == 0.0
    assert cl.get_run(parent).data.tags[T.POLICY_TAG] == CLOSED_LOOP_PARENT
    expert = cl.get_run(outcomes[0].run_id)
    assert expert.data.tags[T.POLICY_TAG] == CLOSED_LOOP_RUN and expert.data.tags[T.REFERENCE_TAG] == "bound"
    assert expert.data.tags["mlflow.parentRunId"] == parent
    assert expert.data.metrics["closed_loop/success_rate/pepper_arm"] == 1.0
    assert expert.data.metrics["closed_loop/ci_low/pepper_arm"] == pytest.approx(0.3424, abs=1e-4)  # 2 of 2
    gifs = [a.path for a in cl.list_artifacts(outcomes[0].run_id, "rollouts")]
    assert len(gifs) == 1 and gifs[0].endswith("-success.gif")  # one video per robot, named by its outcome
    assert [a.path for a in cl.list_artifacts(parent, "plots")] == ["plots/closed_loop_success.png"]
    assert T.policy_runs(cl, "closed") == []  # closed-loop runs are never mistaken for policy runs
