"""The state of a training run and its checkpoints: what :mod:`mbrig.train.trainer` carries from
step to step, the one builder of the checkpoint payload, and saving / loading that state.

A :class:`TrainState` holds the model, Adam, the step schedule, the AMP grad scaler and the
counters (epoch, step in epoch, step, images seen, last and val losses). :func:`new_state` builds
it from a config (seeded, so two runs start from the same weights); :func:`checkpoint_payload`
is the only code that lays out a checkpoint dict (``last.pt`` of kind "train" and ``model.pt``
of kind "model", see :mod:`mbrig.train.checkpoint`); :func:`save_state` writes last.pt (rank 0,
atomically, every process learns whether it worked) and :func:`load_state` puts a read last.pt
back into a state, RNG states included, so a resumed run goes on bit for bit.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from mbrig.formats.run import LAST_FILE
from mbrig.train.checkpoint import capture_rng_state, inference_state_dict, restore_rng_state, save_checkpoint
from mbrig.train.distributed import DistInfo, broadcast_flag
from mbrig.train.errors import CheckpointError, TrainingDiverged
from mbrig.train.models import build_model
from mbrig.train.recipe import RecipeSchedule, init_heads
from mbrig.train.train_config import TrainConfig, step_lr_factor

__all__ = ["StepSchedule", "TrainState", "new_state", "checkpoint_payload", "save_state", "load_state"]

log = logging.getLogger(__name__)


class StepSchedule:
    """LambdaLR factor: 1, then halved at 3/5 and quartered at 4/5 of all steps (picklable state)."""

    def __init__(self, total_steps: int, milestones: Sequence[float], factors: Sequence[float]) -> None:
        self.total_steps = int(total_steps)
        self.milestones = [float(m) for m in milestones]
        self.factors = [float(f) for f in factors]

    def __call__(self, step: int) -> float:
        return step_lr_factor(step, self.total_steps, self.milestones, self.factors)


@dataclass
class TrainState:
    """Everything a run changes as it trains (the config, data and rig stay fixed).

    epoch and step_in_epoch say where training goes on (an epoch just finished has
    step_in_epoch 0 and the next epoch's number); step counts optimiser steps in all;
    images_seen counts every process's samples; rng: the RNG states of the last load or save;
    seconds_before: the wall-clock seconds of the earlier calls that trained the run, up to the
    checkpoint this call resumed from (None: that checkpoint was written before mbrig recorded
    them); call_start: this call's start (``time.perf_counter``).
    """

    model: torch.nn.Module
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LambdaLR
    scaler: torch.amp.GradScaler
    amp: bool = False
    total_steps: int = 0
    epoch: int = 0
    step_in_epoch: int = 0
    step: int = 0
    images_seen: int = 0
    last_loss: float | None = None
    val_loss: float | None = None
    rng: dict[str, Any] | None = None
    seconds_before: float | None = 0.0
    call_start: float = field(default_factory=time.perf_counter)

    def seconds_total(self) -> float | None:
        """Seconds of every call that trained the run, this one to now; None when unknown."""
        if self.seconds_before is None:
            return None
        return self.seconds_before + (time.perf_counter() - self.call_start)


def new_state(cfg: TrainConfig, total_steps: int, device: torch.device, rig: Any = None) -> TrainState:
    """A fresh state: torch seeded with ``cfg.seed``, the model built on ``device`` (channels_last
    when asked; its heads started where ``cfg.recipe`` says, from ``rig``'s focal length and
    baselines, a :class:`~mbrig.train.geometry.RigInfo`), Adam and the step schedule over
    ``total_steps`` (with the recipe's warm-up, rate multiplier and decay); AMP only on CUDA."""

    amp = cfg.amp and device.type == "cuda"
    torch.manual_seed(cfg.seed)
    model = build_model(cfg.model)
    if rig is not None and rig.focal_px and rig.rect_size:
        init_heads(model, cfg.recipe, rig.focal_px / rig.rect_size[0], rig.baselines_mm)
    model = model.to(device)
    if cfg.channels_last:
        model = model.to(memory_format=torch.channels_last)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.optim.lr, betas=cfg.optim.betas, eps=cfg.optim.eps)
    schedule: Any = StepSchedule(total_steps, cfg.optim.lr_milestones, cfg.optim.lr_factors)
    if cfg.recipe.warmup_steps or cfg.recipe.lr_mult != 1.0 or cfg.recipe.lr_decay != "step":
        schedule = RecipeSchedule(total_steps, cfg.optim.lr_milestones, cfg.optim.lr_factors,
                                  cfg.recipe.warmup_steps, cfg.recipe.lr_mult, cfg.recipe.lr_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, schedule)
    scaler = torch.amp.GradScaler("cuda", enabled=amp)
    return TrainState(model, optimizer, scheduler, scaler, amp=amp, total_steps=int(total_steps))


def checkpoint_payload(cfg: TrainConfig, state: TrainState, rig_meta: dict[str, Any], data_meta: dict[str, Any],
                       kind: str = "train") -> dict[str, Any]:
    """The checkpoint dict of ``state``: kind "train" (last.pt: everything to resume, the RNG states
    captured now) or "model" (model.pt: the inference weights, the val loss, no optimiser)."""
    if kind not in ("train", "model"):
        raise ValueError(f"checkpoint kind {kind!r}: use 'train' or 'model'")
    common = {"epoch": state.epoch, "step": state.step,
              "step_in_epoch": state.step_in_epoch if kind == "train" else 0,
              "total_steps": state.total_steps, "images_seen": state.images_seen, "loss": state.last_loss,
              "train_seconds": state.seconds_total()}
    if kind == "model":
        return {"kind": "model", "config": cfg.to_dict(), "weights": "inference",
                "model": inference_state_dict(state.model.state_dict(), cfg.model.kind),
                **common, "val_loss": state.val_loss, "rig": rig_meta, "data": data_meta}
    state.rng = capture_rng_state()
    return {"kind": "train", "config": cfg.to_dict(), "model": state.model.state_dict(),
            "optimizer": state.optimizer.state_dict(), "scheduler": state.scheduler.state_dict(),
            "scaler": state.scaler.state_dict() if state.amp else {}, "rng": state.rng,
            **common, "rig": rig_meta, "data": data_meta}


def _all_finite(model: torch.nn.Module) -> bool:
    return bool(torch.stack([p.detach().isfinite().all() for p in model.parameters()]).all())


def save_state(path: str | Path, cfg: TrainConfig, state: TrainState, rig_meta: dict[str, Any],
               data_meta: dict[str, Any], info: DistInfo) -> None:
    """Write ``state`` to ``path`` (last.pt) on rank 0, atomically; every process takes part.

    Raises TrainingDiverged (and writes nothing) when a weight is NaN/inf, CheckpointError on
    every process when rank 0 could not write (the previous file is intact).
    """
    path = Path(path)
    if not _all_finite(state.model):
        raise TrainingDiverged(f"the weights became NaN/inf at step {state.step}; {path} keeps the last good state")
    failure: OSError | None = None
    if info.is_main:
        try:
            save_checkpoint(path, checkpoint_payload(cfg, state, rig_meta, data_meta, kind="train"))
        except OSError as exc:
            failure = exc
    if broadcast_flag(failure is not None, info):  # also the barrier: no process waits forever
        raise CheckpointError(f"{path}: the checkpoint could not be written ({failure or 'on rank 0'}); "
                              "free disk space or fix permissions, then --resume (the previous last.pt is intact)")


def load_state(state: TrainState, ckpt: dict[str, Any]) -> TrainState:
    """Put the read last.pt ``ckpt`` back into ``state`` (weights, optimiser, schedule, scaler,
    RNG states, counters; the losses are this call's, so they stay unset). Raises CheckpointError when its step count differs from the state's."""
    total = int(ckpt.get("total_steps", state.total_steps))
    if total != state.total_steps:
        raise CheckpointError(f"{Path(ckpt.get('path', LAST_FILE)).parent}: the number of steps per epoch changed "
                              "(different data?); cannot resume exactly")
    state.model.load_state_dict(ckpt["model"])
    state.optimizer.load_state_dict(ckpt["optimizer"])
    state.scheduler.load_state_dict(ckpt["scheduler"])
    if ckpt.get("scaler"):
        state.scaler.load_state_dict(ckpt["scaler"])
    restore_rng_state(ckpt["rng"])
    state.rng = ckpt["rng"]
    state.epoch, state.step_in_epoch, state.step = int(ckpt["epoch"]), int(ckpt["step_in_epoch"]), int(ckpt["step"])
    state.images_seen = int(ckpt.get("images_seen", 0))  # last_loss stays None until a step of this call
    before = ckpt.get("train_seconds")  # (absent from a checkpoint written before it was recorded)
    state.seconds_before = None if before is None else float(before)
    return state
