"""`rcvpose-export train` under torchrun: 2 CPU processes (gloo) train like 1 process with the same global batch.

Tolerance: with synchronised BatchNorm, crops keyed by their place in the
epoch and the loss weighed to the global batch, 2 processes differ from 1
only by the order of float sums: measured 1.5e-6 (epoch 1) and 6.1e-6
(epoch 2) relative on the per-epoch training loss of the run below (10
Adam steps at lr 3e-3). The tests allow 1e-4. Without the BatchNorm sync the
same run differed by 2.0% and 3.1%, so a missing sync (or a wrong split
of the crops, or per-rank loss normalisation) fails them.
"""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="torch (the train extra) is not installed")

from export import distributed  # noqa: E402
from export.dataset import CropSampler, load_cache  # noqa: E402
from export.train import crop_batch  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
REL = 1e-4  # see the module docstring


def _env() -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("WORLD_SIZE", "RANK", "LOCAL_RANK", "LOCAL_WORLD_SIZE",
                                                            "MASTER_ADDR", "MASTER_PORT")}
    env.update(OMP_NUM_THREADS="1", DEPTHAI_PROTOCOL="usb", DEPTHAI_TELEMETRY="0", PYTHONPATH=str(ROOT))
    return env


def _run(args: list[str], nproc: int = 0) -> subprocess.CompletedProcess:
    launcher = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={nproc}"] \
        if nproc else [sys.executable]
    r = subprocess.run(launcher + args, cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=280)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return r


def _log(work: Path) -> list[dict]:
    return [json.loads(line) for line in (work / "nets" / "shared" / "log.jsonl").read_text().splitlines()]


def test_without_torchrun_nothing_is_distributed(monkeypatch):
    for k in ("WORLD_SIZE", "RANK", "LOCAL_RANK"):
        monkeypatch.delenv(k, raising=False)
    assert distributed.env_world() is None
    with distributed.from_env() as w:
        assert w == distributed.World() and w.lead and not torch.distributed.is_initialized()
    monkeypatch.setenv("WORLD_SIZE", "4")
    monkeypatch.setenv("RANK", "3")
    monkeypatch.setenv("LOCAL_RANK", "1")
    assert distributed.env_world() == distributed.World(3, 4, 1)


def test_the_ranks_shares_make_the_global_batch(work):
    for n in range(1, 13):
        for size in range(1, n + 1):
            parts = [distributed.share(n, size, r) for r in range(size)]
            assert [i for lo, hi in parts for i in range(lo, hi)] == list(range(n))
            assert max(hi - lo for lo, hi in parts) - min(hi - lo for lo, hi in parts) <= 1
    # a crop depends on its place in the epoch, not on who draws it: rank parts stack to the 1-process batch
    cache = load_cache(work / "cache")
    sampler = CropSampler(cache, np.array([[0.06, 0.0, 0.0]]), 32)
    order = np.random.default_rng(0).permutation(len(cache))
    whole = crop_batch(sampler, order[8:16], [0, 3], 8)
    parts = [crop_batch(sampler, order[8 + lo:8 + hi], [0, 3], 8 + lo)
             for lo, hi in (distributed.share(8, 3, r) for r in range(3))]
    for a, b in zip(whole, (np.concatenate(x) for x in zip(*parts))):
        np.testing.assert_array_equal(a, b)


WORKER = r'''
import copy
import gc
import torch, torch.distributed as dist
from torch.testing import assert_close
from export import distributed as D
from export.losses import rcvpose_loss
from export.network import NetworkConfig, RCVPoseNet

def check(w):
    cpu = torch.device("cpu")
    torch.manual_seed(0)  # the same tensors on both ranks

    # SyncBatchNorm2d on 2 ranks == BatchNorm2d on the whole batch: outputs, input and weight gradients, running stats
    ref = torch.nn.BatchNorm2d(4)
    with torch.no_grad():
        ref.weight.uniform_(0.5, 1.5), ref.bias.normal_()
    bn = D.sync_batchnorm(torch.nn.Sequential(copy.deepcopy(ref)), cpu)[0]
    assert type(bn) is D.SyncBatchNorm2d and bn.state_dict().keys() == ref.state_dict().keys()
    x, g = torch.randn(5, 4, 3, 3) * 3 + 1, torch.randn(5, 4, 3, 3)
    lo, hi = D.share(5, 2, w.rank)  # 3 and 2 samples
    xr = x.clone().requires_grad_()
    yr = ref(xr)
    (yr * g).sum().backward()
    xl = x[lo:hi].clone().requires_grad_()
    yl = bn(xl)
    (yl * g[lo:hi]).sum().backward()  # the ranks' losses sum to the whole batch's
    assert_close(yl, yr[lo:hi].detach(), rtol=1e-5, atol=1e-5)
    assert_close(xl.grad, xr.grad[lo:hi], rtol=1e-5, atol=1e-6)
    for p, q in ((bn.weight, ref.weight), (bn.bias, ref.bias)):
        grad = p.grad.clone()
        dist.all_reduce(grad)
        assert_close(grad, q.grad, rtol=1e-5, atol=1e-6)
    assert_close(bn.running_mean, ref.running_mean)
    assert_close(bn.running_var, ref.running_var)
    assert int(bn.num_batches_tracked) == 1

    # DDP + global_batch_loss: the averaged gradients are those of rcvpose_loss on the whole batch in one process
    torch.manual_seed(1)
    net = RCVPoseNet(NetworkConfig(18, 0.125, 2))
    one = copy.deepcopy(net)
    img = torch.randn(6, 3, 32, 32)
    mask = (torch.rand(6, 1, 32, 32) > 0.6).float()
    target = torch.rand(6, 2, 32, 32)
    valid = mask * (torch.rand(6, 1, 32, 32) > torch.linspace(0.1, 0.9, 6).view(6, 1, 1, 1)).float()  # unequal
    logit, pred = one.forward_logits(img)
    loss1, parts1 = rcvpose_loss(logit, pred, mask, target, valid, 1.5, "bce")
    loss1.backward()
    model = D.data_parallel(D.sync_batchnorm(net, cpu), cpu)
    lo, hi = D.share(6, 2, w.rank)
    logit, pred = model(img[lo:hi])
    loss, parts = D.global_batch_loss(logit, pred, mask[lo:hi], target[lo:hi], valid[lo:hi], 1.5, "bce", hi - lo, 6)
    loss.backward()
    for k in parts1:
        assert abs(parts[k] - parts1[k]) <= 1e-5 * abs(parts1[k]), (k, parts[k], parts1[k])
    for (name, p), q in zip(net.named_parameters(), one.parameters()):
        assert_close(p.grad, q.grad, rtol=1e-4, atol=1e-6, msg=name)

    # bf16 autocast under DDP: the parameters and their (averaged) gradients stay fp32
    model.zero_grad()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        logit, pred = model(img[lo:hi].contiguous(memory_format=torch.channels_last))
    loss, _ = D.global_batch_loss(logit.float(), pred.float(), mask[lo:hi], target[lo:hi], valid[lo:hi], 1.5, "bce",
                                  hi - lo, 6)
    loss.backward()
    assert all(p.dtype == p.grad.dtype == torch.float32 and torch.isfinite(p.grad).all() for p in net.parameters())

    # rank 0's record on every rank
    assert D.broadcast_json({"rank": w.rank, "x": [1, 2.5, None]}, w, cpu) == {"rank": 0, "x": [1, 2.5, None]}


# as export.train does: the DDP model and its tensors are gone before the group is destroyed
# (a Reducer outliving the gloo group can abort the process at exit)
dist.init_process_group("gloo")
w = D.world()
assert w.size == 2
check(w)
gc.collect()
dist.destroy_process_group()
print("worker ok", w.rank)
'''


@pytest.mark.slow
def test_sync_batchnorm_and_global_loss_on_two_ranks(tmp_path):
    script = tmp_path / "worker.py"
    script.write_text(WORKER)
    r = _run([str(script)], nproc=2)
    assert r.stdout.count("worker ok") == 2


@pytest.mark.slow
def test_torchrun_two_processes_train_like_one_and_resume(work_factory, tmp_path):
    one, two = work_factory(tmp_path / "one", n=48), work_factory(tmp_path / "two", n=48)
    args = ["--shared", "--batch", "8", "--crop", "32", "--width", "0.125", "--precision", "fp32", "--threads", "1",
            "--val-fraction", "0.125", "--lr", "3e-3", "--lr-decay", "100", "--epochs"]
    _run(["-m", "export.cli", "train", "--work", str(one), *args, "2"])
    ref = _log(one)
    # 2 processes, global batch 8 (4 crops each); interrupted after epoch 1, then resumed by the same command
    a = _run(["-m", "export.cli", "train", "--work", str(two), *args, "1"], nproc=2)
    b = _run(["-m", "export.cli", "train", "--work", str(two), *args, "2"], nproc=2)
    log = _log(two)
    assert [r["epoch"] for r in log] == [1, 2] and [r["steps"] for r in log] == [5, 5]
    for r1, r2 in zip(ref, log):
        for k in ("loss", "seg", "radius"):
            assert r2[k] == pytest.approx(r1[k], rel=REL), (r2["epoch"], k)
        assert r2["val_radius_l1"] == pytest.approx(r1["val_radius_l1"], rel=1e-2)
    assert ref[1]["loss"] < 0.9 * ref[0]["loss"]  # it does learn: the agreement is not of two idle runs
    # only rank 0 printed and wrote: one line of each, one record per epoch in the log, no stray files
    assert a.stdout.count("shared: crops 32 px, batch 8") == 1 and a.stdout.count('{"epoch": 1,') == 1
    assert a.stdout.count('{"name": "shared"') == 1
    assert b.stdout.count("resuming shared after epoch 1/2") == 1 and b.stdout.count('{"epoch": 2,') == 1
    assert sorted(p.name for p in (two / "nets").rglob("*")) == ["last.pt", "log.jsonl", "model.pt", "shared",
                                                                 "summary.json"]
    summary = json.loads((two / "nets" / "shared" / "summary.json").read_text())
    assert summary["processes"] == 2 and summary["epochs"] == 2 and summary["train_config"]["batch"] == 8
    assert torch.load(two / "nets" / "shared" / "last.pt", weights_only=True)["epoch"] == 2
