"""The authors' layout: ResNet-50 stem + layer1 shared and frozen (M1), layer2 + layer3 + BoQ for VPR.

Module names follow torchvision's ResNet-50, and :func:`boq_key_map` renames the keys of the public
Bag-of-Queries ``resnet50_16384.pth`` file, so that file (or a TextInPlace checkpoint of the same
layout) loads as it is. No ImageNet weights can be had offline: this configuration needs a checkpoint.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from textinplace.backbones.base import Backbone
from textinplace.images import resize_long_side
from textinplace.vpr.branch import VPRBranch, make_aggregator

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class Bottleneck(nn.Module):
    """torchvision's ResNet bottleneck (1x1, 3x3 with the stride, 1x1; expansion 4)."""

    def __init__(self, in_channels: int, width: int, stride: int = 1):
        super().__init__()
        out_channels = width * 4
        self.conv1 = nn.Conv2d(in_channels, width, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = nn.Conv2d(width, width, 3, stride=stride, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(width)
        self.conv3 = nn.Conv2d(width, out_channels, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(out_channels)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = None
        if stride != 1 or in_channels != out_channels:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False), nn.BatchNorm2d(out_channels)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        return self.relu(self.bn3(self.conv3(out)) + identity)


def resnet_layer(in_channels: int, width: int, blocks: int, stride: int) -> nn.Sequential:
    layers = [Bottleneck(in_channels, width, stride)]
    layers += [Bottleneck(width * 4, width) for _ in range(blocks - 1)]
    return nn.Sequential(*layers)


class ResNetStem(nn.Module):
    """M1: conv1, bn1, relu, maxpool, layer1. (B, 3, H, W) -> (B, 256, H/4, W/4)."""

    def __init__(self):
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        self.layer1 = resnet_layer(64, 64, 3, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layer1(self.maxpool(self.relu(self.bn1(self.conv1(x)))))


def resnet50_vpr_branch(aggregator: str = "boq") -> VPRBranch:
    """layer2 + layer3 (1024 channels at stride 16) + BoQ 1024->512, 64 queries, 2 blocks: 16384-d."""
    trunk = nn.Sequential(resnet_layer(256, 128, 4, 2), resnet_layer(512, 256, 6, 2))
    agg, dim = make_aggregator(aggregator, 1024, proj_channels=512, row_dim=32)
    return VPRBranch(agg, dim, trunk=trunk)


BOQ_PREFIXES = {
    "backbone.net.0.": "m1.conv1.",
    "backbone.net.1.": "m1.bn1.",
    "backbone.net.4.": "m1.layer1.",
    "backbone.net.5.": "vpr_branch.trunk.0.",
    "backbone.net.6.": "vpr_branch.trunk.1.",
    "aggregator.": "vpr_branch.aggregator.",
}


def boq_key_map(state_dict: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Rename the keys of a Bag-of-Queries ResNet-50 checkpoint to this module's names."""
    renamed = {}
    for key, value in state_dict.items():
        for old, new in BOQ_PREFIXES.items():
            if key.startswith(old):
                renamed[new + key[len(old) :]] = value
                break
        else:
            renamed[key] = value
    return renamed


class ResNet50Backbone(Backbone):
    """ResNet-50 M1 (stem + layer1, frozen) with the BoQ VPR branch; input ImageNet-normalised RGB."""

    name = "resnet50"

    def __init__(self, aggregator: str = "boq", long_side: int = 640):
        self.m1 = ResNetStem().eval()
        self.m1.requires_grad_(False)
        self.vpr_branch = resnet50_vpr_branch(aggregator)
        self.long_side = long_side

    def parts(self) -> dict[str, nn.Module]:
        return {"m1": self.m1, "vpr_branch": self.vpr_branch}

    @torch.inference_mode()
    def shared(self, image: np.ndarray) -> list[torch.Tensor]:
        x = torch.from_numpy(np.array(resize_long_side(image, self.long_side), dtype=np.float32) / 255.0)
        x = (x - torch.tensor(IMAGENET_MEAN)) / torch.tensor(IMAGENET_STD)
        return [self.m1(x.permute(2, 0, 1)[None].contiguous())]
