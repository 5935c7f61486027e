"""The whole configuration of a training run: data, optimiser, model and loss, frozen.

A :class:`TrainConfig` is built once (from the command line or by a caller), saved whole in every
checkpoint and in ``RUN/train_config.json``, and never mutated: a resumed run reads it back from the
checkpoint. ``ModelConfig`` and ``LossConfig`` come from :mod:`mbrig.train.config`.

Defaults follow the official MultiBaselineDepth code (a modified Monodepth): 256x512 input, batch 8,
Adam with lr 1e-4, the learning rate halved at 3/5 and quartered at 4/5 of all steps, colour
augmentation with probability 0.5 (gamma 0.8-1.2, brightness 0.5-2, per-channel colour 0.8-1.2), no
flips, and 100 epochs (the code's default; the paper trained 70).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

from mbrig.train.config import DictConfig, LossConfig, ModelConfig
from mbrig.train.errors import TrainError
from mbrig.train.recipe import Recipe

__all__ = ["DataConfig", "OptimConfig", "TrainConfig", "lr_factor", "step_lr_factor"]


def _pair(value: Any, name: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise TrainError(f"{name} must be two numbers (low, high), got {value!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)) or lo <= 0 or hi < lo:
        raise TrainError(f"{name} must satisfy 0 < low <= high, got ({lo}, {hi})")
    return lo, hi


@dataclass(frozen=True)
class DataConfig(DictConfig):
    """What the network sees.

    height, width: training input size in px (for the VGG encoder both divisible by 128);
    color_aug_prob: probability of colour augmentation per sample (the same draw for L, R1, R2);
    gamma_range, brightness_range, color_range: uniform ranges of the augmentation factors;
    workers: DataLoader worker processes decoding PNGs (0 = in the training process);
    split_seed, val_fraction, test_fraction: the automatic by-scene split when no split file is given.
    """

    CONFIG_NAME: ClassVar[str] = "data config"

    height: int = 256
    width: int = 512
    color_aug_prob: float = 0.5
    gamma_range: tuple[float, float] = (0.8, 1.2)
    brightness_range: tuple[float, float] = (0.5, 2.0)
    color_range: tuple[float, float] = (0.8, 1.2)
    workers: int = 2
    split_seed: int = 0
    val_fraction: float = 0.1
    test_fraction: float = 0.1

    def __post_init__(self) -> None:
        if int(self.height) < 8 or int(self.width) < 8:
            raise TrainError(f"training size {self.height}x{self.width} is too small (HxW, px)")
        if not 0.0 <= self.color_aug_prob <= 1.0:
            raise TrainError(f"color_aug_prob must be in [0, 1], got {self.color_aug_prob}", field="color_aug_prob")
        object.__setattr__(self, "gamma_range", _pair(self.gamma_range, "gamma_range"))
        object.__setattr__(self, "brightness_range", _pair(self.brightness_range, "brightness_range"))
        object.__setattr__(self, "color_range", _pair(self.color_range, "color_range"))
        if self.workers < 0:
            raise TrainError(f"workers must be >= 0, got {self.workers}", field="workers")
        if not (0 <= self.val_fraction < 1 and 0 <= self.test_fraction < 1
                and self.val_fraction + self.test_fraction < 1):
            bad = "val_fraction" if not 0 <= self.val_fraction < 1 else "test_fraction"
            raise TrainError(
                f"val_fraction {self.val_fraction} and test_fraction {self.test_fraction} must be in [0, 1) "
                "and leave scenes for training", field=bad)


@dataclass(frozen=True)
class OptimConfig(DictConfig):
    """Adam and the step schedule.

    lr: base learning rate; the factor is 1 before ``lr_milestones[0]`` of all steps, then
    ``lr_factors[0]``, then ``lr_factors[1]`` after ``lr_milestones[1]`` (Monodepth: 3/5, 4/5 and
    1/2, 1/4 of the base rate). batch_size is per process (under torchrun the global batch is
    batch_size x world size).
    """

    CONFIG_NAME: ClassVar[str] = "optim config"

    epochs: int = 100
    batch_size: int = 8
    lr: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8
    lr_milestones: tuple[float, float] = (0.6, 0.8)
    lr_factors: tuple[float, float] = (0.5, 0.25)

    def __post_init__(self) -> None:
        if self.epochs < 1:
            raise TrainError(f"epochs must be >= 1, got {self.epochs}", field="epochs")
        if self.batch_size < 1:
            raise TrainError(f"batch size must be >= 1, got {self.batch_size}", field="batch_size")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise TrainError(f"learning rate must be a positive finite number, got {self.lr}", field="lr")
        object.__setattr__(self, "betas", tuple(float(b) for b in self.betas))
        object.__setattr__(self, "lr_milestones", tuple(float(m) for m in self.lr_milestones))
        object.__setattr__(self, "lr_factors", tuple(float(f) for f in self.lr_factors))
        m0, m1 = self.lr_milestones
        if not 0 < m0 <= m1 <= 1:
            raise TrainError(f"lr_milestones must satisfy 0 < m0 <= m1 <= 1, got {self.lr_milestones}")


def lr_factor(step: int, total_steps: int, optim: OptimConfig) -> float:
    """The learning-rate factor at ``step`` (0-based) of ``total_steps``: 1, then the two factors."""
    return step_lr_factor(step, total_steps, optim.lr_milestones, optim.lr_factors)


def step_lr_factor(step: int, total_steps: int, milestones: Sequence[float], factors: Sequence[float]) -> float:
    """:func:`lr_factor` from the milestones and factors themselves (the trainer's per-step schedule)."""
    if step < milestones[0] * total_steps:
        return 1.0
    if step < milestones[1] * total_steps:
        return factors[0]
    return factors[1]


@dataclass(frozen=True)
class TrainConfig(DictConfig):
    """One training run, whole. Saved in every checkpoint; ``to_dict``/``from_dict`` round-trip it
    (through :func:`mbrig.train.config.config_from_dict`, the one config reader: missing keys take
    the defaults, unknown keys and values of the wrong kind are a ConfigError, a TrainError).

    seed: seeds the model initialisation, the sampling order and the augmentation draws;
    device: "auto" (CUDA when present, else CPU), "cpu", "cuda" or "cuda:N";
    amp: mixed precision (CUDA only; ignored with a warning on CPU); channels_last: memory format;
    checkpoint_every_steps: also checkpoint every N steps inside an epoch (0: at epoch ends only);
    log_every_steps: CSV/TensorBoard row every N steps; threads: torch CPU threads (0: torch's choice);
    recipe: :class:`mbrig.train.recipe.Recipe` switches (default: the paper's recipe; ``--recipe fast``).
    """

    CONFIG_NAME: ClassVar[str] = "training config"
    RETIRED_KEYS: ClassVar[dict[str, str]] = {
        "graph": "which implementation of the training step ran (fast or plain, the same loss and gradients to "
                 "float rounding); there is one since 2026-12-25 (docs/training.md, 'The training step')",
    }

    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    recipe: Recipe = field(default_factory=Recipe)
    seed: int = 0
    device: str = "auto"
    amp: bool = False
    channels_last: bool = False
    checkpoint_every_steps: int = 0
    log_every_steps: int = 10
    threads: int = 0

    def __post_init__(self) -> None:
        if self.checkpoint_every_steps < 0:
            raise TrainError(f"checkpoint_every_steps must be >= 0 (0: at epoch ends only), got "
                             f"{self.checkpoint_every_steps}", field="checkpoint_every_steps")
        if self.log_every_steps < 1:
            raise TrainError(f"log_every_steps must be >= 1, got {self.log_every_steps}", field="log_every_steps")
        if self.threads < 0:
            raise TrainError(f"threads must be >= 0, got {self.threads}", field="threads")
        levels = self.loss.num_scales - 1 + self.recipe.coarse_scales
        if self.recipe.coarse_scales and min(self.data.height, self.data.width) // 2**levels < 2:
            raise TrainError(f"recipe coarse_scales {self.recipe.coarse_scales}: at {self.data.height}x{self.data.width} "
                             f"the pyramid's level {levels} would be under 2 px; use fewer coarse scales or a larger size")
