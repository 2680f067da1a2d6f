"""Data-parallel training under torchrun (DistributedDataParallel), one process per GPU or per CPU share.

`rcvpose-export train` runs unchanged under ``torchrun --nproc-per-node N``:
torchrun's environment (WORLD_SIZE, RANK, LOCAL_RANK, MASTER_ADDR/PORT)
is detected and the process group initialised (nccl with each rank on GPU
LOCAL_RANK where CUDA is there, gloo on CPU). Without that environment, or
with WORLD_SIZE 1, nothing here is used and training is one plain process.

What makes N processes train like one process with the same global batch:
  * crops: --batch is the global batch; each step's slice of the epoch's
    order is split between the ranks (share), and every crop draws its
    augmentation from its own generator keyed by (seed, epoch, position in
    the epoch), so the global batch holds the same crops for any N;
  * batch statistics: BatchNorm becomes synchronised BatchNorm (statistics
    over the global batch): torch.nn.SyncBatchNorm on CUDA, SyncBatchNorm2d
    below elsewhere (torch's refuses CPU tensors);
  * the loss: global_batch_loss weighs each rank's part so that DDP's
    gradient average is the gradient of the global batch's loss (the radius
    term averages over the object pixels of the whole global batch, not
    per rank).
Rank 0 validates, decides the --minutes plan and writes every file; it
broadcasts the epoch's record (broadcast_json) to the others, which wait.
"""
from __future__ import annotations

import json
import os
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import torch
import torch.distributed as dist
from torch import nn


@dataclass(frozen=True)
class World:
    rank: int = 0
    size: int = 1
    local_rank: int = 0

    @property
    def lead(self) -> bool:
        """Whether this process prints and writes files (rank 0)."""
        return self.rank == 0


def env_world() -> World | None:
    """The world torchrun describes in the environment, or None outside torchrun."""
    if "WORLD_SIZE" not in os.environ:
        return None
    rank = int(os.environ.get("RANK", "0"))
    return World(rank, int(os.environ["WORLD_SIZE"]), int(os.environ.get("LOCAL_RANK", str(rank))))


def world() -> World:
    """This process's place in the initialised process group (World() when there is none)."""
    if not (dist.is_available() and dist.is_initialized()):
        return World()
    rank, size = dist.get_rank(), dist.get_world_size()
    env = env_world()
    return World(rank, size, env.local_rank if env else rank)


@contextmanager
def from_env():
    """Initialise the process group from torchrun's environment (if any, and WORLD_SIZE > 1) for the block."""
    env = env_world()
    if env is None or env.size <= 1 or dist.is_initialized():
        yield world()
        return
    if torch.cuda.is_available():
        if env.local_rank >= torch.cuda.device_count():
            raise RuntimeError(f"LOCAL_RANK {env.local_rank} but only {torch.cuda.device_count()} GPUs: "
                               "start at most one process per GPU")
        torch.cuda.set_device(env.local_rank)
        dist.init_process_group("nccl", device_id=torch.device("cuda", env.local_rank))
    else:
        dist.init_process_group("gloo")
    try:
        yield world()
    finally:
        dist.destroy_process_group()


def device_of(w: World) -> torch.device:
    """This rank's device: its own GPU (LOCAL_RANK) where CUDA is there, else the CPU."""
    if torch.cuda.is_available():
        return torch.device("cuda", w.local_rank) if w.size > 1 else torch.device("cuda")
    return torch.device("cpu")


def share(n: int, size: int, rank: int) -> tuple[int, int]:
    """[lo, hi) of rank's part of n items split between size ranks (sizes differ by at most 1)."""
    return n * rank // size, n * (rank + 1) // size


def barrier(w: World) -> None:
    if w.size > 1:
        dist.barrier()


def broadcast_json(obj, w: World, device: torch.device):
    """Rank 0's obj (JSON-able) on every rank; no pickle."""
    if w.size <= 1:
        return obj
    data = np.frombuffer(json.dumps(obj).encode(), np.uint8) if w.lead else np.zeros(0, np.uint8)
    n = torch.tensor([len(data)], dtype=torch.int64, device=device)
    dist.broadcast(n, 0)
    buf = torch.from_numpy(data.copy()).to(device) if w.lead else torch.empty(int(n), dtype=torch.uint8,
                                                                               device=device)
    dist.broadcast(buf, 0)
    return json.loads(bytes(buf.cpu().numpy()).decode())


class _AllReduceSum(torch.autograd.Function):
    """Sum over the ranks; the gradient of every rank's input is the sum of the ranks' output gradients
    (each rank's loss depends on the sum)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        y = x.clone()
        dist.all_reduce(y)
        return y

    @staticmethod
    def backward(ctx, g: torch.Tensor) -> torch.Tensor:
        g = g.clone()
        dist.all_reduce(g)
        return g


class SyncBatchNorm2d(nn.BatchNorm2d):
    """BatchNorm2d with training statistics over the whole global batch (all ranks), on any device.

    torch.nn.SyncBatchNorm only takes GPU tensors; this one all-reduces the
    per-channel sums with a differentiable all-reduce (two passes: mean, then
    the centred squares), so its backward carries the gradient through the
    statistics of every rank as torch's does. Same parameters and
    buffers (state_dict) as BatchNorm2d; outside training, or in one
    process, it is BatchNorm2d.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (self.training and dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1):
            return super().forward(x)
        c = x.shape[1]
        xf = x.float()
        count = torch.tensor([x.numel() // c], dtype=torch.float32, device=x.device)
        s = _AllReduceSum.apply(torch.cat([xf.sum((0, 2, 3)), count]))
        n = s[c]
        mean = s[:c] / n
        centred = xf - mean.view(1, c, 1, 1)
        var = _AllReduceSum.apply((centred * centred).sum((0, 2, 3))) / n  # biased, as BatchNorm normalises
        if self.track_running_stats:
            with torch.no_grad():
                self.num_batches_tracked.add_(1)
                f = self.momentum if self.momentum is not None else 1.0 / float(self.num_batches_tracked)
                self.running_mean.mul_(1 - f).add_(mean.detach(), alpha=f)
                self.running_var.mul_(1 - f).add_(var.detach() * (n / (n - 1).clamp(min=1)), alpha=f)
        y = centred * torch.rsqrt(var + self.eps).view(1, c, 1, 1)
        if self.affine:
            y = y * self.weight.view(1, c, 1, 1) + self.bias.view(1, c, 1, 1)
        return y.to(x.dtype)


def sync_batchnorm(net: nn.Module, device: torch.device) -> nn.Module:
    """net with every BatchNorm2d synchronised over the process group (torch's on CUDA, SyncBatchNorm2d else)."""
    if device.type == "cuda":
        return nn.SyncBatchNorm.convert_sync_batchnorm(net)
    return _convert(net)


def _convert(m: nn.Module) -> nn.Module:
    if type(m) is nn.BatchNorm2d:
        new = SyncBatchNorm2d(m.num_features, m.eps, m.momentum, m.affine, m.track_running_stats)
        new.load_state_dict(m.state_dict())
        new.train(m.training)
        return new
    for name, child in m.named_children():
        setattr(m, name, _convert(child))
    return m


class _Logits(nn.Module):
    """forward = net.forward_logits, so that DDP (which hooks forward) sees the training call."""

    def __init__(self, net: nn.Module):
        super().__init__()
        self.net = net

    def forward(self, x: torch.Tensor):
        return self.net.forward_logits(x)


def data_parallel(net: nn.Module, device: torch.device) -> nn.Module:
    """DistributedDataParallel around net.forward_logits (net's parameters are shared, not copied)."""
    from torch.nn.parallel import DistributedDataParallel

    ids = [device.index] if device.type == "cuda" else None
    return DistributedDataParallel(_Logits(net), device_ids=ids, output_device=device if ids else None)


def global_batch_loss(logit: torch.Tensor, radius: torch.Tensor, mask: torch.Tensor, target: torch.Tensor,
                      valid: torch.Tensor, radius_weight: float, seg_loss: str, n_local: int, n_global: int
                      ) -> tuple[torch.Tensor, dict[str, float]]:
    """This rank's loss, such that DDP's average of the ranks' gradients is the gradient of rcvpose_loss on
    the global batch (n_global crops, n_local of them here), and the global batch's loss parts (floats).

    seg: a mean over pixels, each rank's weighed by its share of the crops;
    radius: the sum of |error| over valid pixels divided by the valid pixels
    of the global batch (one all-reduce of three numbers per step).
    """
    from export.losses import seg_bce, seg_l1

    if seg_loss not in ("l1", "bce"):
        raise ValueError(f"seg_loss must be l1 or bce, got {seg_loss!r}")
    size = dist.get_world_size()
    ls = seg_l1(logit, mask) if seg_loss == "l1" else seg_bce(logit, mask)
    err = ((radius - target).abs() * valid).sum()
    stats = torch.stack([ls.detach() * n_local, err.detach(), valid.sum() * radius.shape[1]]).double()
    dist.all_reduce(stats)
    n = stats[2].clamp(min=1.0)
    loss = size * (ls * (n_local / n_global) + radius_weight * err / n.to(err.dtype))
    seg, rad = float(stats[0]) / n_global, float(stats[1] / n)
    return loss, {"loss": seg + radius_weight * rad, "seg": seg, "radius": rad}
