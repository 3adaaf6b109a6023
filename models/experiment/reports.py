"""Validation summaries, comparison tables (mean ± SD over seeds, paired t-tests) and plots."""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from sim_eval.validation import KINDS, ValidationResult


def validation_metrics(results: dict[str, Sequence[ValidationResult]], stage: str = "") -> dict[str, float]:
    """MLflow metrics for validated chunks, overall and per robot.

    ``drake/<stage>executable_rate``: share of chunks with no violation; ``drake/<stage><kind>_rate``:
    share of chunks with at least one violation of that kind; ``drake/<stage>mean_repair``: mean
    RMS size of the repair (same units as the actions). ``stage`` tells chunks apart that were
    validated as decoded (``"raw_"``) from repaired ones (``""``).
    """
    out: dict[str, float] = {}
    every = [r for rs in results.values() for r in rs]

    def block(prefix: str, rs: Sequence[ValidationResult]) -> None:
        if not rs:
            return
        out[f"{prefix}executable_rate"] = float(np.mean([r.executable for r in rs]))
        for k in KINDS:
            out[f"{prefix}{k}_rate"] = float(np.mean([r.counts.get(k, 0) > 0 for r in rs]))
        out[f"{prefix}mean_repair"] = float(np.mean([r.repair_size for r in rs]))
        out[f"{prefix}chunks"] = float(len(rs))

    block(f"drake/{stage}", every)
    for robot, rs in results.items():
        block(f"drake/{robot}/{stage}", rs)
    return out


def validation_plot(results: dict[str, Sequence[ValidationResult]], title: str = "Kinematic validation"):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    robots = list(results)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    rates = [np.mean([r.executable for r in results[rb]]) if results[rb] else 0.0 for rb in robots]
    axes[0].bar(robots, rates, color="tab:green")
    axes[0].set_ylim(0, 1)
    axes[0].set_ylabel("executable rate")
    axes[0].set_title("executable chunks per robot")
    width = 0.8 / max(len(KINDS), 1)
    for i, k in enumerate(KINDS):
        vals = [np.mean([r.counts.get(k, 0) > 0 for r in results[rb]]) if results[rb] else 0.0 for rb in robots]
        axes[1].bar(np.arange(len(robots)) + i * width, vals, width, label=k)
    axes[1].set_xticks(np.arange(len(robots)) + 0.4 - width / 2, robots)
    axes[1].set_ylabel("share of chunks")
    axes[1].set_title("violations by kind")
    axes[1].legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


@dataclass
class Cell:
    mean: float
    sd: float
    n: int
    p: float | None = None  # paired t-test against the reference row

    def text(self, digits: int = 3) -> str:
        if math.isnan(self.mean):
            return "n/a"  # no seed has a value: never shown as 0
        sd = "n/a" if math.isnan(self.sd) else f"{self.sd:.{digits}f}"  # one seed has no spread
        s = f"{self.mean:.{digits}f} ± {sd}"
        if self.p is not None:
            s += f" (p={self.p:.3f})"
        return s


LABELS = {
    "ape": "APE",
    "ceg": "CEG",
    "rcs": "RCS",
    "raw_executable_rate": "Drake exec. rate as decoded",
    "executable_rate": "Drake exec. rate",
}
LOWER_IS_BETTER = {"ape": True, "ceg": True, "rcs": False, "raw_executable_rate": False, "executable_rate": False}


def paired_p(a: dict[int, float], b: dict[int, float]) -> float | None:
    """Two-sided paired t-test over the seeds both rows have (None with fewer than 2 pairs)."""
    from scipy import stats

    seeds = sorted(set(a) & set(b))
    if len(seeds) < 2:
        return None
    x, y = np.array([a[s] for s in seeds]), np.array([b[s] for s in seeds])
    if np.allclose(x - y, 0.0):
        return 1.0
    with warnings.catch_warnings():  # nearly identical rows: scipy warns on stderr, the p-value still holds
        warnings.simplefilter("ignore", RuntimeWarning)
        return float(stats.ttest_rel(x, y).pvalue)


def comparison_table(
    values: dict[str, dict[str, dict[int, float]]],  # row -> metric -> seed -> value
    metrics: Iterable[str],
    reference: str | None = None,
) -> tuple[list[str], list[list[str]], dict[str, dict[str, Cell]]]:
    """Rows of ``mean ± SD`` with paired t-test p-values against ``reference`` (default: the
    strongest row on the first metric other than the reference itself is chosen by the caller)."""
    metrics = list(metrics)
    cells: dict[str, dict[str, Cell]] = {}
    for row, per_metric in values.items():
        cells[row] = {}
        for m in metrics:
            seeds = per_metric.get(m, {})
            v = np.array(list(seeds.values()), dtype=float)
            cell = Cell(
                float(v.mean()) if v.size else math.nan, float(v.std(ddof=1)) if v.size > 1 else math.nan, int(v.size)
            )
            if reference is not None and row != reference and m in values.get(reference, {}):
                cell.p = paired_p(seeds, values[reference][m])
            cells[row][m] = cell
    header = ["Method"] + [
        f"{LABELS.get(m.split('/')[-1], m)} {'↓' if LOWER_IS_BETTER.get(m.split('/')[-1], True) else '↑'}"
        for m in metrics
    ]
    rows = [[row] + [cells[row][m].text() for m in metrics] for row in values]
    return header, rows, cells


def strongest(values: dict[str, dict[str, dict[int, float]]], metric: str, exclude: Iterable[str] = ()) -> str | None:
    lower = LOWER_IS_BETTER.get(metric.split("/")[-1], True)
    best, best_v = None, None
    for row, per in values.items():
        if row in set(exclude) or metric not in per or not per[metric]:
            continue
        v = float(np.mean(list(per[metric].values())))
        if best_v is None or (v < best_v if lower else v > best_v):
            best, best_v = row, v
    return best


def format_table(header: list[str], rows: list[list[str]], title: str = "") -> str:
    widths = (
        [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)] if rows else [len(h) for h in header]
    )
    line = lambda cells: "  ".join(c.ljust(w) for c, w in zip(cells, widths))  # noqa: E731
    out = [title] if title else []
    out += [line(header), line(["-" * w for w in widths])] + [line(r) for r in rows]
    return "\n".join(out)


CURATION_TITLE = "Curation pays off?"
CURATION_METRICS = ("target/ape", "source/ape")
CURATION_COUNTS = ("train/episodes", "train/windows")


def _p_text(p: float | None) -> str:
    if p is None:
        return "n/a"  # fewer than two seeds both arms ran
    return "< 0.001" if p < 0.001 else f"{p:.3f}"


def _count_text(per_seed: dict[int, float]) -> str:
    v = sorted({int(round(x)) for x in per_seed.values()})
    return "n/a" if not v else str(v[0]) if len(v) == 1 else f"{v[0]}–{v[-1]}"


def curation_verdict(cells: dict[str, dict[str, Cell]], alpha: float = 0.05) -> str:
    """What the target APE of the two arms says, read off the cells of ``curation_table``."""
    from models.experiment.tracking import CURATED_ARM, MIXED_ARM

    c, m = cells.get(CURATED_ARM, {}).get("target/ape"), cells.get(MIXED_ARM, {}).get("target/ape")
    if c is None or m is None or math.isnan(c.mean) or math.isnan(m.mean):
        return "no verdict: an arm has no target APE"
    d = m.mean - c.mean
    said = f"mixed − curated target APE {d:+.3f}"
    if m.p is None:
        return f"no verdict: {said}, fewer than 2 paired seeds"
    if m.p >= alpha:
        return f"not shown: {said}, p = {_p_text(m.p)} (not below {alpha})"
    if d > 0:
        return f"yes: {said}, p = {_p_text(m.p)}"
    return f"no, the mixed arm is better: {said}, p = {_p_text(m.p)}"


def curation_table(
    method: str, values: dict[str, dict[str, dict[int, float]]], alpha: float = 0.05
) -> tuple[str, list[str], list[list[str]], dict[str, dict[str, Cell]]]:
    """Seed 002's Table IV here: one row per arm (curated, mixed) of ``values`` (arm -> metric -> seed ->
    value, with ``CURATION_METRICS`` and ``CURATION_COUNTS``): its training episodes and windows, target
    and source APE (mean ± SD over seeds) and the two-sided paired t-test over seeds of the mixed arm
    against the curated one (``paired_p``: only seeds both arms ran are paired).

    Returns:
        (title with the method, the seeds, the test and the verdict; header; rows; cells by arm and metric).
    """
    from models.experiment.tracking import CURATED_ARM, CURATION_ARMS

    arms = [a for a in CURATION_ARMS if a in values] + sorted(set(values) - set(CURATION_ARMS))
    ref = CURATED_ARM if CURATED_ARM in values else None
    _, _, cells = comparison_table({a: values[a] for a in arms}, CURATION_METRICS, reference=ref)
    header = ["Arm", "Train episodes", "Train windows", "Target APE ↓", "p (target)", "Source APE ↓", "p (source)"]
    rows = []
    for a in arms:
        row = [a] + [_count_text(values[a].get(k, {})) for k in CURATION_COUNTS]
        for m in CURATION_METRICS:
            cell = cells[a][m]
            row += [Cell(cell.mean, cell.sd, cell.n).text(), "ref." if a == ref else _p_text(cell.p)]
        rows.append(row)
    seeds = sorted({s for per in values.values() for s in per.get("target/ape", {})})
    title = (
        f"Table 4. {CURATION_TITLE} {method} trained on the curated source-train episodes vs every kept one "
        f"(mixed), same epochs, window stride and evaluation windows; mean ± SD over seeds "
        f"{', '.join(map(str, seeds)) or 'none'}\n"
        f"p: paired t-test over seeds against the curated arm. Curation pays off on the targets: "
        f"{curation_verdict(cells, alpha)}"
    )
    return title, header, rows, cells
