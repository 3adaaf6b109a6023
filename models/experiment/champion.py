"""Which policy run becomes `champion`, and whether the alias moves: plain decisions on numbers.

``pick_candidate`` chooses the run the gate judges, ``gate_passes`` is the executable-rate gate,
``alias_verdict`` decides whether the alias moves from the current champion to the candidate.
``models.experiment.tracking.promote_if_better`` reads the numbers from MLflow and acts on the
verdict; the ``kinematic_validation`` check of the policies asset calls both.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

# The gate judges the chunks as the policy decoded them, before the validator's repair.
RAW_RATE = "drake/raw_executable_rate"


def _ape_key(run: Mapping[str, Any]) -> float:
    ape = run["ape"]
    return ape if math.isfinite(ape) else math.inf


def pick_candidate(runs: Sequence[Mapping[str, Any]]) -> Mapping[str, Any]:
    """The run with the lowest target APE among those that logged a deployable model (``has_model``),
    or among all runs when none did. References and bounds (``reference`` set: hold, the few-shot ridge,
    what sees the truth) are never candidates. A non-finite APE ranks last; of equal APEs the first
    listed wins."""
    eligible = [r for r in runs if not r.get("reference")]
    if not eligible:
        raise ValueError("no policy run to choose a champion candidate from (references are not candidates)")
    deployable = [r for r in eligible if r.get("has_model")]
    return min(deployable or eligible, key=_ape_key)


def gate_passes(executable_rate: float, min_executable_rate: float) -> bool:
    """The executable rate is finite and at least the threshold (exactly at it passes)."""
    return math.isfinite(executable_rate) and executable_rate >= min_executable_rate


@dataclass(frozen=True)
class AliasVerdict:
    move: bool  # the alias moves to the candidate
    reason: str


def alias_verdict(
    run_id: str,
    executable_rate: float,
    min_executable_rate: float,
    mine: float | None,
    champion_version: str | None = None,
    theirs: float | None = None,
    metric: str = "target/ape",
    lower_is_better: bool = True,
    rate_name: str = "drake/executable_rate",
) -> AliasVerdict:
    """Whether the `champion` alias moves to ``run_id``: its actions pass the gate, its ``metric``
    (``mine``) is finite, and it strictly beats the current champion's (``theirs``; a tie keeps the
    champion). No current champion (``champion_version`` None), or one that has not logged the metric
    (``theirs`` None) or logged a non-finite one (NaN beats nothing and is beaten by nothing, so it
    would hold the alias for ever), is replaced by any candidate that passes the rest."""
    if not gate_passes(executable_rate, min_executable_rate):
        return AliasVerdict(False, f"{rate_name} {executable_rate:.3f} < required {min_executable_rate:.3f}")
    if mine is None or not math.isfinite(mine):
        return AliasVerdict(False, f"run {run_id} has no finite '{metric}' metric")
    if champion_version is not None and theirs is not None and math.isfinite(theirs):
        better = mine < theirs if lower_is_better else mine > theirs
        if not better:
            return AliasVerdict(False, f"{metric} {mine:.4f} does not beat champion v{champion_version} ({theirs:.4f})")
    return AliasVerdict(True, f"{metric} {mine:.4f}, executable rate {executable_rate:.3f}")
