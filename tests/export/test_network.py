import pytest

torch = pytest.importorskip("torch", reason="torch (the train extra) is not installed")

from export.network import NetworkConfig, RCVPoseNet, count_parameters  # noqa: E402


@pytest.mark.parametrize("depth,k", [(18, 1), (18, 3), (34, 1), (50, 3)])
def test_outputs_full_resolution(depth, k):
    net = RCVPoseNet(NetworkConfig(depth, 0.125, k)).eval()
    with torch.no_grad():
        seg, radius = net(torch.randn(1, 3, 64, 96))
    assert seg.shape == (1, 1, 64, 96) and radius.shape == (1, k, 64, 96)
    assert float(seg.min()) >= 0 and float(seg.max()) <= 1  # sigmoid in the graph


def test_non_power_of_two_size():
    # 320x240 is not a multiple of 32 in height: the up stages follow the skips' sizes
    net = RCVPoseNet(NetworkConfig(18, 0.125, 1)).eval()
    with torch.no_grad():
        seg, radius = net(torch.randn(1, 3, 240, 96))
    assert seg.shape[-2:] == (240, 96) and radius.shape[-2:] == (240, 96)


def test_width_scales_parameters():
    assert count_parameters(RCVPoseNet(NetworkConfig(18, 0.5))) < count_parameters(RCVPoseNet(NetworkConfig(18, 1.0))) / 3


def test_bad_config_refused():
    with pytest.raises(ValueError, match="depth"):
        RCVPoseNet(NetworkConfig(depth=20))
