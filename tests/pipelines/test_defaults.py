"""One source for every default: the CLI, the Dagster config/resources and the domain dataclasses agree,
and the Launchpad offers the training presets by name."""

from dataclasses import fields

from assets.core.store import DEFAULT_DATA_ROOT
from assets.episodes.ingest import IngestConfig
from assets.generator.profiles import DEFAULT_PROFILE
from assets.windows.splits import SplitConfig
from assets.windows.windowing import WindowConfig
from models.encoders.frozen import DEFAULT_IMAGE_PX
from models.experiment.policy_experiment import Budgets
from models.experiment.presets import PRESETS, PresetName, get_preset
from models.ravla.configuration_ravla import RAVLAConfig
from models.ravla.windows import WindowSampling
from pipelines.app.cli import build_parser
from pipelines.defs.ingest import SyncConfig
from pipelines.defs.policy import PoliciesConfig, TrainingResource
from pipelines.defs.prepare import PrepareResource, SplitsConfig
from pipelines.defs.resources import DatasetResource, MlflowResource, StorageResource


def test_window_shape_has_one_source():
    assert PrepareResource().n_obs_steps == WindowConfig().n_obs_steps == 2
    assert PrepareResource().chunk_size == WindowConfig().chunk_size == RAVLAConfig().chunk_size == 16


def test_splits_and_ingest_configs_derive_from_the_domain():
    s = SplitsConfig()
    d = SplitConfig()
    assert s.split_config() == d
    assert tuple(s.target_robots) == d.target_robots and s.target_few_shot == d.target_few_shot
    ing = SyncConfig().ingest_config()
    assert ing == IngestConfig()


def test_training_resource_and_full_preset_are_the_dataclass_defaults():
    r = TrainingResource()
    assert r.image_px == DEFAULT_IMAGE_PX
    assert (r.alpha, r.beta, r.gamma) == (RAVLAConfig.alpha, RAVLAConfig.beta, RAVLAConfig.gamma)
    assert (r.action_space, r.keypose_head) == (RAVLAConfig.action_space, RAVLAConfig.keypose_head)
    assert r.base_config(PrepareResource()) == RAVLAConfig()
    full = PRESETS[PresetName.full]
    assert full.epochs == RAVLAConfig().epochs
    assert full.sampling == WindowSampling() and full.budgets == Budgets()
    # A run config that overrides nothing trains exactly the preset.
    for name in PRESETS:
        assert PoliciesConfig().preset(get_preset(name)) == get_preset(name)


def test_run_config_overrides_only_what_it_names():
    demo = get_preset("demo")
    p = PoliciesConfig(epochs=0, seeds=[7], decoded_per_robot=1).preset(demo)
    assert p.epochs == 0 and p.seeds == (7,) and p.budgets.decoded_per_robot == 1
    assert p.fine_tune_epochs == demo.fine_tune_epochs and p.sampling == demo.sampling
    assert p.budgets.gate_label_pairs == demo.budgets.gate_label_pairs
    # -1 is "the preset's"; 0 is a value.
    assert PoliciesConfig(epochs=-1).preset(demo).epochs == demo.epochs


def test_the_ui_default_is_the_cheap_preset_and_names_its_cost():
    assert TrainingResource().preset == PresetName.demo
    assert set(PRESETS) == {"demo", "full"}
    for p in PRESETS.values():
        assert p.cost and p.name in p.summary()
    desc = TrainingResource.model_fields["preset"].description
    assert "demo:" in desc and "full:" in desc and "hours" in desc


def test_unknown_preset_names_the_known_ones():
    import pytest

    with pytest.raises(ValueError, match="unknown training preset 'fast'; known: demo, full"):
        get_preset("fast")


def test_launchpad_offers_the_presets_by_name():
    from dagster import Enum

    from pipelines.definitions import MAIN_JOB, defs

    job = defs.resolve_job_def(MAIN_JOB)
    training = job.run_config_schema.config_type.fields["resources"].config_type.fields["training"]
    preset = training.config_type.fields["config"].config_type.fields["preset"]
    kind = getattr(preset.config_type, "inner_type", preset.config_type)  # optional: it has a default
    assert isinstance(kind, Enum)
    assert [v.config_value for v in kind.enum_values] == ["demo", "full"]
    assert preset.default_value == "demo"


def test_profile_data_and_tracking_folder_have_one_source(monkeypatch):
    monkeypatch.delenv("XEMBODY_PROFILE", raising=False)
    monkeypatch.delenv("XEMBODY_DATA", raising=False)
    assert DatasetResource().profile == DEFAULT_PROFILE == "small"
    assert StorageResource().root == DEFAULT_DATA_ROOT
    assert MlflowResource().root == f"{DEFAULT_DATA_ROOT}/mlflow"
    args = build_parser().parse_args(["demo"])
    assert (args.profile, args.data) == (DEFAULT_PROFILE, DEFAULT_DATA_ROOT)


def test_dataclass_fields_each_have_their_default_once():
    # The Dagster-side fields that mirror a dataclass carry the dataclass's value, not a retyped literal.
    mirrored = {f.name for f in fields(IngestConfig)} & set(SyncConfig.model_fields)
    for name in mirrored - {"tolerance_s", "mapping", "control_rate_hz"}:  # None-able: sentinels in Dagster
        assert SyncConfig.model_fields[name].default == getattr(IngestConfig, name), name


def test_curation_defaults_have_one_source():
    """frames / layout (EngineConfig), mode / tau / top-k (OperatorConfig: k = 10), the backend's timeout,
    retries and concurrency (OpenAIConfig, EngineConfig), the judge's share and the evaluation sweep: the
    CLI (`xembody query`), the Dagster config and resource, and the domain dataclasses agree."""
    from assets.curation.engine import EngineConfig
    from assets.curation.openai_backend import LOCAL_BASE_URL, OpenAIConfig
    from assets.curation.queries import OperatorConfig
    from assets.curation.sampling import LAYOUTS
    from models.judge.training import DEFAULT_SHARE, EVAL_FRAMES
    from pipelines.defs.curate import CuratedConfig, CurationResource, EvaluationConfig, ScoresConfig

    engine, op = EngineConfig(), OperatorConfig()
    args = build_parser().parse_args(["query", "some/dataset", "clean"])
    scores, curated, res = ScoresConfig(), CuratedConfig(), CurationResource()
    assert (args.frames, args.layout) == (scores.frames, scores.layout) == (engine.frames, engine.layout) == (6, "tile")
    assert (args.mode, args.tau, args.k) == (curated.mode, curated.tau, curated.k) == (op.mode, op.tau, op.k)
    assert op.k == 10  # one top-k: the CLI's and apply_operator's (docs/curation.md)
    assert args.timeout == res.timeout_s == OpenAIConfig.timeout_s
    assert args.retries == res.max_retries == OpenAIConfig.max_retries
    assert args.concurrency == res.concurrency == engine.concurrency
    assert res.api_key_env == OpenAIConfig.api_key_env and res.base_url == LOCAL_BASE_URL
    assert res.judge_share == DEFAULT_SHARE
    ev = EvaluationConfig()
    assert tuple(ev.frames) == EVAL_FRAMES and tuple(ev.layouts) == LAYOUTS


def test_the_curation_comparison_is_on_in_full_off_in_demo_and_has_one_default_method():
    from models.experiment.curation_payoff import DEFAULT_METHOD, payoff_method

    assert get_preset("full").curation_payoff and not get_preset("demo").curation_payoff
    assert TrainingResource().training_preset() == get_preset("demo")  # unset: the preset's
    assert TrainingResource(curation_payoff=True).training_preset().curation_payoff
    assert not TrainingResource(preset="full", curation_payoff=False).training_preset().curation_payoff
    assert PoliciesConfig().curation_method == DEFAULT_METHOD == "BC-VLA"
    assert payoff_method(DEFAULT_METHOD).learned
