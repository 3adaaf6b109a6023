"""`xembody compare`: the comparison tables (seed 000 Tables 1 and 2) from MLflow, plus plots."""

from __future__ import annotations

from pathlib import Path

from sim_eval.reports import comparison_table, format_table, strongest
from sim_eval.tracking import PROPOSED, TrackingConfig, client, default_tracking_root, policy_metric_values

METRICS = ["target/ape", "target/ceg", "target/rcs", "drake/executable_rate"]


def build_tables(cl, experiment: str) -> dict[str, tuple[str, list[str], list[list[str]]]]:
    values = policy_metric_values(cl, experiment, METRICS)
    out = {}
    for table, title in (("baselines", "Table 1. Comparison across baselines, mean ± SD over seeds"),
                         ("ablations", "Table 2. Ablations of the proposed method, mean ± SD over seeds")):
        rows = values.get(table, {})
        if not rows:
            continue
        if table == "baselines":
            ref = strongest(rows, "target/ape", exclude=[PROPOSED])
        else:
            ref = PROPOSED if PROPOSED in rows else None
        header, body, _ = comparison_table(rows, METRICS, reference=ref)
        note = f"p: paired t-test over seeds against '{ref}'" if ref else ""
        out[table] = (f"{title}\n{note}" if note else title, header, body)
    return out


def run_compare(experiment: str = "xembody", out: str = "reports", tracking: str | None = None) -> int:
    cfg = TrackingConfig(Path(tracking) if tracking else default_tracking_root())
    if not (cfg.root / "mlflow.db").is_file():
        raise FileNotFoundError(f"{cfg.root / 'mlflow.db'}: no MLflow store (run `xembody demo` first)")
    cl = client(cfg)
    tables = build_tables(cl, experiment)
    if not tables:
        print(f"experiment '{experiment}': no policy runs to compare yet")
        return 0
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    for name, (title, header, rows) in tables.items():
        text = format_table(header, rows, title)
        print(text + "\n")
        (out_dir / f"{name}.txt").write_text(text + "\n")
    print(f"tables written to {out_dir}/")
    return 0
