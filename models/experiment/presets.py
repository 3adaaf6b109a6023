"""Named training budgets of the policy experiment: what a Materialize, the demo, the inbox sensor and
the weekly schedule spend, picked by name.

A preset fixes the epochs, the seeds, which window starts each role uses (``WindowSampling``) and the
Drake work (``Budgets``); everything else comes from ``RAVLAConfig``. ``full`` is exactly the
defaults of those dataclasses (the budget the papers' tables are measured with); ``demo`` is the
smallest budget that still trains every method on every seed. ``cost`` is what a person reads before
starting one: measured on the 2-core machine of docs/benchmarks.md, ``small`` profile.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from enum import StrEnum

from models.experiment.policy_experiment import METHODS, Budgets
from models.ravla.configuration_ravla import RAVLAConfig
from models.ravla.windows import WindowSampling


class PresetName(StrEnum):
    """The presets by name (the Dagster Launchpad lists these values)."""

    demo = "demo"
    full = "full"


DEFAULT_SEEDS = (0, 1, 2, 3, 4)
FULL_FINE_TUNE_EPOCHS = 10
CLOSED_LOOP_METHODS = ("champion", "logged")  # the target fine-tuning baseline's epochs on the few-shot share


@dataclass(frozen=True)
class TrainingPreset:
    name: str
    cost: str  # expected wall time, shown in the asset descriptions and the Launchpad
    epochs: int = RAVLAConfig.epochs
    fine_tune_epochs: int = FULL_FINE_TUNE_EPOCHS
    seeds: tuple[int, ...] = DEFAULT_SEEDS
    sampling: WindowSampling = field(default_factory=WindowSampling)
    budgets: Budgets = field(default_factory=Budgets)
    # After the experiment, train one method on the curated vs every kept source-train episode
    # (models/experiment/curation_payoff.py): two runs per seed, and frame_features encodes the filtered episodes.
    curation_payoff: bool = True
    # Closed-loop evaluation (models/experiment/closed_loop.py): unseen scenes per target robot, and whose
    # models run beside the expert and hold: "champion" (the registered champion) or "logged" (every
    # policy run that logged a model).
    closed_loop_scenes: int = 20
    closed_loop_methods: str = "logged"

    def __post_init__(self) -> None:
        if self.epochs < 0 or self.fine_tune_epochs < 0:
            raise ValueError(f"preset {self.name!r}: epochs must be >= 0; got {self.epochs}, {self.fine_tune_epochs}")
        if not self.seeds:
            raise ValueError(f"preset {self.name!r}: at least one seed")
        if self.closed_loop_scenes < 0 or self.closed_loop_methods not in CLOSED_LOOP_METHODS:
            raise ValueError(
                f"preset {self.name!r}: closed_loop_scenes must be >= 0 and closed_loop_methods one of "
                f"{CLOSED_LOOP_METHODS}; got {self.closed_loop_scenes}, {self.closed_loop_methods!r}"
            )

    def summary(self) -> str:
        s = self.sampling
        return (
            f"{self.name}: {len(METHODS)} methods x {len(self.seeds)} seeds, {self.epochs} epochs "
            f"(fine-tuning {self.fine_tune_epochs}), training windows every {s.train_stride} ticks, "
            f"frames encoded every {s.feature_stride}; {self.cost}"
            + ("; then the curation comparison (2 arms x the seeds)" if self.curation_payoff else "")
        )


PRESETS: dict[str, TrainingPreset] = {
    PresetName.demo: TrainingPreset(
        "demo",
        "about 4 min of training and decoding on 2 cores (small profile, 3 seeds); the whole demo graph "
        "stays within 10 min",
        epochs=8,
        fine_tune_epochs=3,
        seeds=(0, 1, 2),
        sampling=WindowSampling(feature_stride=8, train_stride=8, memory_stride=8, eval_stride=8),
        budgets=Budgets(gate_label_pairs=60, rcs_windows_per_robot=3, decoded_per_robot=4),
        # Off: 6 more BC-VLA runs (2 arms x 3 seeds), estimated at 20-40 s from the demo's measured `policies`
        # (287 s for 30 learned runs, BC-VLA's step a third of the full method's; docs/benchmarks.md), would
        # take the demo (588 s) past its 10 minutes. benchmarks/curation_payoff.py runs it at this budget.
        curation_payoff=False,
        closed_loop_scenes=10,
        closed_loop_methods="champion",
    ),
    PresetName.full: TrainingPreset("full", "several hours on 2 cores (small profile); minutes on a GPU"),
}


def get_preset(name: str, **overrides) -> TrainingPreset:
    """The preset called ``name`` with ``overrides`` (fields of ``TrainingPreset``) applied."""
    try:
        preset = PRESETS[PresetName(name)]
    except ValueError:
        raise ValueError(f"unknown training preset {name!r}; known: {', '.join(PRESETS)}") from None
    return replace(preset, **overrides) if overrides else preset


def presets_text() -> str:
    """One line per preset, for descriptions."""
    return "; ".join(p.summary() for p in PRESETS.values())
