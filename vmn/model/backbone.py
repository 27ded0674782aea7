"""Camera backbone: a ResNet written in torch (no downloaded weights) and an FPN-style neck.

The neck fuses the stages top-down and returns one feature map at
``neck_stride`` (8 by default): IPM samples it once per ground plane.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from vmn.model.config import CameraConfig


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, in_ch: int, width: int, stride: int):
        super().__init__()
        out_ch = width * self.expansion
        self.conv1 = nn.Conv2d(in_ch, width, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = nn.Conv2d(width, out_ch, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_ch)
        self.shortcut = _shortcut(in_ch, out_ch, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.bn1(self.conv1(x)))
        return F.relu(self.bn2(self.conv2(y)) + self.shortcut(x))


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, in_ch: int, width: int, stride: int):
        super().__init__()
        out_ch = width * self.expansion
        self.conv1 = nn.Conv2d(in_ch, width, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.conv2 = nn.Conv2d(width, width, 3, stride, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(width)
        self.conv3 = nn.Conv2d(width, out_ch, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(out_ch)
        self.shortcut = _shortcut(in_ch, out_ch, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.bn1(self.conv1(x)))
        y = F.relu(self.bn2(self.conv2(y)))
        return F.relu(self.bn3(self.conv3(y)) + self.shortcut(x))


def _shortcut(in_ch: int, out_ch: int, stride: int) -> nn.Module:
    if stride == 1 and in_ch == out_ch:
        return nn.Identity()
    return nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride, bias=False), nn.BatchNorm2d(out_ch))


class ResNet(nn.Module):
    """Stem (stride 4) + len(layers) stages; stage i has stride 4 * 2**i.

    forward: images [N, 3, H, W] -> list of [N, C_i, H / s_i, W / s_i].
    """

    def __init__(self, config: CameraConfig):
        super().__init__()
        block = {"basic": BasicBlock, "bottleneck": Bottleneck}[config.block]
        stem = config.widths[0]
        self.stem = nn.Sequential(nn.Conv2d(3, stem, 7, 2, 3, bias=False), nn.BatchNorm2d(stem), nn.ReLU(),
                                  nn.MaxPool2d(3, 2, 1))
        stages, in_ch = [], stem
        for i, (depth, width) in enumerate(zip(config.layers, config.widths)):
            blocks = []
            for j in range(depth):
                blocks.append(block(in_ch, width, 2 if (j == 0 and i > 0) else 1))
                in_ch = width * block.expansion
            stages.append(nn.Sequential(*blocks))
        self.stages = nn.ModuleList(stages)
        self.channels = [w * block.expansion for w in config.widths]
        self.strides = [4 * 2 ** i for i in range(len(config.widths))]

    def forward(self, images: torch.Tensor) -> list[torch.Tensor]:
        x = self.stem(images)
        features = []
        for stage in self.stages:
            x = stage(x)
            features.append(x)
        return features


class FPNNeck(nn.Module):
    """Top-down fusion of the stages at stride >= out_stride, output at out_stride.

    forward: list of stage features -> [N, C, H / out_stride, W / out_stride].
    """

    def __init__(self, in_channels: list[int], strides: list[int], out_channels: int, out_stride: int):
        super().__init__()
        if out_stride not in strides:
            raise ValueError(f"camera.neck_stride: must be one of the backbone strides {strides}, got {out_stride}")
        self.first = strides.index(out_stride)
        self.lateral = nn.ModuleList(nn.Conv2d(c, out_channels, 1) for c in in_channels[self.first:])
        self.output = nn.Sequential(nn.Conv2d(out_channels, out_channels, 3, 1, 1, bias=False),
                                    nn.BatchNorm2d(out_channels), nn.ReLU())

    def forward(self, features: list[torch.Tensor]) -> torch.Tensor:
        features = features[self.first:]
        x = self.lateral[-1](features[-1])
        for lateral, feature in zip(reversed(self.lateral[:-1]), reversed(features[:-1])):
            x = lateral(feature) + F.interpolate(x, size=feature.shape[-2:], mode="nearest")
        return self.output(x)


class ImageEncoder(nn.Module):
    """ResNet + neck. forward: [N, 3, H, W] -> [N, neck_channels, H / neck_stride, W / neck_stride]."""

    def __init__(self, config: CameraConfig):
        super().__init__()
        self.backbone = ResNet(config)
        self.neck = FPNNeck(self.backbone.channels, self.backbone.strides, config.neck_channels,
                            config.neck_stride)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.neck(self.backbone(images))
