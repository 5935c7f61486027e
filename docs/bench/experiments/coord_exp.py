"""Experiment (not product code; docs/bench/depth-small-objects-cpu.md): the ResNet-18 encoder with two
coordinate channels (x, y in [-1, 1]) appended to its input (CoordConv), then mbrig's own CLI, eager
graph. Usage: python coord_exp.py train|eval <mbrig args>."""
import sys

import torch
import torch.nn.functional as F
from torch import nn

from mbrig.train import networks


def _coords(x):
    b, _, h, w = x.shape
    ys = torch.linspace(-1, 1, h, dtype=x.dtype, device=x.device).view(1, 1, h, 1).expand(b, 1, h, w)
    xs = torch.linspace(-1, 1, w, dtype=x.dtype, device=x.device).view(1, 1, 1, w).expand(b, 1, h, w)
    return torch.cat([x, xs, ys], 1)


orig_init = networks.ResNet18Encoder.__init__


def init(self):
    orig_init(self)
    self.conv1 = nn.Conv2d(5, 64, 7, stride=2, padding=3, bias=False)
    nn.init.kaiming_normal_(self.conv1.weight, mode="fan_out", nonlinearity="relu")


def forward(self, x):
    networks.check_image_input(x, self.input_multiple, "ResNet-18 encoder")
    x = F.relu(self.bn1(self.conv1(_coords(x))), inplace=True)
    feats = [x]
    x = self.maxpool(x)
    for stage in self.stages:
        x = stage(x)
        feats.append(x)
    return feats


networks.ResNet18Encoder.__init__ = init
networks.ResNet18Encoder.forward = forward
import mbrig.train.fast_inference as _fi  # noqa: E402
_fi.fast_inference_net = lambda m: m  # the packed graph knows 3 input channels only
from mbrig.tools.cli import main  # noqa: E402

sys.exit(main(sys.argv[1:]))
