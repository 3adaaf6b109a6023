"""Anchored keyposes: a keypose policy picks *which* place the tool rests at next; the scene says *where* it is.

A demonstration's rests lie at a handful of places that every body's inputs already locate, as displacements
from the tool in units of its reach (``models/ravla/scene_inputs.py``, ``models/ravla/keypose.py``): above or at
the instructed object, above or at the plate, where the last rest was, or where the tool is now. A direct head
must learn the map from those inputs to a displacement for every layout; with few demonstrations it learns the
layouts it saw. The anchored head predicts, for each of the ``KEYPOSES`` rests, a softmax over the anchors
(in the plane: the tool itself, the object, the plate, the last rest; in height: the tool's, the table's, the
last rest's) and adds the decoder's regressed output as a residual (the hover height, the push's far side). An
anchor the camera did not find (its found flag is 0) gets no weight.

The anchors are inputs of the window, never ground truth: the object and plate from the colour keypoints cast
through the recorded calibration, the last rest from the robot's own joint log, the table at the base frame's
``z = 0`` (where the generator and the scene encoder put it).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from models.ravla.keypose import KEYPOSES

ANCHORS_XY = ("tool", "object", "plate", "last rest")
ANCHORS_Z = ("tool", "table", "last rest")
MASKED_LOGIT = -1e4  # the logit of an anchor the camera did not find (a weight of exp(-1e4): none)


def keypose_anchors(batch: dict[str, Tensor]) -> tuple[Tensor, Tensor, Tensor]:
    """(xy (B, 4, 2), found (B, 4) bool, z (B, 3)): the anchors as displacements from the tool [reach], from a
    batch's ``scene`` (object and plate offsets from the tool and their found flags, ``scene_inputs``), ``ee``
    (the tool position over reach: its height above the table) and ``phase`` (the last rest's offset)."""
    scene, ee, phase = batch["scene"], batch["ee"], batch["phase"]
    zero = scene.new_zeros(scene.shape[0], 2)
    xy = torch.stack([zero, scene[:, 6:8], scene[:, 8:10], phase[:, 0:2]], 1)
    yes = torch.ones(scene.shape[0], dtype=torch.bool, device=scene.device)
    found = torch.stack([yes, scene[:, 2] > 0.5, scene[:, 5] > 0.5, yes], 1)
    z = torch.stack([zero[:, 0], -ee[:, 2], phase[:, 2]], 1)
    return xy, found, z


class AnchoredKeyposes(nn.Module):
    """z -> (B, C, 7): each keypose's anchored displacement, in the packed layout (``keypose.pack``: row i,
    columns 0-2), zero elsewhere; what the decoder's residual is added to."""

    def __init__(self, d_in: int, chunk_size: int):
        super().__init__()
        self.chunk_size = chunk_size
        self.logits = nn.Linear(d_in, KEYPOSES * (len(ANCHORS_XY) + len(ANCHORS_Z)))

    def weights(self, z: Tensor, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """(each keypose's weights over ANCHORS_XY (B, K, 4), over ANCHORS_Z (B, K, 3))."""
        return self.weights_given(z, keypose_anchors(batch)[1])

    def weights_given(self, z: Tensor, found: Tensor) -> tuple[Tensor, Tensor]:
        """``weights`` from the anchors' found flags (B, 4) already computed."""
        logits = self.logits(z).view(z.shape[0], KEYPOSES, -1)
        n = len(ANCHORS_XY)
        lxy = logits[..., :n].masked_fill(~found[:, None, :], MASKED_LOGIT)
        return torch.softmax(lxy, -1), torch.softmax(logits[..., n:], -1)

    def forward(self, z: Tensor, batch: dict[str, Tensor]) -> Tensor:
        xy, found, height = keypose_anchors(batch)
        w_xy, w_z = self.weights_given(z, found)
        p_xy = torch.einsum("bkj,bjd->bkd", w_xy, xy)
        p_z = torch.einsum("bkj,bj->bk", w_z, height)
        rows = torch.cat([p_xy, p_z[..., None], p_xy.new_zeros(*p_xy.shape[:2], 4)], -1)  # (B, K, 7)
        return F.pad(rows, (0, 0, 0, self.chunk_size - KEYPOSES))


__all__ = ["ANCHORS_XY", "ANCHORS_Z", "MASKED_LOGIT", "AnchoredKeyposes", "keypose_anchors"]
