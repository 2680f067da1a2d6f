"""Train RCVPose networks on the cached renders: progress, checkpoints, resume, seed.

A work folder holds everything of one object (see export.workdir). Each
network lives in ``WORK/nets/NAME/``:
    last.pt       checkpoint after the last finished epoch (model, optimiser,
                  scheduler, epoch, history); loaded with weights_only=True
    model.pt      the final weights (state_dict only)
    log.jsonl     one line per epoch (losses, validation, seconds)
    summary.json  what the bundle writer needs (config, keypoints, figures)
Interrupt and rerun the same command: it resumes from last.pt. Randomness
is a function of (seed, epoch): each crop draws from its own generator keyed
by (seed, epoch, position in the epoch), so a resumed run repeats the same
crops, and so does a run under torchrun, whose ranks split each step's
global batch (export.distributed; rank 0 writes the files).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from edge.bundle import INPUT_CHANNELS, radius_slice
from export.dataset import Cache, CropSampler, check_input, frame_input, object_sides, per_object
from export.targets import radius_targets


@dataclass
class TrainConfig:
    epochs: int = 20
    batch: int = 0  # 0: auto, crop_pixels / crop^2 crops per step
    crop: int = 0  # 0: auto, from the object's size in the cached frames (see auto_crop)
    crop_pixels: int = 8 * 128 * 128  # pixels per step when batch is auto
    # the auto crop's largest side: a crop of part of a large object still teaches its pixels'
    # mask and radii, at 2.8x the crops per step of a 160 px one (0: no cap)
    max_crop: int = 96
    lr: float = 1e-4  # the paper's Adam learning rate
    lr_decay_epochs: list = field(default_factory=list)  # step decay x gamma at these epochs
    gamma: float = 0.1
    radius_weight: float = 1.0
    seg_loss: str = "bce"  # the paper uses "l1"; it collapsed here (see export.losses)
    object_fraction: float = 0.8
    crops_per_frame: int = 1  # crops per cached frame per epoch
    val_fraction: float = 0.05
    seed: int = 0
    # torch threads; 0: the CPU's cores over the processes (2 threads: 338 vs 538 ms per step of
    # 14 rgbn crops of 96 px on a 2-core EPYC; oversubscribed, as beside a render, far slower)
    threads: int = 0
    augment: bool = True
    init_from: str = ""  # weights to start from (a last.pt or model.pt of the same architecture), not a resume
    # bf16 autocast + channels_last: 1.84x faster per step than fp32 on this CPU class (AMX-BF16)
    precision: str = "auto"  # "fp32" | "bf16" | "auto" (bf16 where the CPU or GPU has native bf16)
    channels_last: bool = True
    minutes: float = 0.0  # > 0: a time budget; the first epoch's time sizes the number of epochs

    def decay_epochs(self) -> list[int]:
        if self.lr_decay_epochs:
            return [int(e) for e in self.lr_decay_epochs]
        return [max(1, int(self.epochs * 0.7)), max(2, int(self.epochs * 0.9))]


def epochs_for_budget(minutes: float, epoch_s: float, done: int = 1) -> int:
    """Total epochs that fit a budget of `minutes` when an epoch takes epoch_s seconds (>= done, the
    epochs already run)."""
    return max(done, int(minutes * 60.0 / max(epoch_s, 1e-3)))


def use_bf16(precision: str, device) -> bool:
    """bf16 autocast for precision 'bf16', or 'auto' on hardware with native bf16 (AVX512-BF16 / AMX, or a
    CUDA GPU that supports it); fp32 elsewhere, where emulated bf16 is slower than fp32."""
    import torch

    if precision not in ("auto", "fp32", "bf16"):
        raise ValueError(f"precision must be auto, fp32 or bf16, got {precision!r}")
    if precision != "auto":
        return precision == "bf16"
    if device.type == "cuda":
        return bool(torch.cuda.is_bf16_supported())
    cpu = getattr(torch, "cpu", None)
    return bool(getattr(cpu, "_is_avx512_bf16_supported", lambda: False)()
                or getattr(cpu, "_is_amx_tile_supported", lambda: False)())


def format_minutes(seconds: float) -> str:
    return f"{int(seconds // 60)}:{int(seconds % 60):02d}"


def auto_crop(mask: np.ndarray, quantile: float = 0.95, margin: float = 1.4, multiple: int = 32,
              max_frames: int = 500) -> int:
    """Crop side (px, a multiple of 32) that holds the object with margin in most frames.

    side = ceil(q95(max(bbox w, bbox h)) * margin / 32) * 32 over frames showing the object.
    Crops much larger than the object are mostly background: with the same
    pixels per step, 64 px crops (batch 32) of the duck (27-46 px at 320x240)
    reached a held-out radius L1 of 0.147 dm in 8 min where 128 px crops
    (batch 8) needed 34 min for 0.153.
    mask: (N,h,w) visible masks.
    """
    sides = object_sides(mask, max_frames)
    if not len(sides):
        raise ValueError("no frame of the cache shows the object")
    side = float(np.quantile(sides, quantile)) * margin
    return int(max(multiple, math.ceil(side / multiple) * multiple))


def resolve_sizes(cfg: TrainConfig, mask: np.ndarray) -> TrainConfig:
    """cfg with crop and batch filled in where they are 0 (auto)."""
    from dataclasses import replace

    crop = cfg.crop or auto_crop(mask)
    if not cfg.crop and cfg.max_crop:
        crop = min(crop, cfg.max_crop)
    batch = cfg.batch or max(2, int(round(cfg.crop_pixels / crop ** 2)))
    return replace(cfg, crop=crop, batch=batch)


def split(n: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Train / held-out frame indices (fixed by the seed)."""
    idx = np.random.default_rng([seed, 12345]).permutation(n)
    nv = min(n - 1, max(1, int(round(n * val_fraction)))) if n > 1 else 0
    return np.sort(idx[nv:]), np.sort(idx[:nv])


def split_frames(cache: Cache, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """split over the cache's single-instance frames (the held-out figures are of one object a frame,
    as before heaps); its heap frames all train."""
    one = cache.single()
    single = np.flatnonzero(one)
    train, val = split(len(single), val_fraction, seed)
    return np.sort(np.concatenate([single[train], np.flatnonzero(~one)])), single[val]


def pick_device():
    import torch

    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def pad_input(x: np.ndarray, pad_to: int = 32) -> np.ndarray:
    """(C,h,w) network input -> (C,H,W), zero-padded bottom/right to multiples of pad_to."""
    c, h, w = x.shape
    H, W = math.ceil(h / pad_to) * pad_to, math.ceil(w / pad_to) * pad_to
    out = np.zeros((c, H, W), np.float32)
    out[:, :h, :w] = x
    return out


def cached_frame_tensor(cache: Cache, i: int, channels: str = "rgb", pad_to: int = 32,
                        size: tuple[int, int] | None = None) -> np.ndarray:
    """Whole cached frame i as the network sees it on the edge: (C,H,W), C = 3 (rgb), 6 or 7 (rgbn,
    rgbns: the frame's depth channels after the colour), zero-padded bottom/right to multiples of pad_to,
    or to size = (H, W) (cut where the frame is larger, as an export at that size sees it).
    The one builder of network inputs from cached frames (validation, ONNX parity, INT8 calibration
    and gate)."""
    x = frame_input(cache, i, channels)
    if size is None:
        return pad_input(x, pad_to)
    H, W = size
    out = np.zeros((x.shape[0], H, W), np.float32)
    x = x[:, :H, :W]
    out[:, :x.shape[1], :x.shape[2]] = x
    return out


def evaluate_frames(forward, cache: Cache, indices: np.ndarray, keypoints: np.ndarray, radius_scale: float = 0.1,
                    seg_threshold: float = 0.5, channels: str = "rgb") -> dict[str, float]:
    """Whole-frame figures on held-out frames for a forward(image (1,C,H,W) np) -> (seg prob, radius) np,
    the input built by cached_frame_tensor (channels rgb, rgbn or rgbns).

    seg_l1, radius_l1 (mean over object pixels with depth, radius units),
    mask_iou (predicted seg > threshold vs visible mask, summed over frames).
    """
    kps = per_object(keypoints)
    k = kps.shape[1]
    seg_err, rad_err, rad_n, inter, union = 0.0, 0.0, 0, 0, 0
    for i in indices:
        h, w = cache.mask.shape[1:]
        o = cache.object_of(i)  # a multi-object network: the frame's object's channels
        seg, rad = forward(cached_frame_tensor(cache, i, channels)[None])
        seg, rad = seg[0, o, :h, :w], rad[0, radius_slice(o, k), :h, :w]
        m = cache.mask[i].astype(bool)
        tr, v = radius_targets(cache.depth_m(i), cache.K[i], m, cache.R[i], cache.t[i], kps[o], radius_scale)
        seg_err += float(np.abs(seg - m).mean())
        rad_err += float(np.abs(rad - tr)[:, v].sum())
        rad_n += int(v.sum()) * k
        p = seg > seg_threshold
        inter += int((p & m).sum())
        union += int((p | m).sum())
    n = max(len(indices), 1)
    return {"seg_l1": seg_err / n, "radius_l1": rad_err / max(rad_n, 1), "mask_iou": inter / max(union, 1)}


def torch_forward(net, device):
    import torch

    def f(x: np.ndarray):
        with torch.no_grad():
            s, r = net(torch.from_numpy(x).to(device))
        return s.cpu().numpy(), r.cpu().numpy()
    return f


def crop_batch(sampler: CropSampler, indices: np.ndarray, key: list[int], first: int) -> tuple[np.ndarray, ...]:
    """sampler's crops of frames `indices`, the j-th drawn from the generator (key..., first + j): a crop
    depends on its place in the epoch only, not on which process draws it or what it drew before."""
    items = [sampler.item(int(i), np.random.default_rng([*key, first + j])) for j, i in enumerate(indices)]
    return tuple(np.stack(x) for x in zip(*items))


def init_head(net, sampler: CropSampler, indices: np.ndarray, rng: np.random.Generator, crops: int = 64,
              pretrained: bool = False) -> None:
    """Start the output layer at the data's prior: seg bias = logit(object fraction), radius bias = mean radius.

    Adam moves a bias by at most ~lr per step: starting the radius at 0 instead
    of ~1.3 dm costs the first ~1000 steps just to shift the output level.
    pretrained: keep the seg bias and shift the radius biases by (mean target -
    mean prediction), for weights trained on other keypoints.
    """
    import torch

    img, mask, rad, valid = sampler.batch(rng.choice(indices, size=min(crops, len(indices))), rng)
    v = np.broadcast_to(valid, rad.shape)  # per radius channel: the pixels of its object
    n = v.sum(axis=(0, 2, 3))
    if n.sum() == 0:
        return
    n_safe = np.maximum(n, 1)
    frac = np.clip(mask.mean(axis=(0, 2, 3)), 1e-3, 0.5)  # per seg channel (object)
    target = np.where(n > 0, (rad * v).sum(axis=(0, 2, 3)) / n_safe, (rad * v).sum() / n.sum())
    s = mask.shape[1]
    with torch.no_grad():
        b = net.conv8.bias
        if pretrained:
            was = net.training
            net.eval()
            _, pred = net.forward_logits(torch.from_numpy(img).to(b.device))
            net.train(was)
            shift = np.where(n > 0, target - (pred.cpu().numpy() * v).sum(axis=(0, 2, 3)) / n_safe, 0.0)
            b[s:] += torch.from_numpy(shift.astype(np.float32)).to(b)
        else:
            b[:s] = torch.from_numpy(np.log(frac / (1 - frac)).astype(np.float32)).to(b)
            b[s:] = torch.from_numpy(target.astype(np.float32)).to(b)


def train_network(cache: Cache, keypoints: np.ndarray, keypoint_ids: list[int], net_config, cfg: TrainConfig,
                  out_dir: str | Path, radius_scale: float = 0.1, progress: bool = True) -> dict:
    """Train one network (resuming from out_dir/last.pt); returns its summary dict.

    In an initialised process group (torchrun, see export.distributed) every
    rank calls this: cfg.batch is the global batch, split between the ranks;
    only rank 0 prints and writes files.
    """
    import torch
    from tqdm import tqdm

    from export import distributed
    from export.losses import rcvpose_loss
    from export.network import NetworkConfig, RCVPoseNet

    w = distributed.world()
    progress = progress and w.lead
    out = Path(out_dir)
    if w.lead:
        out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.threads or max(1, (os.cpu_count() or 1) // w.size))
    device = distributed.device_of(w) if w.size > 1 else pick_device()
    kps = np.asarray(keypoints, np.float64)[..., list(keypoint_ids), :]  # (k,3), or (objects,k,3)
    check_input(net_config.input)
    torch.manual_seed(cfg.seed)
    net = RCVPoseNet(net_config)
    if w.size > 1:  # batch statistics over the global batch, as in one process
        net = distributed.sync_batchnorm(net, device)
    net = net.to(device)
    fmt = torch.channels_last if cfg.channels_last else torch.contiguous_format
    net = net.to(memory_format=fmt)
    bf16 = use_bf16(cfg.precision, device)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.MultiStepLR(opt, cfg.decay_epochs(), cfg.gamma)
    history: list[dict] = []
    start = 0
    planned = False  # budgeted runs: whether the number of epochs is fixed yet
    head = False  # init_from: whether its output layer was loaded too (load_weights)
    ck = out / "last.pt"
    if ck.exists():
        state = torch.load(ck, map_location=device, weights_only=True)
        saved = NetworkConfig.from_dict(state.get("net_config") or {})
        if saved.input != net_config.input:
            raise ValueError(f"{ck} was trained on {saved.input} input, this run asks for {net_config.input} "
                             f"(--input); remove it or use another work dir")
        if saved != net_config or state.get("keypoint_ids") != list(keypoint_ids):
            raise ValueError(f"{ck} was trained with another network config; remove it or use another work dir")
        net.load_state_dict(state["model"])
        opt.load_state_dict(state["optim"])
        sched.load_state_dict(state["sched"])
        # the schedule follows the current command (e.g. decay earlier when time runs short)
        from collections import Counter

        sched.milestones = Counter(cfg.decay_epochs())
        if "keypoints" in state and not np.allclose(np.asarray(state["keypoints"]), kps):
            raise ValueError(f"{ck} was trained for other keypoints; remove it or use another work dir")
        start, history = int(state["epoch"]), json.loads(state["history"])
        if cfg.minutes > 0 and state.get("planned_epochs"):  # a budgeted run keeps the plan it made
            cfg = _planned(cfg, int(state["planned_epochs"]))
            sched.milestones = Counter(cfg.decay_epochs())
            planned = True
        if progress:
            print(f"resuming {out.name} after epoch {start}/{cfg.epochs}")

    elif cfg.init_from:
        head = load_weights(net, cfg.init_from, net_config, device)
        if progress:
            print(f"{out.name}: starting from the weights of {cfg.init_from}"
                  f"{'' if head else ' (backbone; a new output layer for these outputs)'}")
    train_idx, val_idx = split_frames(cache, cfg.val_fraction, cfg.seed)
    sized = np.intersect1d(train_idx, np.flatnonzero(cache.single()))  # one object a frame: its size
    cfg = resolve_sizes(cfg, cache.mask[sized[:: max(1, len(sized) // 500)]])
    if progress and start == 0:
        print(f"{out.name}: crops {cfg.crop} px, batch {cfg.batch}, {'bf16 autocast' if bf16 else 'fp32'}"
              f"{', channels_last' if cfg.channels_last else ''}"
              f"{f', budget {cfg.minutes:g} min' if cfg.minutes > 0 else ''}")
    if cfg.batch < w.size:
        raise ValueError(f"batch {cfg.batch} is the global batch: at least one crop per process ({w.size})")
    sampler = CropSampler(cache, kps, cfg.crop, radius_scale, cfg.object_fraction, cfg.augment,
                          channels=net_config.input)
    if start == 0:
        init_head(net, sampler, train_idx, np.random.default_rng([cfg.seed, 999]),
                  pretrained=bool(cfg.init_from) and head)
    model = distributed.data_parallel(net, device) if w.size > 1 else net.forward_logits
    lo, hi = distributed.share(cfg.batch, w.size, w.rank)  # this rank's part of every step's crops
    steps = max(1, len(train_idx) * cfg.crops_per_frame // cfg.batch)
    t_run = time.time()
    sizing = cfg.minutes > 0 and not planned  # this run makes the plan (a resumed one keeps its own)
    epoch = start
    while epoch < cfg.epochs or (cfg.minutes > 0 and not planned):
        rng = np.random.default_rng([cfg.seed, epoch])
        torch.manual_seed(cfg.seed * 1000 + epoch)
        order = rng.permutation(np.repeat(train_idx, cfg.crops_per_frame))
        net.train()
        t0, sums = time.time(), {"loss": 0.0, "seg": 0.0, "radius": 0.0}
        bar = tqdm(range(steps), desc=f"{out.name} epoch {epoch + 1}/{cfg.epochs}", unit="step",
                   disable=not progress, mininterval=2.0)
        for s in bar:
            first = s * cfg.batch + lo
            img, mask, rad, valid = (torch.from_numpy(a).to(device) for a in
                                     crop_batch(sampler, order[first:s * cfg.batch + hi], [cfg.seed, epoch], first))
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
                logit, pred = model(img.contiguous(memory_format=fmt))
            # the loss in fp32: bf16 has 8 bits of mantissa, too few for the mm-level radius error
            if w.size > 1:
                loss, parts = distributed.global_batch_loss(logit.float(), pred.float(), mask, rad, valid,
                                                            cfg.radius_weight, cfg.seg_loss, hi - lo, cfg.batch)
            else:
                loss, parts = rcvpose_loss(logit.float(), pred.float(), mask, rad, valid, cfg.radius_weight,
                                           cfg.seg_loss)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            for k in sums:
                sums[k] += parts[k]
            if s % 10 == 0:
                bar.set_postfix(loss=f"{sums['loss'] / (s + 1):.4f}", radius=f"{sums['radius'] / (s + 1):.4f}")
        sched.step()
        net.eval()
        train_s = time.time() - t0
        # validation on rank 0 (the others wait for its record in broadcast_json)
        val = evaluate_frames(torch_forward(net, device), cache, val_idx, kps, radius_scale,
                              channels=net_config.input) \
            if len(val_idx) and w.lead else {}
        rec = {"epoch": epoch + 1, "seconds": round(train_s, 1), "steps": steps,
               "lr": float(opt.param_groups[0]["lr"]), **{k: v / steps for k, v in sums.items()},
               **{f"val_{k}": v for k, v in val.items()}}
        plan = None
        if sizing and (not planned or epoch + 1 < cfg.decay_epochs()[0]):
            # the epochs so far (with validation) size the budget, again after every epoch until the lr
            # first falls: a first epoch slowed by other work on the machine must not cut the run short
            done = epoch + 1 - start
            plan = start + epochs_for_budget(cfg.minutes, (time.time() - t_run) / done, done)
        rec, plan = distributed.broadcast_json([rec, plan], w, device)  # rank 0's record and plan on every rank
        history.append(rec)
        if plan is not None:
            cfg = _planned(cfg, plan)
            planned = True
            from collections import Counter

            sched.milestones = Counter(cfg.decay_epochs())
        if not w.lead:
            epoch += 1
            continue
        with open(out / "log.jsonl", "a") as f:
            f.write(json.dumps(rec) + "\n")
        if progress:
            left = (time.time() - t_run) / (epoch + 1 - start) * (cfg.epochs - epoch - 1)
            print(json.dumps(rec), f"ETA {format_minutes(left)} ({epoch + 1}/{cfg.epochs})", flush=True)
        torch.save({"model": net.state_dict(), "optim": opt.state_dict(), "sched": sched.state_dict(),
                    "epoch": epoch + 1, "history": json.dumps(history), "net_config": net_config.to_dict(),
                    "keypoint_ids": list(keypoint_ids), "keypoints": kps.tolist(),
                    "planned_epochs": cfg.epochs}, out / "last.pt.tmp")
        (out / "last.pt.tmp").replace(ck)  # atomic: an interruption never leaves a torn checkpoint
        epoch += 1

    last = history[-1] if history else {}
    summary = {"name": out.name, "keypoints": list(keypoint_ids), "net_config": net_config.to_dict(),
               "train_config": asdict(cfg), "device": str(device), "frames": len(train_idx),
               "held_out_frames": len(val_idx), "held_out": [int(i) for i in val_idx], "epochs": len(history),
               "minutes_per_epoch": round(float(np.mean([h["seconds"] for h in history])) / 60, 2) if history else None,
               "final": {k: last.get(k) for k in ("loss", "seg", "radius", "val_seg_l1", "val_radius_l1",
                                                   "val_mask_iou")}}
    if w.size > 1:
        summary["processes"] = w.size
    if w.lead:
        torch.save(net.state_dict(), out / "model.pt")
        (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    distributed.barrier(w)  # every rank returns once the files are there
    return summary


def _planned(cfg: TrainConfig, epochs: int) -> TrainConfig:
    from dataclasses import replace

    return replace(cfg, epochs=epochs)


HEAD = "conv8."  # the output layer: one channel per object's seg and per keypoint radius


def load_weights(net, path: str | Path, net_config, device) -> bool:
    """Start net from the weights of a checkpoint (last.pt) or state_dict (model.pt) of the same architecture,
    or of the same backbone with other outputs (e.g. a network of several objects): then all but the
    output layer. Returns whether the output layer was loaded too.

    Only the weights: optimiser, schedule and epoch start afresh, and the
    output biases are re-initialised to this run's targets (init_head), so a
    network trained for other keypoints (or other objects) is a starting point.
    """
    from dataclasses import replace

    import torch

    from export.network import NetworkConfig

    state = torch.load(path, map_location=device, weights_only=True)
    if "model" in state:
        saved = state.get("net_config")
        if saved is not None:
            other = NetworkConfig.from_dict(saved)
            if replace(other, num_seg=net_config.num_seg, num_radius=net_config.num_radius) != net_config:
                raise ValueError(f"{path} is a {saved} network, not {net_config.to_dict()}")
        state = state["model"]
    own = net.state_dict()
    same_head = all(state[k].shape == own[k].shape for k in own if k.startswith(HEAD) and k in state)
    if not same_head:
        state = {k: v for k, v in state.items() if not k.startswith(HEAD)}
        state.update({k: v for k, v in own.items() if k.startswith(HEAD)})
    net.load_state_dict(state)
    return same_head


def load_network(net_dir: str | Path):
    """The trained network of WORK/nets/NAME (eval mode, CPU) and its summary."""
    import torch

    from export.network import NetworkConfig, RCVPoseNet

    d = Path(net_dir)
    summary = json.loads((d / "summary.json").read_text())
    net = RCVPoseNet(NetworkConfig.from_dict(summary["net_config"]))
    net.load_state_dict(torch.load(d / "model.pt", map_location="cpu", weights_only=True))
    return net.eval(), summary


def network_plan(layout: str) -> list[tuple[str, list[int]]]:
    """(name, keypoint ids) of the networks of a layout: per_keypoint (the paper) or shared."""
    if layout == "per_keypoint":
        return [(f"kp{i}", [i]) for i in range(3)]
    if layout == "shared":
        return [("shared", [0, 1, 2])]
    raise ValueError(f"layout must be per_keypoint or shared, got {layout!r}")


# What `new-object` trains by default: the recipe of the first, hand-trained demo bundle (shared
# backbone, Adam at 1e-3, crops sized to the object), measured in docs/training.md; the shipped demo
# bundle is new-object's own output. `train` keeps the paper's.
# rgbn input: measured on the duck with the same 30-minute command, held-out radius L1 0.068 dm and
# ADD 37.5% / 4.2% (unoccluded / occluded) against 0.112 dm and 0% / 0% for rgb (docs/training.md).
NEW_OBJECT_DEFAULTS = {"layout": "shared", "lr": 1e-3, "minutes": 30.0, "input": "rgbns"}


def add_train_args(p: argparse.ArgumentParser, new_object: bool = False) -> None:
    """The training flags; new_object: new-object's defaults, and --minutes is the whole command's budget."""
    g = p.add_mutually_exclusive_group()
    g.add_argument("--per-keypoint", dest="layout", action="store_const", const="per_keypoint",
                   help="one network per keypoint (the paper)")
    g.add_argument("--shared", dest="layout", action="store_const", const="shared",
                   help="one shared backbone with a radius head per keypoint (3x cheaper)")
    d = TrainConfig(lr=NEW_OBJECT_DEFAULTS["lr"]) if new_object else TrainConfig()
    p.set_defaults(layout=NEW_OBJECT_DEFAULTS["layout"] if new_object else "per_keypoint")
    p.add_argument("--minutes", type=float, default=NEW_OBJECT_DEFAULTS["minutes"] if new_object else d.minutes,
                   help="wall-clock budget of the whole command (render, train, export), minutes"
                   if new_object else "training time budget per network; the first epoch sizes the epochs "
                   "(0: use --epochs)")
    p.add_argument("--precision", choices=("auto", "fp32", "bf16"), default=d.precision,
                   help="bf16 autocast where the hardware has native bf16 (auto), or force one")
    p.add_argument("--no-channels-last", dest="channels_last", action="store_false")
    p.add_argument("--epochs", type=int, default=0 if new_object else d.epochs,
                   help="epochs (new-object: 0 = as many as --minutes allows)" if new_object else None)
    p.add_argument("--batch", type=int, default=d.batch, help="crops per step (0: auto, same pixels per step)")
    p.add_argument("--crop", type=int, default=d.crop,
                   help="training crop size, px at the network scale (0: auto, from the object's size)")
    p.add_argument("--lr", type=float, default=d.lr)
    p.add_argument("--lr-decay", type=int, nargs="*", default=[], help="epochs of x0.1 decay (default 70%%, 90%%)")
    p.add_argument("--crops-per-frame", type=int, default=d.crops_per_frame)
    p.add_argument("--seg-loss", choices=("l1", "bce"), default=d.seg_loss)
    p.add_argument("--val-fraction", type=float, default=d.val_fraction, help="frames held out for validation")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--threads", type=int, default=d.threads, help="torch threads (0: the CPU cores over the processes)")
    p.add_argument("--init-from", default="", help="start from these weights (last.pt / model.pt of the same "
                   "architecture; fresh optimiser and schedule)")
    p.add_argument("--depth", type=int, default=18, help="ResNet depth: 18 34 50 101 152")
    p.add_argument("--width", type=float, default=0.5, help="channel multiplier (1.0 = the paper)")
    p.add_argument("--input", choices=tuple(INPUT_CHANNELS), default=NEW_OBJECT_DEFAULTS["input"] if new_object else "rgb",
                   help="network input: rgb; rgbn = rgb + camera-frame surface normals from depth; rgbns = "
                        "those + each pixel's metric scale from depth (the bundle records it; the edge "
                        "computes them)")


def config_from_args(a) -> tuple[TrainConfig, dict]:
    cfg = TrainConfig(epochs=a.epochs or TrainConfig.epochs, batch=a.batch, crop=a.crop, lr=a.lr, lr_decay_epochs=list(a.lr_decay),
                      crops_per_frame=a.crops_per_frame, seed=a.seed, threads=a.threads, seg_loss=a.seg_loss,
                      init_from=a.init_from, val_fraction=a.val_fraction, minutes=a.minutes,
                      precision=a.precision, channels_last=a.channels_last)
    return cfg, {"depth": a.depth, "width": a.width, "input": a.input}


def train_all(work: str | Path, layout: str, cfg: TrainConfig, depth: int = 18, width: float = 0.5,
              progress: bool = True, input: str = "rgb") -> list[dict]:
    """Train every network of the layout on WORK's frames (export.workdir.work_cache); returns their
    summaries. A work folder of several objects trains one shared network with a seg channel and 3
    radius channels per object.

    input: "rgb", "rgbn" or "rgbns" (NetworkConfig.input, recorded in the summaries and the bundle).
    """
    from export.network import NetworkConfig
    from export.workdir import read_objects, work_cache

    work = Path(work)
    objs = read_objects(work)
    if len(objs) > 1 and layout != "shared":
        raise ValueError(f"{work}: several objects train one shared network, not {layout}")
    keypoints = objs[0]["keypoints"] if len(objs) == 1 else np.stack([o["keypoints"] for o in objs])
    cache = work_cache(work)
    out = []
    for name, ids in network_plan(layout):
        nc = NetworkConfig(depth=depth, width=width, num_radius=len(ids) * len(objs), num_seg=len(objs),
                           input=input)
        out.append(train_network(cache, keypoints, ids, nc, cfg, work / "nets" / name,
                                 objs[0]["radius_scale"], progress))
    return out


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="rcvpose-export train", description=__doc__.splitlines()[0])
    p.add_argument("--work", required=True, help="the object's work folder (object.json, cache/)")
    add_train_args(p)
    a = p.parse_args(argv)
    cfg, net = config_from_args(a)
    from export import distributed

    with distributed.from_env() as w:  # under torchrun: one process group for all the networks
        for s in train_all(a.work, a.layout, cfg, **net):
            if w.lead:
                print(json.dumps({k: s[k] for k in ("name", "epochs", "minutes_per_epoch", "final")}))
    return 0
