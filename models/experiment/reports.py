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
