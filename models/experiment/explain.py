"""What the policy retrieved for one window, and how much each item counted: `xembody explain`.

For a logged "Proposed Method" run (its MLflow model, tag ``xembody.model_uri``) and one window
of the prepared data (an episode uid and a tick with a frame feature), the model's memory bank
is searched exactly as at test time (``MemoryBank.retrieve``: never the window's own episode or
robot), and the model's forward pass gives each item's compatibility gate ``g_i`` and fusion
weight ``w_i = g_i exp(S_i) / sum_j g_j exp(S_j)``. One image shows the query frame and every
retrieved item's frame with ``S_i`` (and its visual, language and embodiment cosines), ``g_i``
and ``w_i``.

The work is split so each piece runs on its own: :func:`load_policy` (a model folder, as the
MLflow model reads it, ``PolicyFolder.load``), :func:`query_window` (prepared data -> one window),
:func:`explain_window` (policy + window -> numbers) and :func:`render_explanation` (numbers +
frames -> image); :func:`explain` chains them from an MLflow run id.
"""

from __future__ import annotations

import math
import tempfile
import textwrap
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from models.ravla.windows import WindowSet

POLICY_ARTIFACT = "policy"  # the model's artifact folder (models.ravla.pyfunc.log_policy_model)
PANEL_IN = (2.4, 3.5)  # width, height of one panel of the image, inches
DPI = 120  # the image is exactly (1 + k) * 288 x 420 pixels


@dataclass
class RetrievedItem:
    rank: int  # 1 = highest S_i
    item: int  # row of the memory bank
    uid: str  # episode the item was cut from
    robot: str
    tick: int  # the item window's first tick
    score: float  # S_i = alpha cos_v + beta cos_l + gamma cos_e
    visual: float  # cos_v (centred, unit-normalized blocks; models.ravla.memory_bank)
    language: float  # cos_l
    embodiment: float  # cos_e
    gate: float  # g_i (1 when the model has no gate)
    weight: float  # fusion weight w_i (sums to 1 over the k items)
    instruction: str = ""


@dataclass
class Explanation:
    uid: str
    robot: str
    tick: int
    instruction: str
    alpha: float
    beta: float
    gamma: float
    use_gate: bool
    items: list[RetrievedItem] = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)


# -- the model ---------------------------------------------------------------------------------
def download_policy(cl, run_id: str, dst: Path) -> Path:
    """The "policy" folder of ``run_id``'s MLflow model, downloaded under ``dst``."""
    import mlflow.artifacts
    from mlflow.exceptions import MlflowException

    from models.experiment.tracking import METHOD_TAG, MODEL_URI_TAG

    try:
        run = cl.get_run(run_id)
    except MlflowException:
        raise ValueError(f"run '{run_id}': no such MLflow run in {cl.tracking_uri}") from None
    uri = run.data.tags.get(MODEL_URI_TAG)
    if not uri:
        method = run.data.tags.get(METHOD_TAG, "no xembody.method tag")
        raise ValueError(
            f"run '{run_id}' ({method}) logged no policy model (no '{MODEL_URI_TAG}' tag); by default only "
            "'Proposed Method' runs do (PoliciesConfig.log_models)"
        )
    try:
        local = Path(
            mlflow.artifacts.download_artifacts(artifact_uri=uri, dst_path=str(dst), tracking_uri=cl.tracking_uri)
        )
    except MlflowException as exc:
        raise ValueError(f"run '{run_id}': its model {uri} cannot be downloaded ({exc.message})") from None
    folder = _policy_folder(local)
    if folder is None:
        raise ValueError(f"run '{run_id}': model {uri} has no '{POLICY_ARTIFACT}' artifact folder (not a RAVLA model)")
    return folder


def _policy_folder(model_dir: Path) -> Path | None:
    """Where the pyfunc's "policy" artifact lies in a downloaded model (named in its MLmodel file)."""
    import yaml

    from models.ravla.pyfunc import CONFIG, WEIGHTS

    mlmodel = model_dir / "MLmodel"
    if mlmodel.is_file():
        doc = yaml.safe_load(mlmodel.read_text()) or {}
        rel = (
            doc.get("flavors", {}).get("python_function", {}).get("artifacts", {}).get(POLICY_ARTIFACT, {}).get("path")
        )
        if rel and (model_dir / rel / WEIGHTS).is_file():
            return model_dir / rel
    for cfg in sorted(model_dir.rglob(CONFIG)):  # a folder laid out otherwise: the one holding the weights
        if (cfg.parent / WEIGHTS).is_file():
            return cfg.parent
    return None


def load_policy(folder: Path):
    """The policy of a model folder (weights, config, statistics, prompts, memory bank), read as the
    MLflow model reads it (``models.ravla.pyfunc.PolicyFolder.load``); the result has ``cfg``,
    ``stats``, ``prompts``, ``model`` (in eval mode) and ``bank`` (None without retrieval)."""
    from models.ravla.pyfunc import PolicyFolder

    return PolicyFolder.load(folder)


# -- the window --------------------------------------------------------------------------------
def _tick_list(ticks: Sequence[int]) -> str:
    t = sorted(ticks)
    if len(t) <= 8:
        return ", ".join(map(str, t))
    stride = math.gcd(*np.diff(t).tolist())
    regular = t == list(range(t[0], t[-1] + 1, stride))
    return f"{t[0]}, {t[0] + stride}, ..., {t[-1]}" + (f" (every {stride})" if regular else f" ({len(t)} ticks)")


def _episode_keys(prepared, robot: str) -> list[str]:
    from assets.episodes.sidecars import read_episode_meta

    return [m["episode_key"] for r, d in prepared.datasets() if r == robot for m in read_episode_meta(d)]


def query_window(prepared, policy, uid: str, tick: int) -> tuple[WindowSet, dict[str, dict]]:
    """The policy input of episode ``uid``'s window starting at ``tick`` (a WindowSet of one row), normalized
    with the model's statistics, and the prepared data's episode info (instructions) of every robot."""
    from assets.episodes.frame_reader import camera_keys
    from assets.windows.prepare import load_episodes
    from models.ravla.features import FEATURES_FILE, load_features
    from models.ravla.windows import episode_tensors, window_set

    robot = uid.split("/", 1)[0]
    robots = sorted({r for r, _ in prepared.datasets()})
    if robot not in robots:
        raise ValueError(
            f"episode '{uid}': no robot '{robot}' in {prepared.root} (robots: {', '.join(robots)}; "
            "an episode is named <robot>/<episode_key>)"
        )
    found = prepared.locate(uid)
    if found is None:
        known = sorted(f"{robot}/{m}" for m in _episode_keys(prepared, robot))
        raise ValueError(
            f"episode '{uid}': not in {prepared.root} ({len(known)} episodes of {robot}, e.g. {', '.join(known[:3])})"
        )
    ddir, _ = found
    episodes = {e.uid: e for e in load_episodes(ddir)}
    ep = episodes[uid]
    if not 0 <= tick < ep.n_ticks:
        raise ValueError(f"step {tick} is out of range: episode '{uid}' has ticks 0..{ep.n_ticks - 1}")
    features = load_features(prepared.path(FEATURES_FILE))
    featured = sorted(features.visual.get(uid, {}))
    if featured and tick not in featured:
        raise ValueError(
            f"step {tick}: episode '{uid}' has no frame feature there ({FEATURES_FILE} holds ticks {_tick_list(featured)})"
        )
    if not featured and camera_keys(ddir):
        raise ValueError(f"episode '{uid}': {prepared.path(FEATURES_FILE)} has no frame features for it")
    info = prepared.episode_info()
    stride = math.gcd(*np.diff(featured).tolist()) if len(featured) > 1 else 1  # the feature stride
    ws = window_set([episode_tensors(ep, info, policy.stats, policy.cfg)], stride or 1, features, policy.cfg)
    return ws.subset(np.flatnonzero(ws.start == tick)), info


# -- the numbers -------------------------------------------------------------------------------
def retrieve_with_components(bank, ws: WindowSet, cfg):
    """``MemoryBank.search`` under the model's weights: indices, S_i and the per-block cosines."""
    from models.retrieval.index import RetrievalWeights

    return bank.search(
        ws, RetrievalWeights(cfg.alpha, cfg.beta, cfg.gamma), cfg.top_k, per_episode=cfg.items_per_episode
    )


def explain_window(policy, ws: WindowSet, row: int = 0, info: Mapping[str, dict] | None = None) -> Explanation:
    """Top-k items of window ``row`` of ``ws`` with S_i and its cosines, and the model's g_i and fusion
    weights from its forward pass; ``info`` (uid -> {"instruction": ...}) names the items' instructions."""
    import torch

    from models.ravla.training import Retrieved, batch_arrays
    from models.ravla.windows import as_torch

    cfg = policy.cfg
    if not cfg.use_retrieval or policy.bank is None:
        raise ValueError("this model does not retrieve (use_retrieval is off): there is nothing to explain")
    if not 0 <= row < len(ws):
        raise ValueError(f"row {row} is out of range: the window set has {len(ws)} window(s)")
    one = ws.subset(np.array([row]))
    res = retrieve_with_components(policy.bank, one, cfg)
    ret = Retrieved(res.indices, res.scores.astype(np.float32), np.full(res.indices.shape, np.nan, np.float32))
    policy.model.eval()
    with torch.no_grad():
        out = policy.model(as_torch(batch_arrays(one, np.array([0]), policy.bank, ret)))
    gate, weight = out["gate"][0].numpy(), out["weights"][0].numpy()
    bank, info = policy.bank, info or {}
    items = []
    for j, it in enumerate(res.indices[0].tolist()):
        v, lang, e = (float(c) for c in res.components[0, j])
        items.append(
            RetrievedItem(
                rank=j + 1,
                item=int(it),
                uid=bank.uids[it],
                robot=bank.robots[it],
                tick=int(bank.items.start[it]),
                score=float(res.scores[0, j]),
                visual=v,
                language=lang,
                embodiment=e,
                gate=float(gate[j]),
                weight=float(weight[j]),
                instruction=info.get(bank.uids[it], {}).get("instruction", ""),
            )
        )
    q = one.episodes[one.episode[0]]
    return Explanation(
        uid=q.uid,
        robot=q.robot,
        tick=int(one.start[0]),
        instruction=getattr(q, "instruction", ""),
        alpha=float(cfg.alpha),
        beta=float(cfg.beta),
        gamma=float(cfg.gamma),
        use_gate=bool(cfg.use_gate),
        items=items,
    )


# -- the image ---------------------------------------------------------------------------------
def _wrap(text: str, width: int = 30, lines: int = 3) -> str:
    out = textwrap.wrap(text, width) or [""]
    if len(out) > lines:
        out = out[:lines]
        out[-1] = out[-1][: width - 3] + "..."
    return "\n".join(out)


def render_explanation(expl: Explanation, frames: Sequence[np.ndarray | None], out_png: Path, title: str = "") -> Path:
    """One PNG: the query frame, then each retrieved item's frame with S_i, its cosines, g_i and w_i.

    ``frames`` holds the query's frame then one per item, in rank order (None: no camera image)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    k = len(expl.items)
    if len(frames) != k + 1:
        raise ValueError(f"frames: expected {k + 1} (the query and {k} items), got {len(frames)}")
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, k + 1, figsize=(PANEL_IN[0] * (k + 1), PANEL_IN[1]), dpi=DPI, squeeze=False)
    texts = [f"{expl.uid}\ntick {expl.tick}\n{_wrap(expl.instruction)}"]
    texts += [
        f"{it.uid}\ntick {it.tick}\n{_wrap(it.instruction)}\n"
        f"S={it.score:.3f} (v {it.visual:.2f} l {it.language:.2f} e {it.embodiment:.2f})\n"
        f"g={it.gate:.3f}{'' if expl.use_gate else ' (no gate)'}  w={it.weight:.3f}"
        for it in expl.items
    ]
    heads = [f"query: {expl.robot}"] + [f"#{it.rank} {it.robot}" for it in expl.items]
    for ax, frame, head, text in zip(axes[0], frames, heads, texts):
        if frame is None:
            ax.imshow(np.full((8, 8, 3), 0.85))
            ax.text(3.5, 3.5, "no camera", ha="center", va="center", fontsize=8)
        else:
            ax.imshow(np.asarray(frame), interpolation="nearest")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(head, fontsize=9, fontweight="bold")
        ax.text(0.5, -0.04, text, transform=ax.transAxes, ha="center", va="top", fontsize=7)
    for s in axes[0][0].spines.values():
        s.set_edgecolor("tab:red")
        s.set_linewidth(2.5)
    head = f"S = {expl.alpha:g} cos_v + {expl.beta:g} cos_l + {expl.gamma:g} cos_e;  w = g exp(S) / sum g exp(S)"
    fig.suptitle(f"{title}\n{head}" if title else head, fontsize=8)
    fig.subplots_adjust(left=0.01, right=0.99, top=0.84, bottom=0.36, wspace=0.12)
    fig.savefig(out_png, dpi=DPI)
    plt.close(fig)
    return out_png


def _item_frames(prepared, expl: Explanation) -> tuple[list[np.ndarray | None], list[str]]:
    """Each item's frame at its window's first tick from the dataset that holds its episode, and what could
    not be read."""
    from assets.episodes.frame_reader import FrameReadError, camera_keys, read_tick_frames

    robots = {r for r, _ in prepared.datasets()}
    frames, problems = [], []
    for it in expl.items:
        if it.robot not in robots:
            frames.append(None)
            problems.append(f"item #{it.rank}: robot '{it.robot}' is not in the prepared data")
            continue
        found = prepared.locate(it.uid)
        if found is None or not camera_keys(found[0]):
            frames.append(None)
            if found is None:
                problems.append(
                    f"item #{it.rank}: episode '{it.uid}' is not in {prepared.root} (data changed since training?)"
                )
            continue
        try:
            frames.append(read_tick_frames(found[0], found[1], np.array([it.tick]))[0])
        except FrameReadError as exc:
            frames.append(None)
            problems.append(f"item #{it.rank}: {exc}")
    return frames, problems


def explain(cl, run_id: str, prepared_root: Path, episode_uid: str, step: int, out_png: Path) -> dict:
    """Explain run ``run_id``'s prediction for episode ``episode_uid`` at tick ``step``: writes ``out_png``
    and returns the numbers (``Explanation.to_dict()`` plus ``run_id``, ``image`` and ``warnings``)."""
    from assets.episodes.frame_reader import camera_keys, read_tick_frames
    from assets.windows.prepared import PreparedData

    prepared = PreparedData(Path(prepared_root))
    with tempfile.TemporaryDirectory() as d:  # the policy is read into memory: the download can go
        policy = load_policy(download_policy(cl, run_id, Path(d)))
    run = cl.get_run(run_id)
    if not policy.cfg.use_retrieval or policy.bank is None:
        raise ValueError(f"run '{run_id}': its model does not retrieve (use_retrieval is off); nothing to explain")
    ws, info = query_window(prepared, policy, episode_uid, int(step))
    expl = explain_window(policy, ws, 0, info)
    report = prepared.report()
    warnings = []
    version = run.data.tags.get("xembody.dataset_version")
    if version and version != report.get("fingerprint"):
        warnings.append(
            f"the run was trained on dataset version {version}, the prepared data is {report.get('fingerprint')}"
        )
    qdir = ws.episodes[0].raw.dataset_dir
    q_frame = None
    if qdir is not None and camera_keys(qdir):
        q_frame = read_tick_frames(qdir, ws.episodes[0].raw.episode_index, np.array([expl.tick]))[0]
    frames, problems = _item_frames(prepared, expl)
    warnings += problems
    method = run.data.tags.get("xembody.method", "")
    title = f"run {run_id[:8]}" + (f" ({method})" if method else "")
    image = render_explanation(expl, [q_frame, *frames], Path(out_png), title)
    return {"run_id": run_id, **expl.to_dict(), "image": str(image), "warnings": warnings}


def format_explanation(result: Mapping) -> str:
    """The retrieved items of an :func:`explain` result as a text table."""
    from models.experiment.reports import format_table

    header = ["#", "item (episode @ tick)", "robot", "S_i", "cos_v", "cos_l", "cos_e", "g_i", "w_i"]
    rows = [
        [
            str(it["rank"]),
            f"{it['uid']} @ {it['tick']}",
            it["robot"],
            f"{it['score']:.3f}",
            f"{it['visual']:.3f}",
            f"{it['language']:.3f}",
            f"{it['embodiment']:.3f}",
            f"{it['gate']:.3f}",
            f"{it['weight']:.3f}",
        ]
        for it in result["items"]
    ]
    title = (
        f"{result['uid']} @ tick {result['tick']} ({result['robot']}): {result['instruction']}\n"
        f"S_i = {result['alpha']:g} cos_v + {result['beta']:g} cos_l + {result['gamma']:g} cos_e"
        + ("" if result["use_gate"] else "; this model has no gate (g_i = 1)")
    )
    lines = [format_table(header, rows, title)]
    lines += [f"warning: {w}" for w in result.get("warnings", [])]
    if result.get("image"):
        lines.append(f"image: {result['image']}")
    return "\n".join(lines)
