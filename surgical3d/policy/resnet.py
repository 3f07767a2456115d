"""ResNet18 (He et al. 2016) written here, because torchvision is not installed: the ACT
baseline's vision backbone, returning the ``layer4`` feature map.

The layout is torchvision's ``resnet18`` without ``avgpool`` and ``fc`` (what LeRobot keeps
through ``IntermediateLayerGetter(..., {"layer4": "feature_map"})``): a 7×7 stride-2 stem with a
3×3 stride-2 max pool, then four stages of two BasicBlocks of widths 64/128/256/512, the first
block of stages 2–4 striding by 2 with a 1×1 conv + BatchNorm shortcut. Convolutions have no bias.

``width`` scales every channel count by ``width / 64`` (64 is the real ResNet18; CPU tests use 8).

Deviation from LeRobot: LeRobot builds the backbone with ``FrozenBatchNorm2d`` (affine terms and
running statistics all buffers) because it starts from ImageNet weights. No weights can be
downloaded here, so the backbone starts from random init and uses ordinary trainable
``BatchNorm2d`` (batch statistics in train mode, running statistics in eval mode). Hence our
backbone has 9,600 more parameters than LeRobot's at width 64 (the BN affine terms).
"""

from __future__ import annotations

from torch import Tensor, nn

#: BasicBlocks per stage of ResNet18.
RESNET18_BLOCKS = (2, 2, 2, 2)


class BasicBlock(nn.Module):
    """Two 3×3 conv + BN layers with an identity (or 1×1 conv + BN, when the shape changes) shortcut."""

    def __init__(self, in_ch: int, out_ch: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_ch)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, stride=1, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_ch)
        self.downsample: nn.Module | None = None
        if stride != 1 or in_ch != out_ch:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_ch, out_ch, 1, stride=stride, bias=False), nn.BatchNorm2d(out_ch)
            )

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet18(nn.Module):
    """ResNet18 trunk up to ``layer4``: (B, 3, H, W) → (B, 8·width, ⌈H/32⌉, ⌈W/32⌉)."""

    def __init__(self, width: int = 64):
        super().__init__()
        if width < 1:
            raise ValueError(f"ResNet18 width must be >= 1, got {width}")
        widths = (width, 2 * width, 4 * width, 8 * width)
        self.out_channels = widths[-1]
        self.conv1 = nn.Conv2d(3, width, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        in_ch = width
        stages = []
        for i, (out_ch, blocks) in enumerate(zip(widths, RESNET18_BLOCKS)):
            stride = 1 if i == 0 else 2
            layer = [BasicBlock(in_ch, out_ch, stride)] + [BasicBlock(out_ch, out_ch) for _ in range(blocks - 1)]
            stages.append(nn.Sequential(*layer))
            in_ch = out_ch
        self.layer1, self.layer2, self.layer3, self.layer4 = stages
        self._reset_parameters()

    def _reset_parameters(self) -> None:
        # torchvision's init: He-normal (fan_out) convolutions, BN weight 1 and bias 0.
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x: Tensor) -> Tensor:
        """``x``: (B, 3, H, W) normalised images → the layer4 feature map (B, 8·width, h, w)."""
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))
