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

GATE_FLOOR = 1e-6  # keeps the fusion's denominator positive when every gate closes
STATE_KEYS = (
    "image",
    "instruction",
    "e_vec",
    "e_prompt",
    "state",
    "state_mask",
    "ee",
)  # StateEncoder.forward's inputs, in order
SHARED_KEYS = ("scene", "motion_in")  # with ``RAVLAConfig.inputs == "shared"``, after STATE_KEYS


def state_keys(cfg: RAVLAConfig) -> tuple[str, ...]:
    if cfg.inputs != "shared":
        return STATE_KEYS
    return STATE_KEYS + SHARED_KEYS + (("phase",) if cfg.action_space == "keypose" else ())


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


def compatibility_gate(gate: nn.Linear, s_t: Tensor, s_i: Tensor, b: Tensor, b_i: Tensor) -> Tensor:
    """g_i = sigmoid(W_g [s_t; s_i; b; b_i] + c_g): s_t (B, ds), s_i (B, k, ds), b (B, d), b_i (B, k, d) -> (B, k)."""
    k = s_i.shape[1]
    x = torch.cat([s_t[:, None].expand(-1, k, -1), s_i, b[:, None].expand(-1, k, -1), b_i], -1)
    return torch.sigmoid(gate(x)).squeeze(-1)


def fuse(g: Tensor, S: Tensor, h: Tensor) -> tuple[Tensor, Tensor]:
    """r_t = sum_i g_i exp(S_i) h_i / sum_j g_j exp(S_j): g, S (B, k), h (B, k, d) -> (r_t (B, d), weights (B, k)).

    Computed as a softmax of log g_i + S_i (the same weights, without overflow for large S)."""
    w = torch.softmax(torch.log(g.clamp_min(GATE_FLOOR)) + S, -1)
    return (w[..., None] * h).sum(1), w


class StateEncoder(nn.Module):
    """s = [F_v(v); F_l(l); F_e(e); F_q(q)] (each ``d_model`` wide); also returns b = F_e(e).

    With ``inputs == "shared"`` s is F_q over what means the same on every body (tool pose and last
    motion, object and plate positions), two ``d_model`` blocks wide; b is still computed, for the
    decoder's FiLM and the gate, but is not part of s."""

    def __init__(self, cfg: RAVLAConfig):
        super().__init__()
        d = cfg.d_model
        self.shared = cfg.inputs == "shared"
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

    def forward(
        self,
        v: Tensor,
        lang: Tensor,
        e_vec: Tensor,
        e_prompt: Tensor,
        state: Tensor,
        state_mask: Tensor,
        ee: Tensor,
        *shared: Tensor,
    ):
        b = self.embodiment(torch.cat([e_vec, e_prompt], -1))
        if self.shared:
            return self.proprio(torch.cat([ee, *shared], -1)), b
        q = self.proprio(torch.cat([state * state_mask, state_mask.to(state.dtype), ee], -1))
        return torch.cat([self.visual(v), self.language(lang), b, q], -1), b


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
        self.item_encoder = _mlp(ds + C * EE_DELTA_DIM + 3 * C * W + item_tool, d, cfg.d_item, cfg.dropout)
        self.gate = nn.Linear(2 * ds + 2 * d, 1)  # W_g, c_g
        self.generator = _mlp(ds + cfg.d_item, d, d, cfg.dropout)
        flat = C * out_width(cfg)
        if cfg.decoder == "mlp":
            self.decoder = ChunkDecoder(cfg, d)
        else:  # velocity field v(x_tau, tau | z, b) of a conditional flow from noise to the chunk
            self.decoder = ChunkDecoder(cfg, d + flat + 1)
        # Speed only: the query windows and their retrieved items go through the state encoder in one
        # pass (B + B k rows), which halves its per-op overhead. False: one pass each, the same values
        # (to float rounding in the weights' gradients); benchmarks/policy_training.py checks the two agree.
        self.one_pass_items = True

    # -- pieces ---------------------------------------------------------------------------
    def encode_state(self, batch: dict[str, Tensor], prefix: str = "") -> tuple[Tensor, Tensor]:
        return self.state_encoder(*(batch[prefix + n] for n in state_keys(self.cfg)))

    def encode_with_items(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor, tuple[Tensor, Tensor]]:
        """(s_t, b) of the query windows and (s_i, b_i) (B k rows) of their items, in one state-encoder pass."""
        B, k = batch["item_score"].shape
        keys = state_keys(self.cfg)
        x = [torch.cat([batch[n], batch["item_" + n].reshape(B * k, *batch[n].shape[1:])]) for n in keys]
        s, b = self.state_encoder(*x)
        return s[:B], b[:B], (s[B:], b[B:])

    def retrieve(
        self, batch: dict[str, Tensor], s_t: Tensor, b: Tensor, items: tuple[Tensor, Tensor] | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """(r_t (B, d_item), gate g (B, k), fusion weights (B, k)) from the retrieved items; ``items``: their
        (s_i, b_i) as ``encode_with_items`` returns them (None: encoded here)."""
        B, k = batch["item_score"].shape
        C, W = self.cfg.chunk_size, self.cfg.action_width
        flat = {n[5:]: t.reshape(B * k, *t.shape[2:]) for n, t in batch.items() if n.startswith("item_")}
        if items is None:
            s_i, b_i = self.state_encoder(*(flat[n] for n in state_keys(self.cfg)))
        else:
            s_i, b_i = items
        acts = flat["actions"] * flat["action_mask"]
        h = self.item_encoder(
            torch.cat(
                [
                    s_i,
                    flat["motion"].reshape(B * k, -1),
                    acts.reshape(B * k, C * W),
                    flat["action_mask"].reshape(B * k, C * W).to(acts.dtype),
                    flat["dq"].reshape(B * k, C * W),
                    *([flat["tool"].reshape(B * k, C * TOOL_DIM)] if self.cfg.tool_like else []),
                ],
                -1,
            )
        ).view(B, k, -1)  # (B, k, d_item)
        s_i, b_i = s_i.view(B, k, -1), b_i.view(B, k, -1)
        if self.cfg.use_gate:
            g = compatibility_gate(self.gate, s_t, s_i, b, b_i)  # (B, k)
        else:
            g = torch.ones(B, k, dtype=s_t.dtype, device=s_t.device)
        r_t, w = fuse(g, batch["item_score"], h)
        return r_t, g, w

    def condition(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        if self.cfg.use_retrieval:
            if self.one_pass_items:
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

    def base(self, batch: dict[str, Tensor]) -> Tensor:
        """What the decoder's output is added to: the current joint state for joint-position robots
        (B, 1, W); nothing in tool space, whose chunk is already relative to the current tool pose."""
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
        base = self.base(batch)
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
        base = self.base(batch)
        target = goal - base  # what the decoder must produce: the change from the current state
        c = self.condition(batch)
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
            y = batch["item_label"]
            known = torch.isfinite(y)
            if known.any():
                ret = F.binary_cross_entropy(c["gate"][known].clamp(1e-6, 1 - 1e-6), y[known])
        total = cfg.w_mse * mse + cfg.w_ret * ret + cfg.w_emb * emb
        return {"loss": total, "mse": mse, "ret": ret, "emb": emb}
