"""RCVPose's training loss: L1 on the segmentation and on the radius.

    L = L1(sigmoid(s), mask)  over all pixels
      + w_r * sum_p valid(p) |r(p) - r*(p)| / sum_p valid(p)   (object pixels)

The radius term averages over the object pixels only (the paper), so crops
with little object do not dilute it; w_r (default 1) weighs the two terms.
"""
from __future__ import annotations

import torch


def seg_l1(logit: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean |sigmoid(logit) - mask| over all pixels; logit, mask (N,1,H,W)."""
    return (torch.sigmoid(logit) - mask).abs().mean()


def radius_l1(radius: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Mean |radius - target| over valid pixels and channels; radius, target (N,k,H,W), valid (N,1,H,W)."""
    n = valid.sum() * radius.shape[1]
    return ((radius - target).abs() * valid).sum() / n.clamp(min=1.0)


def rcvpose_loss(logit: torch.Tensor, radius: torch.Tensor, mask: torch.Tensor, target: torch.Tensor,
                 valid: torch.Tensor, radius_weight: float = 1.0) -> tuple[torch.Tensor, dict[str, float]]:
    """Total loss and its parts (floats) for logging."""
    ls, lr = seg_l1(logit, mask), radius_l1(radius, target, valid)
    total = ls + radius_weight * lr
    return total, {"loss": float(total.detach()), "seg": float(ls.detach()), "radius": float(lr.detach())}
