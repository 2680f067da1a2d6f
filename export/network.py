"""RCVPose's fully convolutional ResNet with 5 skip connections (torch).

Encoder: conv1 (7x7/2) -> maxpool -> layer1..layer4 of a ResNet (depth 18, 34,
50, 101 or 152) with a width multiplier. Decoder: conv6 (3x3+BN+ReLU) on the
/32 feature, then five up stages, each concatenating the encoder feature of
the same resolution (/32, /16, /8, /4, /2), conv 3x3+BN+ReLU, bilinear
upsampling to the next skip's size (so any multiple of 32 works), then conv7
(3x3+BN+ReLU) and conv8 (1x1) at full resolution.

Outputs per pixel: ``seg`` (N,S,H,W) probability (S = 1, or one channel per object) (sigmoid in the graph, as the
bundle contract says) and ``radius`` (N,k,H,W), one channel per keypoint
predicted by this network, in the radius unit of the bundle (decimetres).
Training uses :meth:`RCVPoseNet.forward_logits` to keep the seg logit.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from edge.bundle import INPUT_CHANNELS

# blocks per stage and block type of the ResNets of He et al.
RESNET_LAYERS = {18: ("basic", (2, 2, 2, 2)), 34: ("basic", (3, 4, 6, 3)),
                 50: ("bottleneck", (3, 4, 6, 3)), 101: ("bottleneck", (3, 4, 23, 3)),
                 152: ("bottleneck", (3, 8, 36, 3))}


@dataclass(frozen=True)
class NetworkConfig:
    """What is needed to rebuild a network (stored in checkpoints and the manifest)."""

    depth: int = 18
    width: float = 0.5  # channel multiplier of the ResNet (1.0 = the paper's)
    num_radius: int = 1  # radius channels: 1 per-keypoint network, 3 shared backbone, 3K for K objects
    num_seg: int = 1  # segmentation channels: one per object (schema-2 bundles: K)
    # what the network sees (the bundle's input.channels): "rgb", "rgbn" = RGB + the camera-frame
    # surface normals of the depth, "rgbns" = those + the pixel's metric scale
    # (edge.geometry.depth_channels): 3 or 4 more channels of the first conv
    input: str = "rgb"

    @property
    def in_channels(self) -> int:
        """Channels of the input image (first conv): 3 for rgb, 6 for rgbn, 7 for rgbns."""
        return INPUT_CHANNELS[self.input]

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "NetworkConfig":
        """The config of a checkpoint or summary; fields it predates take their defaults (input rgb)."""
        return cls(**d)


def _conv_bn_relu(cin: int, cout: int, k: int = 3) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, padding=k // 2, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, cin: int, planes: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, planes, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.down = None
        if stride != 1 or cin != planes:
            self.down = nn.Sequential(nn.Conv2d(cin, planes, 1, stride, bias=False), nn.BatchNorm2d(planes))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return F.relu(y + (x if self.down is None else self.down(x)))


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, cin: int, planes: int, stride: int = 1):
        super().__init__()
        cout = planes * 4
        self.conv1 = nn.Conv2d(cin, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, cout, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(cout)
        self.down = None
        if stride != 1 or cin != cout:
            self.down = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.bn1(self.conv1(x)))
        y = F.relu(self.bn2(self.conv2(y)))
        y = self.bn3(self.conv3(y))
        return F.relu(y + (x if self.down is None else self.down(x)))


class RCVPoseNet(nn.Module):
    """FCN-ResNet with 5 skips: image (N,C,H,W), C = config.in_channels, H and W multiples of 32."""

    def __init__(self, config: NetworkConfig = NetworkConfig()):
        super().__init__()
        if config.depth not in RESNET_LAYERS:
            raise ValueError(f"depth must be one of {sorted(RESNET_LAYERS)}, got {config.depth}")
        if (not 0 < config.width <= 4 or config.num_radius < 1 or config.num_seg < 1
                or config.input not in INPUT_CHANNELS):
            raise ValueError(f"bad network config {config}")
        self.config = config
        kind, blocks = RESNET_LAYERS[config.depth]
        block = BasicBlock if kind == "basic" else Bottleneck
        c = [max(8, int(round(ch * config.width))) for ch in (64, 128, 256, 512)]
        self.conv1 = nn.Sequential(nn.Conv2d(config.in_channels, c[0], 7, 2, 3, bias=False), nn.BatchNorm2d(c[0]),
                                   nn.ReLU(inplace=True))
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        layers, cin = [], c[0]
        for i, (planes, n) in enumerate(zip(c, blocks)):
            stage = []
            for j in range(n):
                stage.append(block(cin, planes, 2 if (j == 0 and i > 0) else 1))
                cin = planes * block.expansion
            layers.append(nn.Sequential(*stage))
        self.layer1, self.layer2, self.layer3, self.layer4 = layers
        skip = [c[0], c[0] * block.expansion, c[1] * block.expansion, c[2] * block.expansion,
                c[3] * block.expansion]  # channels at /2, /4, /8, /16, /32
        dec = [c[2], c[1], c[0], c[0] // 2, c[0] // 2]  # up-stage outputs at /32 .. /2
        self.conv6 = _conv_bn_relu(skip[4], dec[0])
        self.up5 = _conv_bn_relu(dec[0] + skip[4], dec[0])
        self.up4 = _conv_bn_relu(dec[0] + skip[3], dec[1])
        self.up3 = _conv_bn_relu(dec[1] + skip[2], dec[2])
        self.up2 = _conv_bn_relu(dec[2] + skip[1], dec[3])
        self.up1 = _conv_bn_relu(dec[3] + skip[0], dec[4])
        self.conv7 = _conv_bn_relu(dec[4], dec[4])
        self.conv8 = nn.Conv2d(dec[4], config.num_seg + config.num_radius, 1)

    def forward_logits(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(seg logit (N,S,H,W), radius (N,k,H,W)), S = config.num_seg."""
        x2 = self.conv1(x)
        x4 = self.layer1(self.maxpool(x2))
        x8 = self.layer2(x4)
        x16 = self.layer3(x8)
        x32 = self.layer4(x16)
        y = self.conv6(x32)
        y = _up(self.up5(torch.cat([y, x32], 1)), x16)
        y = _up(self.up4(torch.cat([y, x16], 1)), x8)
        y = _up(self.up3(torch.cat([y, x8], 1)), x4)
        y = _up(self.up2(torch.cat([y, x4], 1)), x2)
        y = _up(self.up1(torch.cat([y, x2], 1)), x)
        y = self.conv8(self.conv7(y))
        s = self.config.num_seg
        return y[:, :s], y[:, s:]

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(seg probability (N,1,H,W), radius (N,k,H,W)) — the exported graph."""
        logit, radius = self.forward_logits(x)
        return torch.sigmoid(logit), radius


def _up(y: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    # to the skip's size, not a fixed x2: robust to sizes that are not powers of 2
    return F.interpolate(y, size=like.shape[-2:], mode="bilinear", align_corners=False)


def count_parameters(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())
