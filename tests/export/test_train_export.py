import json

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason="torch (the train extra) is not installed")

from export.dataset import load_cache  # noqa: E402
from export.losses import radius_l1, rcvpose_loss, seg_bce, seg_l1  # noqa: E402
from export.network import NetworkConfig  # noqa: E402
from export.onnx_export import ParityError, export_checked, ort_forward, ort_session, parity  # noqa: E402
from export.train import TrainConfig, epochs_for_budget, load_network, train_network, use_bf16  # noqa: E402


def test_losses_are_l1():
    logit = torch.zeros(1, 1, 2, 2)  # sigmoid 0.5
    mask = torch.tensor([[[[1.0, 0], [0, 0]]]])
    assert float(seg_l1(logit, mask)) == pytest.approx(0.5)
    r = torch.tensor([[[[1.0, 2], [3, 4]]]])
    t = torch.tensor([[[[1.5, 0], [0, 0]]]])
    assert float(radius_l1(r, t, mask)) == pytest.approx(0.5)  # only the object pixel counts
    total, parts = rcvpose_loss(logit, r, mask, t, mask, radius_weight=2.0)
    assert float(total) == pytest.approx(1.5) and parts["radius"] == pytest.approx(0.5)


def test_seg_bce_option():
    logit = torch.tensor([[[[0.0, 2.0]]]])
    mask = torch.tensor([[[[1.0, 0.0]]]])
    r = torch.zeros(1, 1, 1, 2)
    total, parts = rcvpose_loss(logit, r, mask, r, mask, seg_loss="bce")
    want = (np.log(2) + np.log(1 + np.exp(2.0))) / 2  # -log(sigmoid(0)), -log(1 - sigmoid(2))
    assert parts["seg"] == pytest.approx(want, rel=1e-5)
    with pytest.raises(ValueError, match="seg_loss"):
        rcvpose_loss(logit, r, mask, r, mask, seg_loss="dice")


@pytest.mark.parametrize("seg", [seg_l1, seg_bce])
def test_an_object_channel_weighs_as_much_as_in_a_network_of_its_own(seg):
    logit = torch.tensor([[[[0.0, 2.0]]]])
    mask = torch.tensor([[[[1.0, 0.0]]]])
    # a second object's channel that is already right (logit -30 where its mask is 0) adds ~nothing
    two = seg(torch.cat([logit, torch.full_like(logit, -30.0)], 1), torch.cat([mask, torch.zeros_like(mask)], 1))
    assert float(two) == pytest.approx(float(seg(logit, mask)), rel=1e-6)


def test_training_loss_falls_and_resumes(work):
    cache = load_cache(work / "cache")
    kp = np.array([[0.06, 0.0, 0.0], [0.0, 0.06, 0.0], [0.0, 0.0, 0.06]])
    cfg = TrainConfig(epochs=2, batch=4, crop=32, lr=3e-3, val_fraction=0.125)
    nc = NetworkConfig(18, 0.125, 1)
    out = work / "nets" / "kp0"
    train_network(cache, kp, [0], nc, cfg, out, progress=False)
    first = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert len(first) == 2
    # interrupted after 2 epochs; rerun with more epochs resumes (no epoch repeated)
    cfg.epochs = 5
    s = train_network(cache, kp, [0], nc, cfg, out, progress=False)
    log = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in log] == [1, 2, 3, 4, 5]
    assert log[-1]["loss"] < log[0]["loss"]
    assert s["epochs"] == 5 and s["final"]["val_radius_l1"] is not None and s["held_out"]
    state = torch.load(out / "last.pt", weights_only=True)  # no arbitrary pickle needed
    assert state["epoch"] == 5
    with pytest.raises(ValueError, match="another network config"):
        train_network(cache, kp, [0], NetworkConfig(18, 0.25, 1), cfg, out, progress=False)


def test_seeded_training_is_repeatable(work):
    cache = load_cache(work / "cache")
    kp = np.array([[0.06, 0.0, 0.0]])
    cfg = TrainConfig(epochs=1, batch=4, crop=32, lr=1e-3, val_fraction=0.125, seed=3)
    a = train_network(cache, kp, [0], NetworkConfig(18, 0.125, 1), cfg, work / "nets" / "a", progress=False)
    b = train_network(cache, kp, [0], NetworkConfig(18, 0.125, 1), cfg, work / "nets" / "b", progress=False)
    assert a["final"]["loss"] == pytest.approx(b["final"]["loss"], rel=1e-4)


def test_a_budget_sizes_the_epochs_from_the_first_one():
    assert epochs_for_budget(10, 30.0) == 20  # 10 min of 30 s epochs
    assert epochs_for_budget(0.01, 30.0) == 1  # always at least the epoch that measured it


def test_budgeted_training_keeps_its_plan_on_resume(work):
    cache = load_cache(work / "cache")
    kp = np.array([[0.06, 0.0, 0.0]])
    cfg = TrainConfig(epochs=1, batch=4, crop=32, lr=1e-3, val_fraction=0.125, minutes=0.05)
    out = work / "nets" / "budget"
    s = train_network(cache, kp, [0], NetworkConfig(18, 0.125, 1), cfg, out, progress=False)
    planned = torch.load(out / "last.pt", weights_only=True)["planned_epochs"]
    log = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert s["epochs"] == planned == len(log) >= 1
    train_network(cache, kp, [0], NetworkConfig(18, 0.125, 1), cfg, out, progress=False)  # rerun: done
    assert len((out / "log.jsonl").read_text().splitlines()) == planned


def test_a_slow_first_epoch_does_not_cut_the_budget_short(work, monkeypatch):
    """The plan is made again after each epoch until the lr first falls (a fake clock: the first
    epoch's steps take 5 s, the others 1 s; 3 minutes of budget)."""
    from export import train

    class Clock:
        now = 1000.0

        def time(self):
            return self.now

    clock = Clock()
    cut = train.crop_batch

    def slow(sampler, indices, key, first):
        clock.now += 5.0 if key[1] == 0 else 1.0
        return cut(sampler, indices, key, first)

    monkeypatch.setattr(train, "time", clock)
    monkeypatch.setattr(train, "crop_batch", slow)
    cache = load_cache(work / "cache")
    cfg = TrainConfig(epochs=1, batch=4, crop=32, lr=1e-3, val_fraction=0.125, minutes=3.0)
    out = work / "nets" / "replan"
    s = train_network(cache, np.array([[0.06, 0.0, 0.0]]), [0], NetworkConfig(18, 0.125, 1), cfg, out,
                      progress=False)
    steps = s["frames"] // 4
    planned = torch.load(out / "last.pt", weights_only=True)["planned_epochs"]
    assert planned == s["epochs"]
    # sized on the first epoch alone: 180 s / (5 s x steps); on all of them: about 180 / steps
    assert planned > 3 * epochs_for_budget(3.0, 5.0 * steps)
    assert planned <= epochs_for_budget(3.0, 1.0 * steps)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_training_in_fp32_and_bf16(work, precision):
    cache = load_cache(work / "cache")
    kp = np.array([[0.06, 0.0, 0.0]])
    cfg = TrainConfig(epochs=2, batch=4, crop=32, lr=3e-3, val_fraction=0.125, precision=precision)
    s = train_network(cache, kp, [0], NetworkConfig(18, 0.125, 1), cfg, work / "nets" / precision, progress=False)
    assert np.isfinite(s["final"]["loss"]) and s["final"]["val_radius_l1"] < 10
    assert use_bf16("fp32", torch.device("cpu")) is False and use_bf16("bf16", torch.device("cpu")) is True
    with pytest.raises(ValueError, match="precision"):
        use_bf16("fp16", torch.device("cpu"))


@pytest.mark.slow
def test_export_parity(trained_work, tmp_path):
    net, _ = load_network(trained_work / "nets" / "shared")
    x = np.random.default_rng(0).normal(size=(2, 3, 64, 64)).astype(np.float32)
    rep = export_checked(net, tmp_path / "n.onnx", x, tolerance=1e-3)
    assert rep["parity_max_abs"] < 1e-3 and rep["opset"] == 17
    assert not (tmp_path / "n.onnx.data").exists()  # weights inside the file
    seg, rad = ort_forward(ort_session(tmp_path / "n.onnx"))(x[:1])
    assert seg.shape == (1, 1, 64, 64) and rad.shape == (1, 3, 64, 64)
    # another network's graph does not pass for this one
    other = type(net)(net.config).eval()
    assert parity(other, tmp_path / "n.onnx", x[:1]) > 1e-3
    with pytest.raises(ParityError):
        export_checked(net, tmp_path / "m.onnx", x[:1], tolerance=-1.0)


def test_resume_refuses_a_checkpoint_of_other_keypoints(work):
    cache = load_cache(work / "cache")
    cfg = TrainConfig(epochs=1, batch=4, crop=32, lr=1e-3, val_fraction=0.125)
    nc = NetworkConfig(18, 0.125, 1)
    train_network(cache, np.array([[0.06, 0.0, 0.0]]), [0], nc, cfg, work / "nets" / "k", progress=False)
    with pytest.raises(ValueError, match="other keypoints"):
        train_network(cache, np.array([[0.03, 0.0, 0.0]]), [0], nc, TrainConfig(epochs=2, batch=4, crop=32),
                      work / "nets" / "k", progress=False)


def test_init_from_starts_new_keypoints_from_trained_weights(work):
    import torch

    cache = load_cache(work / "cache")
    nc = NetworkConfig(18, 0.125, 1)
    cfg = TrainConfig(epochs=2, batch=4, crop=32, lr=3e-3, val_fraction=0.125)
    train_network(cache, np.array([[0.06, 0.0, 0.0]]), [0], nc, cfg, work / "nets" / "old", progress=False)
    old = torch.load(work / "nets" / "old" / "last.pt", weights_only=True)["model"]
    new_kp = np.array([[0.02, 0.01, 0.0]])
    cfg0 = TrainConfig(epochs=0, batch=4, crop=32, val_fraction=0.125, init_from=str(work / "nets" / "old" / "last.pt"))
    s = train_network(cache, new_kp, [0], nc, cfg0, work / "nets" / "new", progress=False)
    assert s["epochs"] == 0
    new = torch.load(work / "nets" / "new" / "model.pt", weights_only=True)
    # the backbone is the trained one; only the radius bias moved to the new targets' level
    assert all(torch.equal(old[k], new[k]) for k in old if k != "conv8.bias")
    assert torch.equal(old["conv8.bias"][0], new["conv8.bias"][0])
    assert not torch.equal(old["conv8.bias"][1], new["conv8.bias"][1])
    with pytest.raises(ValueError, match="network"):
        bad = TrainConfig(epochs=0, batch=4, crop=32, init_from=str(work / "nets" / "old" / "last.pt"))
        train_network(cache, new_kp, [0], NetworkConfig(18, 0.25, 1), bad, work / "nets" / "bad", progress=False)


def test_rgbn_network_trains_exports_and_refuses_an_rgb_resume(work, tmp_path):
    from export.onnx_export import sample_inputs

    cache = load_cache(work / "cache")
    kp = np.array([[0.06, 0.0, 0.0]])
    cfg = TrainConfig(epochs=1, batch=4, crop=32, lr=1e-3, val_fraction=0.125)
    nc = NetworkConfig(18, 0.125, 1, input="rgbn")
    out = work / "nets" / "n"
    s = train_network(cache, kp, [0], nc, cfg, out, progress=False)
    assert s["net_config"]["input"] == "rgbn" and np.isfinite(s["final"]["loss"])
    assert s["final"]["val_radius_l1"] is not None  # validated on 6-channel whole frames
    net, _ = load_network(out)
    assert net.config == nc and net.conv1[0].in_channels == 6
    x = sample_inputs(work, 2, 64, 64, channels="rgbn")
    assert x.shape == (2, 6, 64, 64) and np.abs(x[:, 3:]).max() <= 1.0 + 1e-6 and np.abs(x[:, 3:]).max() > 0.9
    rep = export_checked(net, tmp_path / "n.onnx", x, tolerance=1e-3)
    assert rep["parity_max_abs"] < 1e-3
    assert ort_session(tmp_path / "n.onnx").get_inputs()[0].shape == [1, 6, 64, 64]
    with pytest.raises(ValueError, match="the rgbn network takes 6"):
        export_checked(net, tmp_path / "m.onnx", x[:, :3], tolerance=1e-3)
    with pytest.raises(ValueError, match="trained on rgbn input, this run asks for rgb"):
        train_network(cache, kp, [0], NetworkConfig(18, 0.125, 1), TrainConfig(epochs=2, batch=4, crop=32), out,
                      progress=False)


@pytest.mark.parametrize("new_object", [False, True])
def test_the_input_flag_reaches_the_network_config(new_object):
    import argparse

    from export.train import add_train_args, config_from_args

    p = argparse.ArgumentParser()
    add_train_args(p, new_object=new_object)
    # train keeps rgb by default; new-object defaults to rgbns (measured: docs/training.md)
    assert config_from_args(p.parse_args([]))[1]["input"] == ("rgbns" if new_object else "rgb")
    assert config_from_args(p.parse_args(["--input", "rgbn"]))[1]["input"] == "rgbn"
    assert config_from_args(p.parse_args(["--input", "rgb"]))[1]["input"] == "rgb"
    with pytest.raises(SystemExit):
        p.parse_args(["--input", "rgbd"])


def test_init_from_a_network_of_other_outputs_takes_its_backbone(work):
    """A network of two objects (2 seg + 6 radius channels) starts a one-object one: all but conv8."""
    import torch

    cache = load_cache(work / "cache")
    kps = np.array([[0.06, 0.0, 0.0], [0.0, 0.03, 0.0], [0.0, 0.0, 0.02]])
    cfg = TrainConfig(epochs=1, batch=4, crop=32, lr=3e-3, val_fraction=0.125)
    two = NetworkConfig(18, 0.125, 6, num_seg=2)
    from export.dataset import concat_caches

    train_network(concat_caches([cache, cache]), np.stack([kps, kps]), [0, 1, 2], two, cfg, work / "nets" / "two",
                  progress=False)
    old = torch.load(work / "nets" / "two" / "last.pt", weights_only=True)["model"]
    cfg0 = TrainConfig(epochs=0, batch=4, crop=32, val_fraction=0.125, init_from=str(work / "nets" / "two" / "last.pt"))
    train_network(cache, kps, [0, 1, 2], NetworkConfig(18, 0.125, 3), cfg0, work / "nets" / "one", progress=False)
    new = torch.load(work / "nets" / "one" / "model.pt", weights_only=True)
    assert all(torch.equal(old[k], new[k]) for k in old if not k.startswith("conv8."))
    assert new["conv8.weight"].shape[0] == 4 and old["conv8.weight"].shape[0] == 8
    with pytest.raises(ValueError, match="network"):  # another backbone is still refused
        bad = TrainConfig(epochs=0, batch=4, crop=32, init_from=str(work / "nets" / "two" / "last.pt"))
        train_network(cache, kps, [0, 1, 2], NetworkConfig(18, 0.25, 3), bad, work / "nets" / "bad", progress=False)
