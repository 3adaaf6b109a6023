"""The curation evaluation: the judge and the baselines on the share the judge never saw."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from assets.curation.engine import EngineConfig, EpisodeRef, decode_stage, load_stage
from models.judge.training import (
    EVAL_FRAMES,
    SUCCESS_QUERY,
    TrainedJudge,
    binary_metrics,
    random_baseline,
    topk_baseline,
)

FAILURE_KINDS = ("missed_grasp", "wrong_place", "stall")


def evaluate(
    refs: list[EpisodeRef],
    labels: dict[str, dict],
    trained: TrainedJudge,
    frames: tuple[int, ...] = EVAL_FRAMES,
    layouts: tuple[str, ...] = ("tile", "stream"),
    baselines: bool = True,
    progress: Callable[[str], None] | None = None,
) -> dict:
    """Metrics of failure and calibration-error detection on every episode outside the labelled share."""
    from assets.curation.engine import residual
    from assets.episodes.frame_reader import read_tick_frames

    share = set(trained.share)
    evals = [r for r in refs if r.uid not in share and r.uid in labels]
    failed = np.array([not labels[r.uid]["success"] for r in evals])
    miscal = np.array(["miscalibration" in labels[r.uid].get("defects", []) for r in evals])
    share_refs = [r for r in refs if r.uid in share]
    share_failed = np.array([not labels[r.uid]["success"] for r in share_refs])
    share_miscal = np.array(["miscalibration" in labels[r.uid].get("defects", []) for r in share_refs])
    out: dict = {
        "episodes": len(evals),
        "share": len(share),
        "failures": int(failed.sum()),
        "miscalibrated": int(miscal.sum()),
        "failure": {},
        "calibration": {},
        "by_kind": {},
        "residual_threshold": trained.residual_threshold,
    }
    encoder = None
    if baselines:
        from models.encoders.frozen import image_encoder

        encoder = image_encoder()
    for n in frames:
        probs = {lay: [] for lay in layouts}
        residuals, emb = [], []
        for r in evals:
            item = load_stage(r, EngineConfig(frames=n))
            raw = read_tick_frames(r.dataset_dir, r.episode_index, item.ticks)
            for lay in layouts if trained.judge.success is not None else ():
                req = decode_stage(item, SUCCESS_QUERY, EngineConfig(frames=n, layout=lay), raw).requests[0][1]
                probs[lay].append(trained.judge.success_prob(req))
            cal = r.calibration
            residuals.append(residual(r.robot, raw, item.q, item.gripper, cal).score if cal else np.nan)
            if encoder is not None:
                emb.append(encoder.encode(raw).mean(0))
        for lay in layouts if trained.judge.success is not None else ():
            pred = np.array(probs[lay]) < 0.5
            out["failure"][f"judge/{lay}/n{n}"] = binary_metrics(failed, pred)
            if lay == layouts[0]:
                for kind in FAILURE_KINDS:
                    is_kind = np.array([labels[r.uid].get("failure") == kind for r in evals])
                    out["by_kind"].setdefault(kind, {})[f"n{n}"] = {
                        "episodes": int(is_kind.sum()),
                        "detected": int((is_kind & pred).sum()),
                        "missed": int((is_kind & ~pred).sum()),
                    }
                out["by_kind"].setdefault("success", {})[f"n{n}"] = {
                    "episodes": int((~failed).sum()),
                    "flagged": int((~failed & pred).sum()),
                }
        res = np.array(residuals)
        out["calibration"][f"residual/n{n}"] = binary_metrics(
            miscal, np.nan_to_num(res, nan=0.0) > trained.residual_threshold
        )
        if encoder is not None and (share_failed.any() or share_miscal.any()):  # positives to rank by
            share_emb = []
            for r in share_refs:
                item = load_stage(r, EngineConfig(frames=n))
                share_emb.append(encoder.encode(read_tick_frames(r.dataset_dir, r.episode_index, item.ticks)).mean(0))
            share_emb = np.stack(share_emb)
            if share_failed.any():
                out["failure"][f"vectordb/n{n}"] = topk_baseline(np.stack(emb), share_emb[share_failed], failed)
            if share_miscal.any():
                out["calibration"][f"vectordb/n{n}"] = topk_baseline(np.stack(emb), share_emb[share_miscal], miscal)
        if progress is not None:
            f1 = out["failure"].get(f"judge/{layouts[0]}/n{n}", {}).get("f1", float("nan"))
            progress(f"n={n}: failure F1 {f1:.3f}, calibration F1 {out['calibration'][f'residual/n{n}']['f1']:.3f}")
    for name, y in (("failure", failed), ("calibration", miscal)):
        rate = (
            float(np.mean(share_failed if name == "failure" else share_miscal)) if len(share_refs) else float(y.mean())
        )
        out[name]["random_known"] = random_baseline(y, rate)
        out[name]["coin_flip"] = random_baseline(y, 0.5)
    return out


def f1_plot(result: dict):
    """F1 against the number of frames for each layout, with the baselines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, task in zip(axes, ("failure", "calibration")):
        rows = result[task]
        series: dict[str, list[tuple[int, float]]] = {}
        for key, m in rows.items():
            parts = key.split("/")
            if parts[-1].startswith("n"):
                series.setdefault("/".join(parts[:-1]), []).append((int(parts[-1][1:]), m["f1"]))
        for name, pts in sorted(series.items()):
            pts.sort()
            ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", label=name)
        for base in ("random_known", "coin_flip"):
            if base in rows:
                ax.axhline(rows[base]["f1"], linestyle="--", linewidth=1, color="grey" if base == "coin_flip" else "k")
                ax.text(ax.get_xlim()[0], rows[base]["f1"], f" {base}", fontsize=7, va="bottom")
        ax.set_title(f"{task} detection (unseen share, n = {result['episodes']})")
        ax.set_xlabel("frames per episode")
        ax.set_ylabel("F1")
        ax.set_ylim(0, 1.02)
        ax.legend(fontsize=7)
    fig.tight_layout()
    return fig
