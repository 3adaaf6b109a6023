"""The comparison tables (seed 000 Tables 1 and 2) from MLflow, plus plots; `xembody compare` prints them."""

from __future__ import annotations

from pathlib import Path

from sim_eval.reports import comparison_table, format_table, strongest
from sim_eval.tracking import (
    METHOD_TAG,
    PROPOSED,
    TrackingConfig,
    client,
    default_tracking_root,
    policy_metric_values,
    policy_runs,
)

FULL_BASELINE = "Retrieval + Retargeting (no training)"
METRICS = ["target/ape", "target/ceg", "target/rcs", "drake/raw_executable_rate", "drake/executable_rate"]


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
            ref = strongest(rows, "target/ape", exclude=[PROPOSED])
        else:
            ref = PROPOSED if PROPOSED in rows else FULL_BASELINE if FULL_BASELINE in rows else None
        header, body, _ = comparison_table(rows, METRICS, reference=ref)
        note = f"p: paired t-test over seeds against '{ref}'" if ref else ""
        out[table] = (f"{title}\n{note}" if note else title, header, body)
    return out


def ape_per_robot_plot(cl, experiment: str, run_ids: list[str] | None = None):
    """APE per target robot and method with 95% confidence intervals over seeds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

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


def write_report(
    cl, experiment: str, out: Path, parent_run: str | None = None, run_ids: list[str] | None = None
) -> list[Path]:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = []
    for name, (title, header, rows) in build_tables(cl, experiment, run_ids).items():
        p = out / f"{name}.txt"
        p.write_text(format_table(header, rows, title) + "\n")
        files.append(p)
    fig = ape_per_robot_plot(cl, experiment, run_ids)
    p = out / "ape_per_target_robot.png"
    fig.savefig(p, dpi=110, bbox_inches="tight")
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
    files = write_report(cl, experiment, Path(out))
    print(f"tables and plots written: {', '.join(str(f) for f in files)}")
    return 0
