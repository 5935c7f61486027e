"""Encoders and the disparity decoder (Monodepth's architecture, re-implemented in torch).

Levels: level k holds features at 1/2^k of the input size (level 0 = full resolution).

* :class:`VGGEncoder`: Monodepth's VGG: seven blocks (channels, kernel) = (32,7), (64,5),
  (128,3), (256,3), (512,3), (512,3), (512,3); each block is conv(k, stride 1) then
  conv(k, stride 2), ELU, zero padding (k - 1) // 2. Levels 1..7; input sides divisible by 128.
* :class:`ResNet18Encoder`: the standard ResNet-18 (He et al. 2016: 7x7/2 conv, BatchNorm,
  ReLU, 3x3/2 max-pool, four stages of two basic blocks, 64-128-256-512 channels) without the
  classifier, written here (no torchvision). Features: conv1 at level 1, stage 1 at level 2,
  ..., stage 4 at level 5; input sides divisible by 32. Randomly initialised (no weights can be
  downloaded).
* :class:`DisparityDecoder`: from the deepest level up, nearest x2 upsampling then a 3x3 conv
  ("upconv") with 512, 512, 256, 128, 64, 32, 16 channels at levels 6..0, concatenation with
  the encoder's feature at that level (none at level 0) and, from level 2 on, the previous
  disparity upsampled x2, then a 3x3 conv ("iconv"), all ELU. Disparity heads (3x3 conv,
  ``max_disp * sigmoid``) at levels 3, 2, 1, 0.

Weights start as in the official TF-slim code: Xavier (Glorot) uniform, zero bias; the ResNet
uses He (fan-out) initialisation with BatchNorm at (1, 0) as usual for it.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "VGGEncoder",
    "ResNet18Encoder",
    "DisparityDecoder",
    "build_encoder",
    "check_image_input",
    "DECODER_CHANNELS",
    "DISP_LEVELS",
]

# upconv / iconv channels of the decoder at each level (level k = 1/2^k resolution).
DECODER_CHANNELS: dict[int, int] = {6: 512, 5: 512, 4: 256, 3: 128, 2: 64, 1: 32, 0: 16}
# Levels with a disparity head, coarsest last in the output list (scale i = level i).
DISP_LEVELS: tuple[int, ...] = (0, 1, 2, 3)


def check_image_input(x: Tensor, multiple: int, what: str) -> None:
    """Raise ValueError naming ``what`` unless ``x`` is (B, 3, H, W) with H, W divisible by ``multiple``."""
    if torch.jit.is_tracing():  # a trace records ops only; the check would just warn
        return
    if x.dim() != 4 or x.shape[1] != 3:
        raise ValueError(f"{what} expects images (B,3,H,W) in [0,1], got shape {tuple(x.shape)}")
    h, w = x.shape[2], x.shape[3]
    if h % multiple or w % multiple or h == 0 or w == 0:
        raise ValueError(
            f"{what} needs H and W divisible by {multiple}, got {h}x{w} "
            f"(e.g. 256x512 or 128x256)"
        )


def _conv_elu(in_ch: int, out_ch: int, kernel: int, stride: int = 1) -> nn.Sequential:
    """Zero-padded ((k-1)//2) conv followed by ELU, like the TF code's ``conv``."""
    conv = nn.Conv2d(in_ch, out_ch, kernel, stride=stride, padding=(kernel - 1) // 2)
    return nn.Sequential(conv, nn.ELU(inplace=True))


def _init_xavier(module: nn.Module) -> None:
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.xavier_uniform_(m.weight)
            if m.bias is not None:
                nn.init.zeros_(m.bias)


class VGGEncoder(nn.Module):
    """Monodepth's VGG encoder. forward: (B,3,H,W) -> features at levels 1..7.

    Returns a list of 7 tensors; item k-1 is (B, channels[k-1], H/2^k, W/2^k).
    """

    BLOCKS: tuple[tuple[int, int], ...] = (
        (32, 7), (64, 5), (128, 3), (256, 3), (512, 3), (512, 3), (512, 3)
    )
    input_multiple = 128

    def __init__(self) -> None:
        super().__init__()
        blocks = []
        in_ch = 3
        for out_ch, kernel in self.BLOCKS:
            blocks.append(
                nn.Sequential(_conv_elu(in_ch, out_ch, kernel, 1), _conv_elu(out_ch, out_ch, kernel, 2))
            )
            in_ch = out_ch
        self.blocks = nn.ModuleList(blocks)
        self.channels: tuple[int, ...] = tuple(c for c, _ in self.BLOCKS)
        _init_xavier(self)

    def forward(self, x: Tensor) -> list[Tensor]:
        check_image_input(x, self.input_multiple, "VGG encoder")
        feats = []
        for block in self.blocks:
            x = block(x)
            feats.append(x)
        return feats


class _BasicBlock(nn.Module):
    """ResNet basic block: two 3x3 conv + BN, identity or 1x1/stride projection shortcut."""

    def __init__(self, in_ch: int, out_ch: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_ch)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, stride=1, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_ch)
        self.shortcut: nn.Module
        if stride != 1 or in_ch != out_ch:
            self.shortcut = nn.Sequential(
                nn.Conv2d(in_ch, out_ch, 1, stride=stride, bias=False), nn.BatchNorm2d(out_ch)
            )
        else:
            self.shortcut = nn.Identity()

    def forward(self, x: Tensor) -> Tensor:
        out = F.relu(self.bn1(self.conv1(x)), inplace=True)
        out = self.bn2(self.conv2(out))
        return F.relu(out + self.shortcut(x), inplace=True)


class ResNet18Encoder(nn.Module):
    """ResNet-18 without its classifier. forward: (B,3,H,W) -> features at levels 1..5.

    Returns [conv1 (B,64,H/2,W/2), stage1 (B,64,H/4), stage2 (B,128,H/8), stage3 (B,256,H/16),
    stage4 (B,512,H/32)]. 11,176,512 parameters (torchvision's resnet18 minus its fc layer).
    """

    input_multiple = 32

    def __init__(self) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        stages = []
        in_ch = 64
        for out_ch, stride in ((64, 1), (128, 2), (256, 2), (512, 2)):
            stages.append(nn.Sequential(_BasicBlock(in_ch, out_ch, stride), _BasicBlock(out_ch, out_ch, 1)))
            in_ch = out_ch
        self.stages = nn.ModuleList(stages)
        self.channels: tuple[int, ...] = (64, 64, 128, 256, 512)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x: Tensor) -> list[Tensor]:
        check_image_input(x, self.input_multiple, "ResNet-18 encoder")
        x = F.relu(self.bn1(self.conv1(x)), inplace=True)
        feats = [x]
        x = self.maxpool(x)
        for stage in self.stages:
            x = stage(x)
            feats.append(x)
        return feats


def build_encoder(name: str) -> VGGEncoder | ResNet18Encoder:
    """``"vgg"`` or ``"resnet18"``."""
    if name == "vgg":
        return VGGEncoder()
    if name == "resnet18":
        return ResNet18Encoder()
    raise ValueError(f"encoder {name!r} is unknown; use vgg or resnet18")


class DisparityDecoder(nn.Module):
    """Monodepth's decoder on top of an encoder with features at levels 1..n.

    encoder_channels: channels of the encoder features at levels 1..n (the last is the input
    to the decoder, the others are skips). out_channels: disparity channels per head (1, or 2
    for d_l and d_r). max_disp: heads output ``max_disp * sigmoid`` (fraction of width).

    forward(feats) -> list of 4 disparities, full resolution first: item i is
    (B, out_channels, H/2^i, W/2^i), values in (0, max_disp).
    """

    def __init__(self, encoder_channels: tuple[int, ...], out_channels: int, max_disp: float) -> None:
        super().__init__()
        depth = len(encoder_channels)
        if depth < 4 or depth - 1 > max(DECODER_CHANNELS):
            raise ValueError(f"decoder needs 4 to 7 encoder levels, got {depth}")
        if out_channels < 1 or not (max_disp > 0):
            raise ValueError("decoder needs out_channels >= 1 and max_disp > 0")
        self.out_channels = out_channels
        self.max_disp = float(max_disp)
        self.levels: tuple[int, ...] = tuple(range(depth - 1, -1, -1))
        upconvs, iconvs, heads = [], [], {}
        in_ch = encoder_channels[-1]
        for level in self.levels:
            ch = DECODER_CHANNELS[level]
            upconvs.append(_conv_elu(in_ch, ch, 3))
            cat_ch = ch + (encoder_channels[level - 1] if level >= 1 else 0)
            if level + 1 in DISP_LEVELS:
                cat_ch += out_channels
            iconvs.append(_conv_elu(cat_ch, ch, 3))
            if level in DISP_LEVELS:
                heads[str(level)] = nn.Conv2d(ch, out_channels, 3, padding=1)
            in_ch = ch
        self.upconvs = nn.ModuleList(upconvs)
        self.iconvs = nn.ModuleList(iconvs)
        self.heads = nn.ModuleDict(heads)
        self.depth = depth
        _init_xavier(self)

    def forward(self, feats: list[Tensor]) -> list[Tensor]:
        """The disparities at the four output levels, finest first, from the encoder's features."""
        if len(feats) != self.depth:
            raise ValueError(f"decoder expects {self.depth} encoder features, got {len(feats)}")
        x = feats[-1]
        disps: dict[int, Tensor] = {}
        for level, upconv, iconv in zip(self.levels, self.upconvs, self.iconvs):
            x = upconv(F.interpolate(x, scale_factor=2.0, mode="nearest"))
            parts = [x]
            if level >= 1:
                parts.append(feats[level - 1])
            if level + 1 in disps:
                parts.append(F.interpolate(disps[level + 1], scale_factor=2.0, mode="nearest"))
            x = iconv(torch.cat(parts, dim=1))
            if level in DISP_LEVELS:
                disps[level] = self.max_disp * torch.sigmoid(self.heads[str(level)](x))
        return [disps[level] for level in DISP_LEVELS]
