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


def test_rgbn_input_widens_the_first_conv_only():
    rgb, rgbn = RCVPoseNet(NetworkConfig(18, 0.125, 3)), RCVPoseNet(NetworkConfig(18, 0.125, 3, input="rgbn")).eval()
    assert rgbn.conv1[0].in_channels == 6 and rgbn.config.in_channels == 6 and rgb.config.in_channels == 3
    assert count_parameters(rgbn) - count_parameters(rgb) == 3 * rgb.conv1[0].weight[:, :1].numel()
    with torch.no_grad():
        seg, radius = rgbn(torch.randn(1, 6, 64, 96))
    assert seg.shape == (1, 1, 64, 96) and radius.shape == (1, 3, 64, 96)
    with pytest.raises(RuntimeError):
        rgbn(torch.randn(1, 3, 64, 96))
    with pytest.raises(ValueError, match="bad network config"):
        RCVPoseNet(NetworkConfig(input="rgbd"))


def test_rgbns_input_takes_the_scale_as_a_seventh_channel():
    rgb, rgbns = RCVPoseNet(NetworkConfig(18, 0.125, 3)), RCVPoseNet(NetworkConfig(18, 0.125, 3, input="rgbns")).eval()
    assert rgbns.conv1[0].in_channels == 7 and rgbns.config.in_channels == 7
    assert count_parameters(rgbns) - count_parameters(rgb) == 4 * rgb.conv1[0].weight[:, :1].numel()
    with torch.no_grad():
        seg, _ = rgbns(torch.randn(1, 7, 64, 96))
    assert seg.shape == (1, 1, 64, 96)


def test_configs_saved_before_the_input_field_read_as_rgb():
    old = {"depth": 18, "width": 0.125, "num_radius": 1}
    assert NetworkConfig.from_dict(old) == NetworkConfig(18, 0.125, 1) and NetworkConfig.from_dict(old).input == "rgb"
    assert NetworkConfig.from_dict(NetworkConfig(input="rgbn").to_dict()).input == "rgbn"
