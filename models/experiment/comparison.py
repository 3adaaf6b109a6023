"""The comparison tables (seed 000 Tables 1 and 2) from MLflow, plus plots; `xembody compare` prints them."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from models.baselines.references import REFERENCES
from models.experiment.reports import (
    CURATION_COUNTS,
    CURATION_METRICS,
    CURATION_TITLE,
    comparison_table,
    curation_table,
    format_table,
    strongest,
)
from models.experiment.tracking import (
    METHOD_TAG,
    PROPOSED,
    TrackingConfig,
    client,
    curation_arm_values,
    default_tracking_root,
    policy_metric_values,
    policy_runs,
)

FULL_BASELINE = "Retrieval + Retargeting (no training)"
METRICS = ["target/ape", "target/ceg", "target/rcs", "drake/raw_executable_rate", "drake/executable_rate"]
VAL_LOSS = "val/loss"
LOG_Y_RATIO = 10.0  # the loss plot uses a log y axis when its curves span more than this factor


def build_tables(
    cl, experiment: str, run_ids: list[str] | None = None
) -> dict[str, tuple[str, list[str], list[list[str]]]]:
    values = policy_metric_values(cl, experiment, METRICS, run_ids)
    out = {}
    for table, title in (
        ("baselines", "Table 1. Comparison across baselines, mean ± SD over seeds"),
        ("ablations", "Table 2. Ablations, mean ± SD over seeds"),
    ):
        rows = values.get(table, {})
        if not rows:
            continue
        if table == "baselines":
            ref = strongest(rows, "target/ape", exclude=[PROPOSED, *REFERENCES.values()])
        else:
            ref = PROPOSED if PROPOSED in rows else FULL_BASELINE if FULL_BASELINE in rows else None
        header, body, _ = comparison_table(rows, METRICS, reference=ref)
        note = f"p: paired t-test over seeds against '{ref}'" if ref else ""
        out[table] = (f"{title}\n{note}" if note else title, header, body)
    return out


CURATION_FILE = "curation_payoff.txt"


def build_curation_table(
    cl, experiment: str, run_ids: list[str] | None = None
) -> tuple[str, list[str], list[list[str]]] | None:
    """Table 4, "Curation pays off?", from the curation comparison's arm runs (``run_ids``, by default the
    latest comparison's); None when there is none."""
    method, values = curation_arm_values(cl, experiment, [*CURATION_METRICS, *CURATION_COUNTS], run_ids)
    if method is None:
        return None
    title, header, rows, _ = curation_table(method, values)
    return title, header, rows


def ape_per_robot_plot(cl, experiment: str, run_ids: list[str] | None = None):
    """APE per target robot and method with 95% confidence intervals over seeds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = policy_runs(cl, experiment, run_ids)
    by: dict[str, dict[str, list[float]]] = {}
    for r in runs:
        m = r.data.tags.get(METHOD_TAG, "?")
        for k, v in r.data.metrics.items():
            parts = k.split("/")
            if len(parts) == 3 and parts[0] == "target" and parts[2] == "ape":
                by.setdefault(m, {}).setdefault(parts[1], []).append(v)
    robots = sorted({rb for d in by.values() for rb in d})
    fig, ax = plt.subplots(figsize=(7, 3.6))
    width = 0.8 / max(len(by), 1)
    for i, (method, d) in enumerate(sorted(by.items())):
        means = [float(np.mean(d[rb])) if d.get(rb) else np.nan for rb in robots]
        ci = [1.96 * np.std(d[rb], ddof=1) / np.sqrt(len(d[rb])) if len(d.get(rb, [])) > 1 else 0 for rb in robots]
        x = np.arange(len(robots)) + i * width
        ax.bar(x, np.nan_to_num(means), width, yerr=ci, capsize=3, label=method)
        for xi, m in zip(x, means):
            if np.isnan(m):  # this method has no value for this robot: say so instead of drawing 0
                ax.text(xi, 0, "n/a", ha="center", va="bottom", fontsize=7, rotation=90)
    ax.set_xticks(np.arange(len(robots)) + 0.4 - width / 2, robots)
    ax.set_ylabel("APE (normalized)")
    ax.set_title("APE across target embodiments, 95% CI over seeds")
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


@dataclass(frozen=True)
class Band:
    """Mean over seeds per step with a t-interval; ``lo``/``hi`` are NaN where fewer than 2 seeds logged it."""

    steps: np.ndarray  # (S,) every step any seed logged, ascending
    mean: np.ndarray  # (S,)
    lo: np.ndarray  # (S,)
    hi: np.ndarray  # (S,)
    n: np.ndarray  # (S,) seeds with a value at that step


def mean_band(histories: Sequence[Mapping[int, float]], level: float = 0.95) -> Band:
    """Per-step mean of several seeds' histories (step -> value) and its two-sided ``level`` t-interval,
    ``mean ± t_{(1+level)/2, n-1} · sd / sqrt(n)`` with the sample SD (ddof 1) of the n seeds at that step."""
    from scipy import stats

    if not 0.0 < level < 1.0:
        raise ValueError(f"level must lie in (0, 1); got {level}")
    steps = np.array(sorted({int(s) for h in histories for s in h}), np.int64)
    mean, lo, hi, n = (np.full(len(steps), np.nan) for _ in range(4))
    for j, s in enumerate(steps):
        v = np.array([h[s] for h in histories if s in h], float)
        n[j], mean[j] = len(v), v.mean()
        if len(v) > 1:
            half = stats.t.ppf(0.5 + level / 2, len(v) - 1) * v.std(ddof=1) / np.sqrt(len(v))
            lo[j], hi[j] = mean[j] - half, mean[j] + half
    return Band(steps, mean, lo, hi, n.astype(np.int64))


def metric_histories(cl, experiment: str, metric: str = VAL_LOSS, run_ids: list[str] | None = None):
    """method -> one {step: value} per run (seed) that logged ``metric``; runs without it are left out.

    A step logged twice keeps its latest value."""
    out: dict[str, list[dict[int, float]]] = {}
    for r in policy_runs(cl, experiment, run_ids):
        hist = sorted(cl.get_metric_history(r.info.run_id, metric), key=lambda m: (m.step, m.timestamp))
        if hist:
            out.setdefault(r.data.tags.get(METHOD_TAG, "?"), []).append({int(m.step): float(m.value) for m in hist})
    return out


def val_loss_plot(cl, experiment: str, run_ids: list[str] | None = None):
    """Validation loss per epoch and method: mean over seeds with a 95% t-interval band (seed 000
    Figure 2). None when no run logged a ``val/loss`` history (e.g. only the training-free method ran)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by = metric_histories(cl, experiment, VAL_LOSS, run_ids)
    if not by:
        return None
    fig, ax = plt.subplots(figsize=(7, 3.8))
    values = []
    colors = plt.get_cmap("tab10").colors
    for i, (method, hists) in enumerate(sorted(by.items())):
        b = mean_band(hists)
        color, style = colors[i % len(colors)], "-" if i < len(colors) else "--"  # 11 methods: no two alike
        ax.plot(b.steps, b.mean, style, color=color, label=f"{method} (n={len(hists)})", lw=1.4)
        ax.fill_between(b.steps, b.lo, b.hi, color=color, alpha=0.15, lw=0)
        values.extend(v for v in (*b.mean, *b.lo, *b.hi) if np.isfinite(v))
    pos = [v for v in values if v > 0]
    if len(pos) == len(values) and pos and max(pos) / min(pos) > LOG_Y_RATIO:
        ax.set_yscale("log")
    ax.set_xlabel("epoch (MLflow step)")
    ax.set_ylabel("val/loss (masked MSE, normalized)")
    ax.set_title("Validation loss, mean and 95% CI over seeds")
    ax.legend(fontsize=7, ncol=2 if len(by) > 5 else 1)
    fig.tight_layout()
    return fig


def write_report(
    cl,
    experiment: str,
    out: Path,
    parent_run: str | None = None,
    run_ids: list[str] | None = None,
    curation_runs: list[str] | None = None,
    curation_note: str = "",
) -> list[Path]:
    """Tables 1 and 2 of the policy runs ``run_ids`` (default: the latest experiment's), Table 4 of the
    curation comparison's runs ``curation_runs`` (default: the latest comparison's when ``run_ids`` is None,
    else none), and the plots. ``curation_note`` (why the comparison did not run) is written as Table 4
    where there are no comparison runs."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = []
    for name, (title, header, rows) in build_tables(cl, experiment, run_ids).items():
        p = out / f"{name}.txt"
        p.write_text(format_table(header, rows, title) + "\n")
        files.append(p)
    curation = build_curation_table(
        cl, experiment, [] if curation_runs is None and run_ids is not None else curation_runs
    )
    if curation is not None or curation_note:
        p = out / CURATION_FILE
        text = (
            format_table(curation[1], curation[2], curation[0])
            if curation
            else f"Table 4. {CURATION_TITLE} {curation_note}"
        )
        p.write_text(text + "\n")
        files.append(p)
    import matplotlib.pyplot as plt

    fig = ape_per_robot_plot(cl, experiment, run_ids)
    p = out / "ape_per_target_robot.png"
    fig.savefig(p, dpi=110, bbox_inches="tight")
    plt.close(fig)
    files.append(p)
    fig = val_loss_plot(cl, experiment, run_ids)
    if fig is not None:  # no learned method ran: no loss curve to draw
        p = out / "val_loss.png"
        fig.savefig(p, dpi=110, bbox_inches="tight")
        plt.close(fig)
        files.append(p)
    return files


def run_compare(experiment: str = "xembody", out: str = "reports", tracking: str | None = None) -> int:
    cfg = TrackingConfig(Path(tracking) if tracking else default_tracking_root())
    if not (cfg.root / "mlflow.db").is_file():
        raise FileNotFoundError(f"{cfg.root / 'mlflow.db'}: no MLflow store (run `xembody demo` first)")
    cl = client(cfg)
    tables = build_tables(cl, experiment)
    if not tables:
        print(f"experiment '{experiment}': no policy runs to compare yet")
        return 0
    for _name, (title, header, rows) in tables.items():
        print(format_table(header, rows, title) + "\n")
    curation = build_curation_table(cl, experiment)
    if curation is not None:
        print(format_table(curation[1], curation[2], curation[0]) + "\n")
    files = write_report(cl, experiment, Path(out))
    print(f"tables and plots written: {', '.join(str(f) for f in files)}")
    return 0
