"""The embodiment-aware retrieval-augmented VLA as a torch module (seed 000 §3, seed 003's unified action tensor).

Per window (batch ``B``, retrieved items ``k``, chunk ``C``, unified action width ``W``):

* state ``s_t = [F_v(v_t); F_l(l); F_e(e); F_q(q_t)]``: frozen image and sentence features
  projected, a learned embodiment encoder over the descriptor vector and its prompt embedding,
  and the proprioceptive state (joints padded to the unified width with a mask, tool pose);
* items: each retrieved memory item is encoded with the same ``s`` encoder plus its canonical
  end-effector motion, its own action chunk, and its tool motion expressed on the query's body
  (``dq``: the displacement mapped through the query robot's damped Jacobian pseudo-inverse, a
  first-order retargeting computed with Drake) into ``h_i``;
* gate ``g_i = sigmoid(W_g [s_t; s_i; b; b_i] + c_g)`` with ``b = F_e(e)``;
* fusion ``r_t = sum_i g_i exp(S_i) h_i / sum_j g_j exp(S_j)`` (``S_i`` the retrieval score);
* generator ``z_t = G([s_t; r_t])``; decoder ``D_phi(z_t, e)`` to the chunk in the unified tensor,
  FiLM-conditioned on ``b`` (the action adaptation decoder), or a flow-matching decoder. For a
  joint-position robot the decoder predicts the change from the current joint state (``residual``),
  which is how such an action relates to the state on every body.

The module predicts normalized actions and never clips them: what it produced is what is scored
and validated; clipping to the executable range belongs to the deployment path.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from models.ravla.configuration_ravla import (
    EE_DELTA_DIM,
    EE_DIM,
    IMAGE_DIM,
    MOTION_DIM,
    PHASE_DIM,
    SCENE_DIM,
    TEXT_DIM,
    TOOL_DIM,
    RAVLAConfig,
)
from models.ravla.keypose_head import AnchoredKeyposes

GATE_FLOOR = 1e-6  # keeps the fusion's denominator positive when every gate closes
STATE_KEYS = ("image", "instruction", "e_vec", "e_prompt", "state", "state_mask", "ee")  # inputs = "vla"
SHARED_KEYS = ("e_vec", "e_prompt", "ee", "scene", "motion_in")  # inputs = "shared" (+ "phase" for keyposes)


def state_keys(cfg: RAVLAConfig) -> tuple[str, ...]:
    """The batch keys the state encoder reads (of a window, or with ``item_`` of its retrieved items)."""
    if cfg.inputs != "shared":
        return STATE_KEYS
    return SHARED_KEYS + (("phase",) if cfg.action_space == "keypose" else ())


def out_width(cfg: RAVLAConfig) -> int:
    """Width of one decoded tick: the unified action tensor, or a tool-space tick."""
    return TOOL_DIM if cfg.tool_like else cfg.action_width


def _mlp(d_in: int, d_hidden: int, d_out: int, dropout: float) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(d_in, d_hidden), nn.LayerNorm(d_hidden), nn.GELU(), nn.Dropout(dropout), nn.Linear(d_hidden, d_out)
    )


def masked_mean(x: Tensor, mask: Tensor) -> Tensor:
    m = mask.to(x.dtype)
    return (x * m).sum() / m.sum().clamp_min(1.0)


def compatibility_gate(gate: nn.Linear, s_t: Tensor, s_i: Tensor, b: Tensor, b_i: Tensor, split: bool = True) -> Tensor:
    """g_i = sigmoid(W_g [s_t; s_i; b; b_i] + c_g): s_t (B, ds), s_i (B, k, ds), b (B, d), b_i (B, k, d) -> (B, k).

    ``split`` (speed only): W_g's four column blocks applied to each part, the query's once per window rather
    than once per item (the same sum, without the (B, k, 2 ds + 2 d) concatenation)."""
    if not split:
        k = s_i.shape[1]
        x = torch.cat([s_t[:, None].expand(-1, k, -1), s_i, b[:, None].expand(-1, k, -1), b_i], -1)
        return torch.sigmoid(gate(x)).squeeze(-1)
    ds, d = s_t.shape[-1], b.shape[-1]
    w_t, w_i, w_b, w_bi = gate.weight[0].split([ds, ds, d, d])
    query = s_t @ w_t + b @ w_b + gate.bias  # (B,)
    return torch.sigmoid(query[:, None] + s_i @ w_i + b_i @ w_bi)


def fuse(g: Tensor, S: Tensor, h: Tensor) -> tuple[Tensor, Tensor]:
    """r_t = sum_i g_i exp(S_i) h_i / sum_j g_j exp(S_j): g, S (B, k), h (B, k, d) -> (r_t (B, d), weights (B, k)).

    Computed as a softmax of log g_i + S_i (the same weights, without overflow for large S). The weighted sum stays a
    product and a sum: as one batched product (the same sum in another order) it moved the full method's target APE
    at the full budget by up to 0.04 on a seed (docs/policy.md, *The training step, ..., and rounding*)."""
    w = torch.softmax(torch.log(g.clamp_min(GATE_FLOOR)) + S, -1)
    return (w[..., None] * h).sum(1), w


def gate_bce(g: Tensor, y: Tensor) -> Tensor:
    """The gate's binary cross-entropy against the labels ``y`` (B, k) that are known (finite), averaged over
    them; 0 (no gradient) when none is."""
    known = torch.isfinite(y)
    if not known.any():
        return g.new_zeros(())
    return F.binary_cross_entropy(g[known].clamp(1e-6, 1 - 1e-6), y[known])


def per_distinct_row(f: nn.Module, x: Tensor) -> Tensor:
    """``f(x)`` for a row-wise ``f``, computed once per distinct row of ``x`` (2-d). A batch's embodiment
    inputs repeat one row per robot, for every window and every retrieved item: a handful of distinct rows.
    ``x`` is data: its gradient is not computed (``f``'s parameters get theirs)."""
    if x.requires_grad:
        raise ValueError("per_distinct_row: x must not require a gradient (it is the batch's data)")
    # Rows are told apart by one random projection each (a 1-d unique is a sort; ``torch.unique(dim=0)``
    # compares row by row), and the grouping is checked: rows a projection confused go the plain way.
    probe = torch.randn(x.shape[-1], 1, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    keys, inverse = torch.unique((x.double() @ probe.to(x.device))[:, 0], return_inverse=True)
    first = torch.full((len(keys),), len(x), dtype=torch.long, device=x.device)
    first = first.scatter_reduce(0, inverse, torch.arange(len(x), device=x.device), "amin")
    rows = x[first]
    if not torch.equal(rows[inverse], x):
        return f(x)
    return f(rows)[inverse]


def encode_item(encoder: nn.Sequential, s_i: Tensor, recorded: Tensor, split: bool = True) -> Tensor:
    """``encoder(cat([s_i, recorded], -1))``; ``split`` (speed only): its first layer applied as two column
    blocks of its weight, so the recorded block gets no input gradient, which the concatenation computes."""
    if not split:
        return encoder(torch.cat([s_i, recorded], -1))
    first = encoder[0]
    w_s, w_r = first.weight.split([s_i.shape[-1], recorded.shape[-1]], 1)
    return encoder[1:](F.linear(s_i, w_s) + F.linear(recorded, w_r, first.bias))


class StateEncoder(nn.Module):
    """s = [F_v(v); F_l(l); F_e(e); F_q(q)] (each ``d_model`` wide); also returns b = F_e(e).

    With ``inputs == "shared"`` s is F_q over what means the same on every body (tool pose and last
    motion, object and plate positions), two ``d_model`` blocks wide; b is still computed, for the
    decoder's FiLM and the gate, but is not part of s."""

    def __init__(self, cfg: RAVLAConfig):
        super().__init__()
        d = cfg.d_model
        self.shared = cfg.inputs == "shared"
        self.distinct_rows = True  # speed only: the embodiment encoder runs once per distinct input row
        self.keys = state_keys(cfg)
        self.embodiment = _mlp(cfg.descriptor_dim + TEXT_DIM, d, d, 0.0)  # descriptor vector + embodiment prompt
        if self.shared:
            phase = PHASE_DIM if cfg.action_space == "keypose" else 0  # the last rest (models/ravla/keypose.py)
            self.proprio = _mlp(EE_DIM + SCENE_DIM + MOTION_DIM + phase, 2 * d, 2 * d, 0.0)
            self.out_dim = 2 * d
        else:
            self.visual = nn.Sequential(nn.Linear(IMAGE_DIM, d), nn.LayerNorm(d), nn.GELU())
            self.language = nn.Sequential(nn.Linear(TEXT_DIM, d), nn.LayerNorm(d), nn.GELU())
            self.proprio = _mlp(2 * cfg.state_width + EE_DIM, d, d, 0.0)
            self.out_dim = 4 * d

    def forward(self, x: dict[str, Tensor], embodiment: bool = True) -> tuple[Tensor, Tensor | None]:
        """(s, b) from the inputs ``state_keys`` names (other keys of ``x`` are not read). ``embodiment=False``
        (shared inputs only, where s does not contain b): b is not computed and None is returned for it."""
        if not (embodiment or self.shared):
            raise ValueError("StateEncoder: with inputs='vla' the embodiment block is part of s")
        b = None
        if embodiment:
            e = torch.cat([x["e_vec"], x["e_prompt"]], -1)
            b = per_distinct_row(self.embodiment, e) if self.distinct_rows else self.embodiment(e)
        if self.shared:
            extra = [x["phase"]] if "phase" in self.keys else []
            return self.proprio(torch.cat([x["ee"], x["scene"], x["motion_in"], *extra], -1)), b
        state, mask = x["state"], x["state_mask"]
        q = self.proprio(torch.cat([state * mask, mask.to(state.dtype), x["ee"]], -1))
        return torch.cat([self.visual(x["image"]), self.language(x["instruction"]), b, q], -1), b


class ChunkDecoder(nn.Module):
    """z -> (C, W) chunk; with ``film`` the hidden layers are modulated by the embodiment embedding b."""

    def __init__(self, cfg: RAVLAConfig, d_in: int):
        super().__init__()
        d = cfg.d_model
        self.cfg = cfg
        self.inp = nn.Linear(d_in, d)
        self.hidden = nn.Linear(d, d)
        self.out = nn.Linear(d, cfg.chunk_size * out_width(cfg))
        self.film = nn.Linear(d, 4 * d) if cfg.embodiment_decoder else None
        self.drop = nn.Dropout(cfg.dropout)

    def forward(self, x: Tensor, b: Tensor) -> Tensor:
        h = F.gelu(self.inp(x))
        if self.film is not None:
            g1, b1, g2, b2 = self.film(b).chunk(4, -1)
            h = h * (1 + g1) + b1
        h = F.gelu(self.hidden(self.drop(h)))
        if self.film is not None:
            h = h * (1 + g2) + b2
        return self.out(h).view(-1, self.cfg.chunk_size, out_width(self.cfg))


class RAVLAPolicy(nn.Module):
    def __init__(self, cfg: RAVLAConfig):
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.state_encoder = StateEncoder(cfg)
        ds = self.state_encoder.out_dim
        C, W = cfg.chunk_size, cfg.action_width
        item_tool = C * TOOL_DIM if cfg.tool_like else 0  # the item's tool motion (or keyposes), as it is
        self.lagged = cfg.use_retrieval and cfg.item_encoding == "lagged"
        if self.lagged:  # h_i = W [s_i; tool motion], applied after the fusion (``retrieve_lagged``)
            self.item_encoder = nn.Linear(ds + C * EE_DELTA_DIM + item_tool, cfg.d_item)
        else:
            self.item_encoder = _mlp(ds + C * EE_DELTA_DIM + 3 * C * W + item_tool, d, cfg.d_item, cfg.dropout)
        self.gate = nn.Linear(2 * ds + 2 * d, 1)  # W_g, c_g
        self.generator = _mlp(ds + cfg.d_item, d, d, cfg.dropout)
        flat = C * out_width(cfg)
        if cfg.decoder == "mlp":
            self.decoder = ChunkDecoder(cfg, d)
        else:  # velocity field v(x_tau, tau | z, b) of a conditional flow from noise to the chunk
            self.decoder = ChunkDecoder(cfg, d + flat + 1)
        # keypose_head == "anchored": the rests' anchored displacements, which the decoder's output is added to
        self.anchors = AnchoredKeyposes(d, C) if cfg.anchored else None
        # Speed only (``fast = False``: the plain formulas, the same values to float rounding;
        # benchmarks/policy_training.py and the tests check the two agree): the query windows and their
        # retrieved items go through the state encoder in one pass (B + B k rows), which halves its per-op
        # overhead; the embodiment encoder runs once per distinct robot; the gate and the item encoder's
        # first layer apply their weights' column blocks part by part (``compatibility_gate``, ``encode_item``).
        self.fast = True

    @property
    def fast(self) -> bool:
        return self._fast

    @fast.setter
    def fast(self, on: bool) -> None:
        self._fast = self.state_encoder.distinct_rows = bool(on)

    @property
    def reads_embodiment(self) -> bool:
        """Whether anything reads b = F_e(e): the state s (inputs "vla"), the FiLM decoder or the gate."""
        cfg = self.cfg
        return cfg.inputs != "shared" or cfg.embodiment_decoder or (cfg.use_retrieval and cfg.use_gate)

    @property
    def computes_embodiment(self) -> bool:
        """Whether the state encoder computes b: where something reads it, and always with the plain formulas."""
        return self.reads_embodiment or not self.fast

    # -- pieces ---------------------------------------------------------------------------
    def encode_state(self, batch: dict[str, Tensor], prefix: str = "") -> tuple[Tensor, Tensor | None]:
        """(s, b) of the windows (``prefix="item_"``: of their items); b is None unless ``computes_embodiment``."""
        x = {n: batch[prefix + n] for n in self.state_encoder.keys}
        return self.state_encoder(x, embodiment=self.computes_embodiment)

    def encode_with_items(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor | None, tuple[Tensor, Tensor | None]]:
        """(s_t, b) of the query windows and (s_i, b_i) (B k rows) of their items, in one state-encoder pass."""
        B, k = batch["item_score"].shape
        x = {
            n: torch.cat([batch[n], batch["item_" + n].reshape(B * k, *batch[n].shape[1:])])
            for n in self.state_encoder.keys
        }
        s, b = self.state_encoder(x, embodiment=self.computes_embodiment)
        if b is None:
            return s[:B], None, (s[B:], None)
        return s[:B], b[:B], (s[B:], b[B:])

    def retrieve(
        self,
        batch: dict[str, Tensor],
        s_t: Tensor,
        b: Tensor | None,
        items: tuple[Tensor, Tensor | None] | None = None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """(r_t (B, d_item), gate g (B, k), fusion weights (B, k)) from the retrieved items; ``items``: their
        (s_i, b_i) as ``encode_with_items`` returns them (None: encoded here)."""
        if self.lagged:
            return self.retrieve_lagged(batch, s_t, b)
        B, k = batch["item_score"].shape
        C, W = self.cfg.chunk_size, self.cfg.action_width
        flat = {n[5:]: t.reshape(B * k, *t.shape[2:]) for n, t in batch.items() if n.startswith("item_")}
        if items is None:
            s_i, b_i = self.state_encoder(flat)
        else:
            s_i, b_i = items
        acts = flat["actions"] * flat["action_mask"]
        recorded = torch.cat(  # what the item recorded: data, no gradient to compute
            [
                flat["motion"].reshape(B * k, -1),
                acts.reshape(B * k, C * W),
                flat["action_mask"].reshape(B * k, C * W).to(acts.dtype),
                flat["dq"].reshape(B * k, C * W),
                *([flat["tool"].reshape(B * k, C * TOOL_DIM)] if self.cfg.tool_like else []),
            ],
            -1,
        )
        h = encode_item(self.item_encoder, s_i, recorded, self.fast).view(B, k, -1)  # (B, k, d_item)
        g = self.gate_items(s_t, s_i.view(B, k, -1), b, None if b_i is None else b_i.view(B, k, -1))
        r_t, w = fuse(g, batch["item_score"], h)
        return r_t, g, w

    def retrieve_lagged(self, batch: dict[str, Tensor], s_t: Tensor, b: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``retrieve`` with ``item_encoding == "lagged"``: the items' (s_i, b_i) from the batch's ``item_s`` and
        ``item_b`` (the epoch's ``models.ravla.training.ItemCache``) or, without them, from the state encoder now,
        without a gradient either way; x_i = [s_i; the item's tool motion]; r_t = W sum_i w_i x_i."""
        B, k = batch["item_score"].shape
        if "item_s" in batch:
            s_i, b_i = batch["item_s"], batch["item_b"]
        else:
            with torch.no_grad():
                s_i, b_i = self.state_encoder(
                    {
                        n: batch["item_" + n].reshape(B * k, *batch["item_" + n].shape[2:])
                        for n in self.state_encoder.keys
                    }
                )
            s_i, b_i = s_i.view(B, k, -1), b_i.view(B, k, -1)
        recorded = [batch["item_motion"].reshape(B, k, -1)]
        if self.cfg.tool_like:
            recorded.append(batch["item_tool"].reshape(B, k, -1))
        g = self.gate_items(s_t, s_i, b, b_i)
        x_bar, w = fuse(g, batch["item_score"], torch.cat([s_i, *recorded], -1))
        return self.item_encoder(x_bar), g, w

    def gate_items(self, s_t: Tensor, s_i: Tensor, b: Tensor | None, b_i: Tensor | None) -> Tensor:
        """g (B, k): the compatibility gate of each item, or 1 for every item without a gate."""
        if self.cfg.use_gate:
            return compatibility_gate(self.gate, s_t, s_i, b, b_i, self.fast)
        return torch.ones(s_i.shape[:2], dtype=s_t.dtype, device=s_t.device)

    def condition(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        if self.cfg.use_retrieval:
            if self.fast and not self.lagged:
                s_t, b, items = self.encode_with_items(batch)
            else:
                (s_t, b), items = self.encode_state(batch), None
            r_t, g, w = self.retrieve(batch, s_t, b, items)
        else:  # no retrieval: the generator sees s_t alone (r_t = 0), at the same width
            s_t, b = self.encode_state(batch)
            r_t = s_t.new_zeros(s_t.shape[0], self.cfg.d_item)
            g = w = s_t.new_zeros(s_t.shape[0], 0)
        z = self.generator(torch.cat([s_t, r_t], -1))
        return {"z": z, "b": b, "gate": g, "weights": w}

    # -- decoding -------------------------------------------------------------------------
    def _velocity(self, x: Tensor, tau: Tensor, z: Tensor, b: Tensor) -> Tensor:
        B = x.shape[0]
        return self.decoder(torch.cat([z, x.reshape(B, -1), tau.reshape(B, 1)], -1), b)

    def base(self, batch: dict[str, Tensor], z: Tensor | None = None) -> Tensor:
        """What the decoder's output is added to: the current joint state for joint-position robots
        (B, 1, W); nothing in tool space, whose chunk is already relative to the current tool pose; with
        anchored keyposes the anchors' weighted displacements (B, C, 7), from the conditioning ``z``."""
        if self.anchors is not None:
            if z is None:
                raise ValueError("base: anchored keyposes need the conditioning z")
            return self.anchors(z, batch)
        if self.cfg.tool_like:
            return batch["tool"].new_zeros(1, 1, TOOL_DIM)
        return batch["residual"][:, None, :]

    def targets(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """(what is predicted, its validity mask) in the policy's action space."""
        if self.cfg.action_space == "tool":  # every time of the grid is a target (past the end: at rest)
            return batch["tool"], torch.ones_like(batch["tool"], dtype=torch.bool)
        if self.cfg.action_space == "keypose":  # the keyposes packed in the tool layout (keypose.pack)
            return batch["tool"], batch["tool_mask"]
        return batch["actions"], batch["action_mask"]

    def forward(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """The chunk as decoded (not clipped) in the policy's action space: normalized actions (B, C, W),
        or tool motion (B, C, 7) for ``models.ravla.tool_space.decode_tool_chunks``; with the gate and
        fusion weights."""
        c = self.condition(batch)
        base = self.base(batch, c["z"])
        if self.cfg.decoder == "mlp":
            actions = base + self.decoder(c["z"], c["b"])
        else:  # Euler integration of the flow from x_0 = 0 (the noise mean: deterministic decoding)
            B = c["z"].shape[0]
            x = c["z"].new_zeros(B, self.cfg.chunk_size, out_width(self.cfg))
            n = self.cfg.flow_steps
            for i in range(n):
                tau = x.new_full((B,), i / n)
                x = x + self._velocity(x, tau, c["z"], c["b"]) / n
            actions = base + x
        return {"actions": actions, "gate": c["gate"], "weights": c["weights"]}

    def loss(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """1.0 MSE (or flow matching) + 0.3 L_ret + 0.2 L_emb on one batch; each term is returned too."""
        cfg = self.cfg
        goal, mask = self.targets(batch)
        c = self.condition(batch)
        base = self.base(batch, c["z"])
        target = goal - base  # what the decoder must produce: the change from the current state (or the anchors)
        if cfg.decoder == "mlp":
            pred = self.decoder(c["z"], c["b"])
            mse = masked_mean((pred - target) ** 2, mask)
        else:
            x0 = torch.randn_like(target)
            tau = torch.rand(target.shape[0], device=target.device)
            t = tau[:, None, None]
            x_tau = (1 - t) * x0 + t * target
            v = self._velocity(x_tau, tau, c["z"], c["b"])
            mse = masked_mean((v - (target - x0)) ** 2, mask)
            pred = x_tau + (1 - t) * v  # the one-step estimate of the chunk, for the range term
        # L_emb: stay inside the embodiment's normalized range on its valid dims, and at 0 on padding
        # (in tool space only the gripper column is a normalized command).
        pred = pred + base
        if cfg.tool_like:
            emb = masked_mean(F.relu(pred[..., -1:].abs() - 1.0) ** 2, mask[..., -1:])
        else:
            over = F.relu(pred.abs() - 1.0) ** 2
            emb = masked_mean(over, mask) + masked_mean(pred**2, ~mask)
        ret = target.new_zeros(())
        if cfg.use_retrieval and cfg.use_gate and "item_label" in batch:
            ret = gate_bce(c["gate"], batch["item_label"])
        total = cfg.w_mse * mse + cfg.w_ret * ret + cfg.w_emb * emb
        return {"loss": total, "mse": mse, "ret": ret, "emb": emb}
