"""RCVPose's training loss: L1 on the segmentation and on the radius.

    L = L1(sigmoid(s), mask)  over all pixels
      + w_r * sum_p valid(p) |r(p) - r*(p)| / sum_p valid(p)   (object pixels)

The radius term averages over the object pixels only (the paper), so crops
with little object do not dilute it; w_r (default 1) weighs the two terms.
L1 on a sigmoid has vanishing gradients once the output saturates; with a
small object in the crop (1-5% of pixels) and Adam at 1e-3 the network
collapsed here to "background everywhere" (constant outputs, dead ReLUs), so
binary cross-entropy is offered for the segmentation term (seg_loss="bce").
"""
from __future__ import annotations

import torch


# Both seg terms are means over pixels of a sum over the K object channels (N,K,H,W): each object's
# mask weighs against the radius term as in a network of its own (a mean over channels makes it
# 1/K as strong, and the objects that colour does not give away learn their masks last).


def seg_l1(logit: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """sum_k mean |sigmoid(logit_k) - mask_k| over pixels; logit, mask (N,K,H,W)."""
    return (torch.sigmoid(logit) - mask).abs().mean() * logit.shape[1]


def seg_bce(logit: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """sum_k mean binary cross-entropy of sigmoid(logit_k) vs mask_k over pixels (does not saturate
    like L1 on a sigmoid); logit, mask (N,K,H,W)."""
    return torch.nn.functional.binary_cross_entropy_with_logits(logit, mask) * logit.shape[1]


def radius_l1(radius: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Mean |radius - target| over valid pixels and channels; radius, target (N,k,H,W), valid (N,1,H,W)
    (every channel valid on the object), or (N,k,H,W) (a multi-object network: each pixel counts in
    the channels of the object it shows)."""
    n = valid.sum() * (radius.shape[1] if valid.shape[1] == 1 else 1)
    return ((radius - target).abs() * valid).sum() / n.clamp(min=1.0)


def rcvpose_loss(logit: torch.Tensor, radius: torch.Tensor, mask: torch.Tensor, target: torch.Tensor,
                 valid: torch.Tensor, radius_weight: float = 1.0, seg_loss: str = "l1"
                 ) -> tuple[torch.Tensor, dict[str, float]]:
    """Total loss and its parts (floats) for logging; seg_loss 'l1' (the paper) or 'bce'."""
    if seg_loss not in ("l1", "bce"):
        raise ValueError(f"seg_loss must be l1 or bce, got {seg_loss!r}")
    ls = seg_l1(logit, mask) if seg_loss == "l1" else seg_bce(logit, mask)
    lr = radius_l1(radius, target, valid)
    total = ls + radius_weight * lr
    return total, {"loss": float(total.detach()), "seg": float(ls.detach()), "radius": float(lr.detach())}
