"""What the curation stage does, without Dagster: build a backend, run a query, write the mask,
evaluate the judge, and track the judge and its evaluation in MLflow (experiment ``curation``)."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path

from assets.core.files import atomic_write_bytes
from assets.curation.backend import Backend
from assets.curation.cache import AnswerCache
from assets.curation.engine import EngineConfig, EpisodeAnswers, EpisodeRef, run_query
from assets.curation.mask import build_mask, prompt_hash
from assets.curation.openai_backend import OpenAIConfig
from assets.curation.queries import Condition, Predicate, Query, builtin_query, question_query

CURATION_EXPERIMENT = "curation"
SCORES_FILE = "semantic_scores.json"


def make_backend(
    kind: str,
    judge_dir: Path | None,
    base_url: str = "",
    model: str = "",
    api_key_env: str = OpenAIConfig.api_key_env,
    timeout_s: float = OpenAIConfig.timeout_s,
    max_retries: int = OpenAIConfig.max_retries,
    concurrency: int = OpenAIConfig.max_concurrency,
) -> Backend:
    """``embedded`` (the trained judge in ``judge_dir``) or ``openai`` (an OpenAI-compatible server)."""
    if kind == "embedded":
        from models.judge.model import EmbeddedJudge

        if judge_dir is None:
            raise ValueError("the embedded backend needs a trained judge folder")
        return EmbeddedJudge.load(judge_dir)
    if kind == "openai":
        from assets.curation.openai_backend import OpenAIBackend

        if not model:
            raise ValueError("the openai backend needs a model name (--model / curation.model)")
        return OpenAIBackend(
            OpenAIConfig(
                base_url=base_url,
                model=model,
                api_key_env=api_key_env,
                timeout_s=timeout_s,
                max_retries=max_retries,
                max_concurrency=concurrency,
            )
        )
    raise ValueError(f"unknown backend '{kind}'; one of embedded, openai")


def resolve_query(text: str, predicate: Predicate | None = None) -> Query:
    """A built-in query by name, else a one-condition query from the question's text."""
    try:
        return builtin_query(text, predicate)
    except ValueError:
        return question_query(text, predicate=predicate)


def answers_doc(answers: list[EpisodeAnswers], query: Query, backend: Backend, cfg: EngineConfig, stats) -> dict:
    return {
        "query": dataclasses.asdict(query),
        "prompt_hash": prompt_hash(query, cfg),
        "backend": backend.name,
        "model": backend.model,
        "engine": dataclasses.asdict(cfg),
        "answers": [dataclasses.asdict(a) for a in answers],
        "stats": {
            "episodes": stats.episodes,
            "backend_calls": stats.backend_calls,
            "cache_hits": stats.cache_hits,
            "errors": stats.errors,
            "wall_s": round(stats.wall_s, 3),
            "stage_s": {k: round(v, 3) for k, v in stats.seconds.items()},
        },
    }


def run_scores(
    refs: list[EpisodeRef],
    query_text: str,
    backend: Backend,
    cfg: EngineConfig,
    cache_path: Path,
    out_dir: Path,
    log: Callable[[str], None] | None = None,
) -> dict:
    """Run the query over the episodes, write ``semantic_scores.json``; returns the run's summary."""
    from tqdm import tqdm

    query = resolve_query(query_text)
    with tqdm(total=len(refs), desc=f"curation {query.name}", unit="ep", disable=log is None) as bar:
        answers, stats = run_query(refs, query, backend, cfg, AnswerCache(cache_path), progress=lambda a: bar.update(1))
    doc = answers_doc(answers, query, backend, cfg, stats)
    atomic_write_bytes(Path(out_dir) / SCORES_FILE, json.dumps(doc, indent=1, sort_keys=True).encode())
    if log is not None:
        log(f"{query.name}: {stats.episodes} episodes, {stats.backend_calls} backend calls, {stats.cache_hits} cached")
    return {"query": query.name, **doc["stats"]}


def read_scores(folder: Path) -> dict:
    p = Path(folder) / SCORES_FILE
    if not p.is_file():
        raise FileNotFoundError(f"{p}: missing; materialize 'semantic_scores' first")
    return json.loads(p.read_text())


def _query_from_doc(d: dict) -> Query:
    conds = tuple(Condition(**c) for c in d["conditions"])
    pred = {k: tuple(v) if isinstance(v, list) else v for k, v in d["predicate"].items()}
    return Query(d["name"], conds, Predicate(**pred))


def mask_from_scores(folder: Path, mode: str, tau: float, k: int, inputs_version: str) -> dict:
    doc = read_scores(folder)
    answers = [EpisodeAnswers(**a) for a in doc["answers"]]
    cfg = EngineConfig(**doc["engine"])
    return build_mask(
        answers,
        _query_from_doc(doc["query"]),
        mode,
        tau,
        k,
        cfg,
        doc["backend"],
        doc["model"],
        doc["prompt_hash"],
        inputs_version,
    )


def log_judge(cl, cfg, folder: Path, doc: dict) -> str:
    """An MLflow run in ``curation`` with the judge checkpoint logged as a pyfunc model."""
    import mlflow

    from models.experiment.tracking import experiment_id, log_metrics, tracked_run

    exp = experiment_id(cl, CURATION_EXPERIMENT, cfg)
    with tracked_run(cl, exp, "judge", {"xembody.kind": "judge"}) as run_id:
        cl.log_param(run_id, "share_size", len(doc["share"]))
        log_metrics(cl, run_id, {"share/failures": doc["positives"], "residual_threshold": doc["residual_threshold"]})
        with mlflow.start_run(run_id=run_id):
            mlflow.pyfunc.log_model(name="judge", python_model=JudgePyfunc(), artifacts={"judge": str(folder)})
    return run_id


try:
    import mlflow.pyfunc as _pyfunc

    class JudgePyfunc(_pyfunc.PythonModel):
        """The judge as an MLflow model: rows of OpenAI ``messages`` (JSON) in, answers out."""

        def load_context(self, context) -> None:
            from models.judge.model import EmbeddedJudge

            self.judge = EmbeddedJudge.load(Path(context.artifacts["judge"]))

        def predict(self, context, model_input, params=None):
            import pandas as pd

            from assets.curation.backend import JudgeRequest

            rows = []
            for m in model_input["messages"]:
                a = self.judge.answer(JudgeRequest.from_messages(json.loads(m) if isinstance(m, str) else m))
                rows.append({"value": a.value, "text": a.text})
            return pd.DataFrame(rows)

except ImportError:  # pragma: no cover - mlflow is a dependency
    JudgePyfunc = None  # type: ignore[assignment,misc]


def run_evaluation(
    refs: list[EpisodeRef],
    folder: Path,
    frames: tuple[int, ...],
    layouts: tuple[str, ...],
    baselines: bool,
    cl,
    cfg,
    log: Callable[[str], None] | None = None,
) -> tuple[dict, str]:
    """Evaluate the trained judge on the unseen share; results to ``evaluation.json``, plot and MLflow."""
    from models.experiment.tracking import experiment_id, log_figure, log_json_artifact, log_metrics, tracked_run
    from models.judge.evaluation import evaluate, f1_plot
    from models.judge.model import EmbeddedJudge
    from models.judge.training import TrainedJudge, episode_labels

    folder = Path(folder)
    training = json.loads((folder / "judge" / "training.json").read_text())
    trained = TrainedJudge(
        EmbeddedJudge.load(folder / "judge"), training["residual_threshold"], training["share"], training["positives"]
    )
    res = evaluate(refs, episode_labels(refs), trained, frames, layouts, baselines, progress=log)
    atomic_write_bytes(folder / "evaluation.json", json.dumps(res, indent=1, sort_keys=True).encode())
    fig = f1_plot(res)
    fig.savefig(folder / "curation_f1.png", dpi=110)
    exp = experiment_id(cl, CURATION_EXPERIMENT, cfg)
    with tracked_run(cl, exp, "evaluation", {"xembody.kind": "curation_evaluation"}) as run_id:
        flat = {}
        for task in ("failure", "calibration"):
            for key, m in res[task].items():
                for metric, v in m.items():
                    flat[f"{task}/{key.replace('/', '_')}/{metric}"] = v
        log_metrics(cl, run_id, flat)
        log_json_artifact(cl, run_id, res, "evaluation.json")
        log_figure(cl, run_id, fig, "curation_f1.png")
    return res, run_id
