"""ResNet backbones with torchvision's parameter names (no torchvision dependency).

``in_channels=5`` builds the body backbone of HOI-TG: a 5-channel ``conv1_mask``
(RGB + human mask + object mask) and the object-id embedding added to its output,
before ``bn1``. Without fc/avgpool: the output is the stride-32 feature map.
"""
from __future__ import annotations

from torch import nn


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, cin, planes, stride=1, downsample=None):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, planes, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x):
        idt = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(out)) + idt)


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, cin, planes, stride=1, downsample=None):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride, 1, bias=False)  # torchvision v1.5: stride on 3x3
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, planes * 4, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * 4)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x):
        idt = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        return self.relu(self.bn3(self.conv3(out)) + idt)


_SPECS = {"resnet18": (BasicBlock, (2, 2, 2, 2)), "resnet34": (BasicBlock, (3, 4, 6, 3)),
          "resnet50": (Bottleneck, (3, 4, 6, 3))}


class ResNet(nn.Module):
    """x [B, in_channels, H, W] (+ object_id [B] for the 5-channel body backbone) -> [B, C, H/32, W/32].

    ``width`` is the stem width (torchvision: 64); the stages have 1, 2, 4, 8 times it.
    """

    def __init__(self, depth: str = "resnet50", in_channels: int = 3, num_objects: int = 0, width: int = 64):
        super().__init__()
        block, layers = _SPECS[depth]
        if in_channels == 3:
            self.conv1 = nn.Conv2d(3, width, 7, 2, 3, bias=False)
        else:
            self.conv1_mask = nn.Conv2d(in_channels, width, 7, 2, 3, bias=False)
        self.obj_id_embed = nn.Embedding(num_objects, width) if num_objects else None
        self.bn1 = nn.BatchNorm2d(width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.cin = width
        self.layer1 = self._make(block, width, layers[0])
        self.layer2 = self._make(block, 2 * width, layers[1], 2)
        self.layer3 = self._make(block, 4 * width, layers[2], 2)
        self.layer4 = self._make(block, 8 * width, layers[3], 2)
        self.out_channels = 8 * width * block.expansion

    def _make(self, block, planes, n, stride=1):
        down = None
        if stride != 1 or self.cin != planes * block.expansion:
            down = nn.Sequential(nn.Conv2d(self.cin, planes * block.expansion, 1, stride, bias=False),
                                 nn.BatchNorm2d(planes * block.expansion))
        blocks = [block(self.cin, planes, stride, down)]
        self.cin = planes * block.expansion
        blocks += [block(self.cin, planes) for _ in range(1, n)]
        return nn.Sequential(*blocks)

    def forward(self, x, object_id=None):
        x = self.conv1(x) if hasattr(self, "conv1") else self.conv1_mask(x)
        if self.obj_id_embed is not None:
            x = x + self.obj_id_embed(object_id)[:, :, None, None]
        x = self.maxpool(self.relu(self.bn1(x)))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))
