"""3D Diffuser Actor's training loss (action-space diffusion)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F


@dataclass
class DDALossWeights:
    position: float = 30.0  # L1 on the position noise
    rotation: float = 10.0  # L1 on the rotation noise
    openness: float = 1.0  # BCE on the gripper openness logits


def dda_loss(pred_pos: torch.Tensor, target_pos: torch.Tensor, pred_rot: torch.Tensor, target_rot: torch.Tensor,
             open_logits: torch.Tensor, open_target: torch.Tensor, w: DDALossWeights = DDALossWeights()) -> dict[str, torch.Tensor]:
    """``30 L1(eps_pos) + 10 L1(eps_rot) + BCE(open)``; returns the total and its parts."""
    pos = F.l1_loss(pred_pos, target_pos)
    rot = F.l1_loss(pred_rot, target_rot)
    opn = F.binary_cross_entropy_with_logits(open_logits, open_target)
    return {"loss": w.position * pos + w.rotation * rot + w.openness * opn, "pos": pos, "rot": rot, "open": opn}
