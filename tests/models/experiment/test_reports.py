"""Report decisions: validation metrics, mean ± SD cells, paired t-tests, the strongest row, table text."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from models.experiment.reports import (
    LABELS,
    LOWER_IS_BETTER,
    Cell,
    comparison_table,
    format_table,
    paired_p,
    strongest,
    validation_metrics,
    validation_plot,
)
from sim_eval.validation import KINDS


def chunk(executable: bool, repair: float = 0.0, **counts) -> SimpleNamespace:
    return SimpleNamespace(executable=executable, repair_size=repair, counts={k: counts.get(k, 0) for k in KINDS})


RESULTS = {
    "ur5": [chunk(True), chunk(False, 0.3, joint_velocity=2), chunk(False, 0.6, workspace=1, joint_velocity=1)],
    "panda": [chunk(True, 0.1)],
    "so101": [],
}


# --- validation metrics --------------------------------------------------------------------------
def test_validation_metrics_overall_and_per_robot():
    m = validation_metrics(RESULTS)
    assert m["drake/executable_rate"] == 0.5 and m["drake/chunks"] == 4.0
    assert m["drake/joint_velocity_rate"] == 0.5  # share of chunks with any, not the number of violations
    assert m["drake/workspace_rate"] == 0.25 and m["drake/unreachable_rate"] == 0.0
    assert m["drake/mean_repair"] == pytest.approx(0.25)
    assert m["drake/ur5/executable_rate"] == pytest.approx(1 / 3) and m["drake/ur5/chunks"] == 3.0
    assert m["drake/ur5/joint_velocity_rate"] == pytest.approx(2 / 3)
    assert m["drake/ur5/mean_repair"] == pytest.approx(0.3)
    assert m["drake/panda/executable_rate"] == 1.0 and m["drake/panda/mean_repair"] == pytest.approx(0.1)
    assert not any(k.startswith("drake/so101/") for k in m)  # no chunks: no metrics, not zeros
    assert len(m) == (len(KINDS) + 3) * 3
    assert validation_metrics({}) == {} and validation_metrics({"ur5": []}) == {}


def test_validation_metrics_count_a_missing_kind_as_zero():
    m = validation_metrics({"r": [SimpleNamespace(executable=False, repair_size=1.0, counts={"workspace": 3})]})
    assert m["drake/workspace_rate"] == 1.0 and m["drake/joint_position_rate"] == 0.0


def test_validation_plot_bars_are_the_rates():
    fig = validation_plot(RESULTS, title="T")
    left, right = fig.axes
    assert [round(p.get_height(), 6) for p in left.patches] == [round(1 / 3, 6), 1.0, 0.0]
    assert left.get_ylim() == (0.0, 1.0)
    heights = [p.get_height() for p in right.patches]
    assert len(heights) == len(KINDS) * 3
    jv = heights[KINDS.index("joint_velocity") * 3 : KINDS.index("joint_velocity") * 3 + 3]
    assert jv == pytest.approx([2 / 3, 0.0, 0.0])
    assert fig._suptitle.get_text() == "T"
    assert [t.get_text() for t in right.get_legend().get_texts()] == list(KINDS)
    import matplotlib.pyplot as plt

    plt.close(fig)


# --- paired t-test --------------------------------------------------------------------------------
def test_paired_p_needs_two_pairs_and_matches_scipy():
    from scipy import stats

    assert paired_p({0: 1.0}, {0: 2.0, 1: 3.0}) is None  # one common seed
    assert paired_p({0: 1.0, 1: 2.0}, {2: 1.0, 3: 2.0}) is None  # none in common
    a, b = {0: 1.0, 1: 2.5}, {0: 1.5, 1: 2.6}
    assert paired_p(a, b) == pytest.approx(stats.ttest_rel([1.0, 2.5], [1.5, 2.6]).pvalue)  # two pairs are enough
    assert paired_p(a, b) == pytest.approx(paired_p(b, a))  # two-sided: symmetric
    # Seeds are paired by id, not by position.
    x, y = {0: 1.0, 1: 2.0, 2: 4.0}, {2: 4.5, 0: 1.2, 1: 2.1}
    assert paired_p(x, y) == pytest.approx(stats.ttest_rel([1.0, 2.0, 4.0], [1.2, 2.1, 4.5]).pvalue)


def test_paired_p_of_identical_rows_is_one():
    assert paired_p({0: 0.3, 1: 0.4}, {0: 0.3, 1: 0.4}) == 1.0
    assert paired_p({0: 0.3, 1: 0.4}, {0: 0.3 + 1e-12, 1: 0.4}) == 1.0  # differences within allclose
    assert paired_p({0: 0.3, 1: 0.4, 2: 0.5}, {0: 0.4, 1: 0.5, 2: 0.6}) < 1e-6  # a constant shift is significant


# --- cells and tables -----------------------------------------------------------------------------------
def test_cell_text():
    assert Cell(0.12345, 0.01, 3).text() == "0.123 ± 0.010"
    assert Cell(0.12345, 0.01, 3, p=0.0456).text() == "0.123 ± 0.010 (p=0.046)"
    assert Cell(1.0, 0.0, 1).text(digits=1) == "1.0 ± 0.0"
    assert Cell(0.5, math.nan, 1).text() == "0.500 ± n/a"  # one seed has no spread
    assert Cell(math.nan, 0.0, 0, p=0.5).text() == "n/a"  # no value is never shown as 0


def test_comparison_table_mean_sd_and_reference():
    values = {
        "BC": {"target/ape": {0: 1.0, 1: 3.0}, "target/rcs": {0: 0.5}},
        "Ours": {"target/ape": {0: 0.5, 1: 1.5}, "target/rcs": {}},
        "Solo": {"target/rcs": {0: 0.9, 1: 0.7}},
    }
    header, rows, cells = comparison_table(values, ["target/ape", "target/rcs"], reference="BC")
    assert header == ["Method", "APE ↓", "RCS ↑"]
    ape = cells["BC"]["target/ape"]
    assert (ape.mean, ape.sd, ape.n, ape.p) == (2.0, pytest.approx(math.sqrt(2.0)), 2, None)  # ddof = 1
    assert math.isnan(cells["BC"]["target/rcs"].sd) and cells["BC"]["target/rcs"].n == 1
    ours = cells["Ours"]["target/ape"]
    assert ours.p == pytest.approx(paired_p({0: 0.5, 1: 1.5}, {0: 1.0, 1: 3.0}))
    assert math.isnan(cells["Ours"]["target/rcs"].mean) and cells["Ours"]["target/rcs"].n == 0
    assert cells["Ours"]["target/rcs"].p is None  # one pair with the reference
    assert math.isnan(cells["Solo"]["target/ape"].mean) and cells["Solo"]["target/ape"].p is None
    assert rows[0] == ["BC", "2.000 ± 1.414", "0.500 ± n/a"]
    assert rows[1][2] == "n/a" and rows[1][1].startswith("1.000 ± 0.707 (p=")
    assert [r[0] for r in rows] == ["BC", "Ours", "Solo"]
    _, _, no_ref = comparison_table(values, ["target/ape"])
    assert all(c["target/ape"].p is None for c in no_ref.values())


def test_table_labels_and_directions():
    header, _, _ = comparison_table({"r": {}}, ["target/ceg", "drake/executable_rate", "custom/loss", "ape"])
    assert header == ["Method", "CEG ↓", "Drake exec. rate ↑", "custom/loss ↓", "APE ↓"]
    assert LABELS["ceg"] == "CEG"
    assert [LOWER_IS_BETTER[k] for k in ("ape", "ceg", "rcs", "executable_rate")] == [True, True, False, False]


def test_strongest_respects_direction_exclusions_and_ties():
    values = {
        "A": {"target/ape": {0: 0.25, 1: 0.75}, "target/rcs": {0: 0.5}},
        "B": {"target/ape": {0: 0.5, 1: 0.5}, "target/rcs": {0: 0.7}},
        "C": {"target/ape": {0: 0.625}, "target/rcs": {}},
        "D": {"target/ape": {0: 0.375}, "target/rcs": {0: 0.6, 1: 0.6}},
    }
    assert strongest(values, "target/ape") == "D"  # 0.375 < 0.5 (A and B tie) < 0.625
    assert strongest(values, "target/ape", exclude=["D"]) == "A"  # a tie keeps the first row
    assert strongest(values, "target/rcs") == "B"  # higher is better; C's empty row is skipped
    assert strongest(values, "target/rcs", exclude=("B", "D")) == "A"
    assert strongest(values, "target/missing") is None
    assert strongest({"A": {"m": {0: 1.0}}}, "m", exclude=["A"]) is None


def test_format_table_aligns_columns():
    text = format_table(["Method", "APE ↓"], [["BC", "0.2 ± 0.1"], ["Proposed", "0.1"]], title="Table 1")
    assert text.split("\n") == [
        "Table 1",
        "Method    APE ↓    ",
        "--------  ---------",
        "BC        0.2 ± 0.1",
        "Proposed  0.1      ",
    ]
    assert format_table(["A", "Bc"], []) == "A  Bc\n-  --"


def test_ceg_label_sign_convention():
    # CEG is APE on the target platforms minus APE on the source ones: lower (more negative) is better.
    assert LOWER_IS_BETTER["ceg"] is True
    values = {"worse_on_target": {"target/ceg": {0: 0.2}}, "better_on_target": {"target/ceg": {0: -0.1}}}
    assert strongest(values, "target/ceg") == "better_on_target"
    assert np.isfinite(comparison_table(values, ["target/ceg"])[2]["better_on_target"]["target/ceg"].mean)


def test_validation_plot_layout_and_labels():
    fig = validation_plot(RESULTS)
    left, right = fig.axes
    assert fig.get_size_inches().tolist() == [10.0, 3.6]
    assert (left.get_ylabel(), left.get_title()) == ("executable rate", "executable chunks per robot")
    assert (right.get_ylabel(), right.get_title()) == ("share of chunks", "violations by kind")
    assert left.patches[0].get_facecolor()[:3] == pytest.approx((0.172549, 0.627451, 0.172549), abs=1e-5)
    assert [t.get_text() for t in left.get_xticklabels()] == ["ur5", "panda", "so101"]
    assert [t.get_text() for t in right.get_xticklabels()] == ["ur5", "panda", "so101"]
    assert fig._suptitle.get_text() == "Kinematic validation"
    import matplotlib.pyplot as plt

    plt.close(fig)
