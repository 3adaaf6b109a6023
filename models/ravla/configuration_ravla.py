"""Configuration of the embodiment-aware retrieval-augmented VLA (seed 000, with seed 003's additions).

Grouped as LeRobot's policy configurations are: the input/output structure, the retrieval, the
architecture, the loss and the training preset. Every variant of the experiment (baselines and
ablations) is this configuration with a few fields changed (``models/experiment/policy_experiment.py``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Literal

from assets.windows.windowing import WindowConfig
from sim_eval.robots.descriptor import MAX_DOF, VECTOR_DIM

IMAGE_DIM = 1280  # EfficientNet-Lite0 global-average-pooled features
TEXT_DIM = 384  # all-MiniLM-L6-v2 sentence embeddings
EE_DIM = 7  # tool position over the robot's reach (3) + orientation quaternion wxyz (4)
EE_DELTA_DIM = 7  # canonical end-effector delta: dp (3), rotation vector (3), gripper (1)
TOOL_DIM = 7  # a tool-space action tick: displacement / reach (3), rotation vector (3), gripper (1)
SCENE_DIM = 18  # object and plate positions, offsets and found flags, direction, kind (scene_inputs)
MOTION_DIM = 7  # the tool's last velocity (3) and angular velocity (3), gripper opening (scene_inputs)
PHASE_DIM = 5  # the last rest: its tool offset from the tool [reach] (3), seconds since; the gripper command (keypose)


# What a config saved before a field existed was trained with (the field's default has changed since): a keypose
# model logged before 2026-12-25 regressed its rests directly.
SAVED_BEFORE = {"keypose_head": "direct"}


@dataclass(frozen=True)
class RAVLAConfig:
    # Input / output structure.
    chunk_size: int = WindowConfig.chunk_size  # Ta: actions predicted per window
    action_width: int = MAX_DOF + 1  # the unified action tensor: every robot's action padded to this width
    state_width: int = MAX_DOF + 1  # joint state (+ gripper) padded likewise
    descriptor_dim: int = VECTOR_DIM
    # "joint": the unified tensor of normalized joint actions (each body's own joint space);
    # "tool": the tool's motion in the base frame in units of reach at fixed times after the window's
    # start (models/ravla/tool_space.py), sampled at the body's ticks and decoded into its commands
    # through its own kinematics (Drake IK);
    # "keypose" (the default since 2026-12-25): where the tool comes to rest next (models/ravla/keypose.py),
    # solved by the body's own IK and joined by joint-space motions timed by a law fitted on the sources'
    # demonstrations; the policy also reads its last rest (where, how long ago). With the anchored head below,
    # the pseudo-targets preferred it to the time grid on all five sources, at the demo's budget and the full
    # one, for BC-VLA and the full method (docs/policy.md, *Anchored keyposes*).
    action_space: Literal["joint", "tool", "keypose"] = "keypose"
    # How a keypose policy places a rest: "direct" regresses each rest's displacement from the tool;
    # "anchored" (the default) predicts, per rest, a softmax over where rests lie on every body (the tool
    # itself, the instructed object, the plate, the last rest; in height the tool's, the table's, the last
    # rest's) and adds a regressed residual: the model learns *which* place comes next, the scene says
    # *where* it is (models/ravla/keypose_head.py). Read only with action_space "keypose".
    keypose_head: Literal["direct", "anchored"] = "anchored"
    # "vla": frozen image and sentence features, the embodiment block, joint state and tool pose;
    # "shared": what means the same on every body: tool pose and last motion, the instructed object's
    # and plate's positions from the camera (models/ravla/scene_inputs.py). The embodiment block then
    # conditions only the decoder (FiLM) and the gate.
    inputs: Literal["vla", "shared"] = "shared"
    # Tool-space decoding solves the tool positions only (False) or positions and orientations (True).
    # A 5-DoF body cannot follow every orientation a 6/7-DoF source recorded; the pseudo-targets chose
    # positions only (docs/policy.md).
    ik_orientation: bool = False
    # The time grid of a tool-space policy runs on "wall" seconds, or on each body's own clock ("body"):
    # a body whose demonstrations move f times the sources' reference pace runs the grid f times faster,
    # f predicted from its joint velocity limits and kinematics (models/ravla/body_speed.py). Chosen on
    # the source robots (docs/policy.md).
    clock: Literal["wall", "body"] = "body"

    # Retrieval: S_i = alpha cos(v, v_i) + beta cos(q, q_i) + gamma cos(b, b_i) over the memory bank.
    use_retrieval: bool = True
    alpha: float = 1.0  # visual
    beta: float = 1.0  # language
    gamma: float = 1.0  # embodiment (0: not embodiment-aware)
    top_k: int = 5
    use_gate: bool = True  # g_i = sigmoid(W_g [s_t; s_i; b; b_i] + c_g); False: g_i = 1
    # What the visual block of the retrieval key is: "frozen" image features, or "shared": the scene key
    # (object and plate positions, instruction direction and kind, tool position and motion, in reach
    # units; models/ravla/memory_bank.py). At most items_per_episode items of one episode in a top-k
    # (0: no limit). Chosen on the source robots (docs/policy.md).
    retrieval_keys: Literal["frozen", "shared"] = "shared"
    items_per_episode: int = 1
    # The memory bank's nearest-neighbour index (models/retrieval/index.py): "flat" (exact), "hnsw" or
    # "ivfpq" (approximate, candidates rescored exactly), or "auto": exact below AUTO_APPROX_ITEMS
    # (100k) items, ivfpq from there on. Today's banks (10-50k items) stay exact under "auto".
    index_type: Literal["flat", "hnsw", "ivfpq", "auto"] = "auto"
    # How a retrieved item is encoded. "per_window" (seed 000): h_i = MLP([s_i; what it recorded]) for every
    # (window, item) pair, s_i by the state encoder with its gradient, the item's joint actions and their
    # retargeting onto the query's body (dq) among what it recorded. "lagged": s_i and b_i come from the state
    # encoder as it was at the epoch's start (the whole bank encoded once an epoch, ``ItemCache``; no gradient
    # through the items), what an item recorded is only what means the same on every body (its tool motion:
    # the canonical end-effector delta and, in tool or keypose space, its tool targets), and h_i is linear,
    # applied after the fusion (r_t = W sum_i w_i x_i, the same as sum_i w_i W x_i). Not the default: on the
    # pseudo-targets it trained 1.5x faster per step and scored within 0.01 of "per_window", behind it on both means
    # (docs/policy.md, *Lagged item encodings*).
    item_encoding: Literal["per_window", "lagged"] = "per_window"

    # Architecture.
    d_model: int = 128  # width of each projected input block and of the hidden layers
    d_item: int = 128  # h_i, the encoded retrieved item
    embodiment_decoder: bool = True  # D_phi(z_t, e): FiLM-conditioned on the embodiment; False: shared head
    decoder: Literal["mlp", "flow"] = "mlp"  # "flow": a conditional flow-matching chunk decoder (seed 003)
    flow_steps: int = 10  # Euler steps of the flow decoder at inference
    dropout: float = 0.1

    # Loss: 1.0 MSE + 0.3 L_ret + 0.2 L_emb (seed 000 eq. 8).
    w_mse: float = 1.0
    w_ret: float = 0.3  # gate vs Drake-validated compatibility of the retrieved item (BCE)
    w_emb: float = 0.2  # embodiment range regularizer: outputs stay in the robot's normalized range

    # Training preset.
    lr: float = 1e-3  # 1e-4 left the tool-space policy undertrained at the demo's budget (docs/policy.md)
    weight_decay: float = 1e-4
    batch_size: int = 32
    # 60 (30 until 2026-12-25): the pseudo-targets preferred it for BC-VLA with anchored keyposes (docs/policy.md)
    epochs: int = 60
    train_fraction: float = 0.9  # each seed trains on its own random 90 % of the training windows
    grad_clip: float = 1.0
    fine_tune_epochs: int = 0  # > 0: after training, fine-tune on the target robots' few-shot share

    @property
    def tool_like(self) -> bool:
        """The model's output is a (C, 7) tool-space tensor: tool motion, or keyposes packed in it."""
        return self.action_space in ("tool", "keypose")

    @property
    def anchored(self) -> bool:
        """Keyposes placed by the anchored head (``keypose_head`` is read only with keyposes)."""
        return self.action_space == "keypose" and self.keypose_head == "anchored"

    def __post_init__(self) -> None:
        if self.chunk_size < 1 or self.action_width < 1 or self.state_width < 1:
            raise ValueError(
                f"chunk_size, action_width and state_width must be >= 1; got {self.chunk_size}, "
                f"{self.action_width} and {self.state_width}"
            )
        if self.use_retrieval:
            if min(self.alpha, self.beta, self.gamma) < 0 or self.alpha + self.beta + self.gamma <= 0:
                raise ValueError(
                    f"retrieval weights must be >= 0 and not all 0; got alpha={self.alpha}, beta={self.beta}, "
                    f"gamma={self.gamma}"
                )
            if self.top_k < 1:
                raise ValueError(f"top_k must be >= 1 when use_retrieval is set; got {self.top_k}")
        if self.action_space not in ("joint", "tool", "keypose"):
            raise ValueError(f"action_space must be 'joint', 'tool' or 'keypose'; got {self.action_space!r}")
        if self.keypose_head not in ("direct", "anchored"):
            raise ValueError(f"keypose_head must be 'direct' or 'anchored'; got {self.keypose_head!r}")
        if self.action_space == "keypose" and self.inputs != "shared":
            raise ValueError("action_space 'keypose' reads the shared inputs (inputs='shared')")
        if self.retrieval_keys not in ("frozen", "shared"):
            raise ValueError(f"retrieval_keys must be 'frozen' or 'shared'; got {self.retrieval_keys!r}")
        if self.index_type not in ("flat", "hnsw", "ivfpq", "auto"):
            raise ValueError(f"index_type must be 'flat', 'hnsw', 'ivfpq' or 'auto'; got {self.index_type!r}")
        if self.item_encoding not in ("per_window", "lagged"):
            raise ValueError(f"item_encoding must be 'per_window' or 'lagged'; got {self.item_encoding!r}")
        if self.items_per_episode < 0:
            raise ValueError(f"items_per_episode must be >= 0; got {self.items_per_episode}")
        if self.clock not in ("wall", "body"):
            raise ValueError(f"clock must be 'wall' or 'body'; got {self.clock!r}")
        if self.inputs not in ("vla", "shared"):
            raise ValueError(f"inputs must be 'vla' or 'shared'; got {self.inputs!r}")
        if self.decoder not in ("mlp", "flow"):
            raise ValueError(f"decoder must be 'mlp' or 'flow'; got {self.decoder!r}")
        if not 0.0 < self.train_fraction <= 1.0:
            raise ValueError(f"train_fraction must lie in (0, 1]; got {self.train_fraction}")
        if self.batch_size < 1 or self.epochs < 0 or self.lr <= 0:
            raise ValueError(
                f"batch_size >= 1, epochs >= 0 and lr > 0 required; got {self.batch_size}, {self.epochs}, {self.lr}"
            )

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> RAVLAConfig:
        """A saved config; a field it predates takes the value that reproduces how it was trained (``SAVED_BEFORE``)."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"RAVLAConfig: unknown field(s) {unknown}")
        return cls(**{**SAVED_BEFORE, **d})

    def flat_params(self, prefix: str = "policy") -> dict[str, str]:
        """Flattened config for MLflow params (``policy.chunk_size`` ...)."""
        return {f"{prefix}.{k}": str(v) for k, v in asdict(self).items()}
