"""Experiment (not product code; docs/bench/depth-small-objects-cpu.md): the ResNet-18 encoder with two
coordinate channels (x, y in [-1, 1]) appended to its input (CoordConv), then mbrig's own CLI, eager
graph. Usage: python coord_exp.py train|eval <mbrig args>. (Simplified after the run to wrap conv1 instead of
repeating the encoder's forward: the same ops in the same order.)"""
import sys

import torch
from torch import nn

from mbrig.train import networks


def _coords(x):
    b, _, h, w = x.shape
    ys = torch.linspace(-1, 1, h, dtype=x.dtype, device=x.device).view(1, 1, h, 1).expand(b, 1, h, w)
    xs = torch.linspace(-1, 1, w, dtype=x.dtype, device=x.device).view(1, 1, 1, w).expand(b, 1, h, w)
    return torch.cat([x, xs, ys], 1)


class _WithCoords(nn.Module):
    """The image with its coordinate channels, then the 5-channel conv."""

    def __init__(self, conv: nn.Conv2d) -> None:
        super().__init__()
        self.conv = conv

    def forward(self, x):
        return self.conv(_coords(x))


orig_init = networks.ResNet18Encoder.__init__


def init(self):
    orig_init(self)
    conv = nn.Conv2d(5, 64, 7, stride=2, padding=3, bias=False)
    nn.init.kaiming_normal_(conv.weight, mode="fan_out", nonlinearity="relu")
    self.conv1 = _WithCoords(conv)  # the encoder's own forward runs it in place of its 3-channel conv1


networks.ResNet18Encoder.__init__ = init
import mbrig.train.fast_inference as _fi  # noqa: E402
_fi.fast_inference_net = lambda m: m  # the packed graph knows 3 input channels only
from mbrig.tools.cli import main  # noqa: E402

sys.exit(main(sys.argv[1:]))
