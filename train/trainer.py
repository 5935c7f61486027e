"""The training loop: data, model, Adam with the step schedule, logs, atomic checkpoints, exact
resume, NaN guard, AMP / channels_last, DDP under torchrun.

Python API::

    from mbrig.train.trainer import train, resume
    summary = train(cfg, ["SESSION_A", "SESSION_B"], "runs/multi")     # -> RunSummary
    summary = resume("runs/multi")                                       # continue where it stopped

A run folder holds train_config.json, split.json (the scenes of each split), log.csv, val.csv,
samples/epoch_NNN.png, last.pt (everything to resume, rewritten atomically at every epoch end and
every ``checkpoint_every_steps``), model.pt (when training finishes: the weights eval, predict and
export use, without the training-only decoders; see :mod:`mbrig.train.checkpoint`) and
summary.json. Resuming reloads model, optimiser, scheduler, scaler and RNG states, replays the same
sampling order of the interrupted epoch and skips its finished steps, so a resumed run follows the
uninterrupted one step for step (bit for bit on CPU with the same thread count).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import os
import signal
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import DataLoader, DistributedSampler

from mbrig.fileio import atomic_write_json
from mbrig.train import data as D
from mbrig.train.checkpoint import (capture_rng_state, inference_state_dict, read_checkpoint, restore_rng_state,
                                    save_checkpoint)
from mbrig.train.distributed import DistInfo, all_reduce_mean, barrier, broadcast_flag, distributed_context
from mbrig.train.errors import CheckpointError, DatasetError, TrainError, TrainingDiverged
from mbrig.train.rig_config import config_for_data, head_ranges_for_rig, rig_meta_for_checkpoint
from mbrig.train.runlog import CsvLog, TensorBoardLog, disparity_picture, truncate_csv_after_step
from mbrig.train.train_config import TrainConfig, step_lr_factor

__all__ = ["RunSummary", "train", "resume", "config_for_data", "head_ranges_for_rig", "rig_meta_for_checkpoint",
           "StepSchedule"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RunSummary:
    """What a call to :func:`train` did. status: "finished", "stopped" (max_steps) or "interrupted"
    (Ctrl-C / SIGTERM: a checkpoint was written); images_per_s and data_share (fraction of step
    time spent waiting for data) are over the training steps of this call except its first
    (warm-up), without validation and checkpoints; images_seen counts every process's samples."""

    out_dir: Path
    status: str
    epochs_done: int
    steps: int
    total_steps: int
    images_seen: int
    last_loss: float | None
    val_loss: float | None
    checkpoint: Path
    model_path: Path | None
    seconds: float
    images_per_s: float
    data_share: float
    rig: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(self).items()}


class StepSchedule:
    """LambdaLR factor: 1, then halved at 3/5 and quartered at 4/5 of all steps (picklable state)."""

    def __init__(self, total_steps: int, milestones: Sequence[float], factors: Sequence[float]) -> None:
        self.total_steps = int(total_steps)
        self.milestones = [float(m) for m in milestones]
        self.factors = [float(f) for f in factors]

    def __call__(self, step: int) -> float:
        return step_lr_factor(step, self.total_steps, self.milestones, self.factors)


@contextlib.contextmanager
def _stop_on_signals() -> Iterator[list[bool]]:
    """First SIGINT/SIGTERM sets a flag (the loop checkpoints and stops after the step); a second
    SIGINT raises KeyboardInterrupt. Only in the main thread; elsewhere the flag never rises."""
    flag = [False]
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return

    owner = os.getpid()

    def handler(signum: int, frame: Any) -> None:
        if os.getpid() != owner:  # a forked DataLoader worker: the main process decides
            return
        if flag[0] and signum == signal.SIGINT:
            raise KeyboardInterrupt
        flag[0] = True
        log.warning("stopping after this step (signal %d); press Ctrl-C again to abort without saving", signum)

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield flag
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def _scenes(data_dirs: Sequence[str | Path]) -> list[D.SceneRef]:
    if not data_dirs:
        raise DatasetError("no data: give one or more rectified SESSION folders with --data")
    scenes: list[D.SceneRef] = []
    seen: dict[str, Path] = {}
    for d in data_dirs:
        d = Path(d).resolve()
        if d.name in seen and seen[d.name] != d:
            raise DatasetError(f"two sessions are named {d.name!r} ({seen[d.name]} and {d}); rename one")
        seen[d.name] = d
        scenes.extend(D.discover_scenes(d))
    return scenes


def _batches(sampler: DistributedSampler, batch_size: int, skip: int) -> list[list[int]]:
    idx = list(sampler)
    batches = [idx[i:i + batch_size] for i in range(0, len(idx), batch_size)]
    return batches[skip:]


def _all_finite(model: torch.nn.Module) -> bool:
    return bool(torch.stack([p.detach().isfinite().all() for p in model.parameters()]).all())


def _unwrap(model: torch.nn.Module) -> torch.nn.Module:
    return model.module if isinstance(model, torch.nn.parallel.DistributedDataParallel) else model


def _to_device(batch: dict[str, Any], device: torch.device, channels_last: bool) -> dict[str, Any]:
    out = {}
    for k, v in batch.items():
        if isinstance(v, torch.Tensor):
            v = v.to(device, non_blocking=True)
            if channels_last and v.ndim == 4:
                v = v.contiguous(memory_format=torch.channels_last)
        out[k] = v
    return out


def resume(run_dir: str | Path, data_dirs: Sequence[str | Path] | None = None, *, max_steps: int | None = None,
           progress: bool = True, allow_data_change: bool = False) -> RunSummary:
    """Continue the run in ``run_dir`` from its last.pt, with its saved config and split.

    ``data_dirs`` default to the sessions the run was started with.
    """
    run_dir = Path(run_dir)
    ckpt = read_checkpoint(run_dir / "last.pt") if (run_dir / "last.pt").is_file() else None
    if ckpt is None:
        raise CheckpointError(f"{run_dir}: no last.pt to resume from; start the run with `mbrig train --out {run_dir}`")
    cfg = TrainConfig.from_dict(ckpt["config"])
    dirs = list(data_dirs) if data_dirs else list(ckpt.get("data", {}).get("sessions", []))
    return train(cfg, dirs, run_dir, resume=True, max_steps=max_steps, progress=progress,
                 allow_data_change=allow_data_change)


def train(cfg: TrainConfig, data_dirs: Sequence[str | Path], out_dir: str | Path, *, resume: bool = False,
          split_file: str | Path | None = None, max_steps: int | None = None, progress: bool = True,
          allow_data_change: bool = False) -> RunSummary:
    """Train ``cfg`` on the rectified sessions ``data_dirs``, writing the run to ``out_dir``.

    resume: continue from ``out_dir/last.pt`` (config and split are the saved ones; ``cfg`` must
    equal the saved config); split_file: a JSON split (else the seeded split of ``cfg.data``);
    max_steps: stop (with a checkpoint) after this many optimiser steps in total.
    Raises TrainingDiverged when the loss becomes NaN/inf (last.pt is left as it was).
    """
    out = Path(out_dir)
    ckpt = None
    if resume:
        ckpt = read_checkpoint(out / "last.pt")
        saved = TrainConfig.from_dict(ckpt["config"])
        if saved != cfg:
            raise CheckpointError(f"{out}/last.pt was trained with another config; resume without changing settings")
        split_file = out / "split.json"
        if not split_file.is_file():
            raise CheckpointError(f"{split_file}: missing; the run cannot resume with the same scenes")
    elif (out / "last.pt").exists():
        raise TrainError(f"{out} already holds a run (last.pt); resume it with --resume {out} or choose another --out")
    multiple = cfg.model.input_multiple
    if cfg.data.height % multiple or cfg.data.width % multiple:
        raise TrainError(f"training size {cfg.data.height}x{cfg.data.width} (HxW): both sides must be divisible by "
                         f"{multiple} for the {cfg.model.encoder} encoder, e.g. --size 256x512")

    threads_before, cudnn_benchmark_before = torch.get_num_threads(), torch.backends.cudnn.benchmark
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    try:
        with distributed_context(cfg.device) as info:
            return _train(cfg, data_dirs, out, info, ckpt, split_file, max_steps, progress, allow_data_change)
    finally:  # the Python API leaves the caller's process settings as it found them
        torch.set_num_threads(threads_before)
        torch.backends.cudnn.benchmark = cudnn_benchmark_before


def _train(cfg: TrainConfig, data_dirs: Sequence[str | Path], out: Path, info: DistInfo,
           ckpt: dict[str, Any] | None, split_file: str | Path | None, max_steps: int | None,
           progress: bool, allow_data_change: bool) -> RunSummary:
    from mbrig.train.losses import MULTI_LOG_KEYS, SINGLE_LOG_KEYS, compute_loss
    from mbrig.train.models import build_model

    t_start = time.perf_counter()
    device = info.device
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True  # fixed input size: let cuDNN pick the fastest kernels
    amp = cfg.amp and device.type == "cuda"
    if cfg.amp and not amp:
        log.warning("--amp needs CUDA; training in float32 on %s", device)
    scenes = _scenes(data_dirs)
    split = D.resolve_split(scenes, split_file, cfg.data.split_seed, cfg.data.val_fraction, cfg.data.test_fraction)
    used = [s for name in D.SPLITS for s in split[name]]
    fingerprint = D.data_fingerprint(used)
    if ckpt is not None and ckpt.get("data", {}).get("fingerprint") != fingerprint and not allow_data_change:
        raise CheckpointError(f"{out}: the data differ from those the run was trained on (fingerprint); "
                              "give the same --data, or --allow-data-change")
    rig = D.combine_rig_info([D.read_rig_info(Path(d)) for d in data_dirs])
    if rig.baseline_ratio is not None and abs(rig.baseline_ratio - cfg.model.baseline_ratio) > 0.02 * rig.baseline_ratio:
        log.warning("the model's baseline ratio %.3f differs from the data's %.3f (%s)", cfg.model.baseline_ratio,
                    rig.baseline_ratio, rig.source)
    rig_meta = rig_meta_for_checkpoint(rig, cfg)
    data_meta = {"fingerprint": fingerprint, "sessions": [str(Path(d).resolve()) for d in data_dirs],
                 **{f"n_{k}": len(v) for k, v in split.items()}}
    if info.is_main:
        out.mkdir(parents=True, exist_ok=True)
        if ckpt is None:
            for stale in ("log.csv", "val.csv"):  # from a start killed before its first checkpoint
                (out / stale).unlink(missing_ok=True)
            D.write_split(out / "split.json", split)
            atomic_write_json(out / "train_config.json", cfg.to_dict())
    barrier(info)

    train_ds = D.TripletDataset.from_config(split["train"], cfg.data, augment=True, seed=cfg.seed)
    val_ds = D.TripletDataset.from_config(split["val"], cfg.data, augment=False, seed=cfg.seed) if split["val"] else None
    sample_ds = val_ds or D.TripletDataset.from_config(split["train"][:1], cfg.data, augment=False, seed=cfg.seed)
    sampler = DistributedSampler(train_ds, num_replicas=info.world_size, rank=info.rank, shuffle=True,
                                 seed=cfg.seed, drop_last=False)
    B = cfg.optim.batch_size
    steps_per_epoch = math.ceil(len(sampler) / B)
    total_steps = cfg.optim.epochs * steps_per_epoch

    torch.manual_seed(cfg.seed)
    model = build_model(cfg.model).to(device)
    if cfg.channels_last:
        model = model.to(memory_format=torch.channels_last)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.optim.lr, betas=cfg.optim.betas, eps=cfg.optim.eps)
    schedule = StepSchedule(total_steps, cfg.optim.lr_milestones, cfg.optim.lr_factors)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, schedule)
    scaler = torch.amp.GradScaler("cuda", enabled=amp)
    epoch, step_in_epoch, step, images_seen = 0, 0, 0, 0
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        if ckpt.get("scaler"):
            scaler.load_state_dict(ckpt["scaler"])
        restore_rng_state(ckpt["rng"])
        epoch, step_in_epoch, step = int(ckpt["epoch"]), int(ckpt["step_in_epoch"]), int(ckpt["step"])
        images_seen = int(ckpt.get("images_seen", 0))
        if int(ckpt.get("total_steps", total_steps)) != total_steps:
            raise CheckpointError(f"{out}: the number of steps per epoch changed (different data?); cannot resume exactly")
        if info.is_main:
            for name in ("log.csv", "val.csv"):
                truncate_csv_after_step(out / name, step)
        log.info("resuming %s at epoch %d, step %d of %d", out, epoch + 1, step, total_steps)
    net: torch.nn.Module = model
    if info.distributed:
        net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None)

    loss_keys = list(MULTI_LOG_KEYS if cfg.model.kind == "multi" else SINGLE_LOG_KEYS)
    csv_log = CsvLog(out / "log.csv", ["epoch", "step", "learning_rate", *loss_keys, "images_per_s", "data_share"]) if info.is_main else None
    val_log = CsvLog(out / "val.csv", ["epoch", "step", "val_loss"]) if info.is_main else None
    tb = TensorBoardLog(out / "tensorboard") if info.is_main else None

    def checkpoint(last_loss: float | None) -> None:
        if not _all_finite(model):
            raise TrainingDiverged(f"the weights became NaN/inf at step {step}; {out / 'last.pt'} keeps the last good state")
        failure: OSError | None = None
        if info.is_main:
            try:
                save_checkpoint(out / "last.pt", {
                    "kind": "train", "config": cfg.to_dict(), "model": model.state_dict(),
                    "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
                    "scaler": scaler.state_dict() if amp else {}, "rng": capture_rng_state(),
                    "epoch": epoch, "step": step, "step_in_epoch": step_in_epoch, "total_steps": total_steps,
                    "images_seen": images_seen, "loss": last_loss, "rig": rig_meta, "data": data_meta})
            except OSError as exc:
                failure = exc
        if broadcast_flag(failure is not None, info):  # also the barrier: no process waits forever
            raise CheckpointError(f"{out / 'last.pt'}: the checkpoint could not be written ({failure or 'on rank 0'}); "
                                  "free disk space or fix permissions, then --resume (the previous last.pt is intact)")

    status = "finished"
    last_loss: float | None = None
    val_loss: float | None = None
    wait_s, busy_s, timed_images, steps_here = 0.0, 0.0, 0, 0
    win: dict[str, float] = {}
    win_n, win_t0, win_imgs, win_wait = 0, time.perf_counter(), 0, 0.0
    if max_steps is not None and step >= max_steps:
        status = "stopped"
    with _stop_on_signals() as stop_flag, contextlib.ExitStack() as stack:
        if tb is not None:
            stack.enter_context(tb)
        while epoch < cfg.optim.epochs and status == "finished":
            sampler.set_epoch(epoch)
            train_ds.epoch = epoch
            batches = _batches(sampler, B, step_in_epoch)
            loader = DataLoader(train_ds, batch_sampler=batches, num_workers=cfg.data.workers,
                                pin_memory=device.type == "cuda", persistent_workers=False)
            bar = None
            if progress and info.is_main:
                from tqdm import tqdm

                bar = stack.enter_context(tqdm(total=steps_per_epoch, initial=step_in_epoch, unit="step",
                                               desc=f"epoch {epoch + 1}/{cfg.optim.epochs}", dynamic_ncols=True))
            net.train()
            it = iter(loader)
            while True:
                t0 = time.perf_counter()
                try:
                    batch = next(it)
                except StopIteration:
                    break
                t1 = time.perf_counter()
                batch = _to_device(batch, device, cfg.channels_last)
                with torch.autocast(device.type, enabled=amp):
                    outputs = net(batch["L"])
                # NaN disparities warp to NaN pixels (mbrig.train.warp), so they give a NaN loss below
                loss, logs = compute_loss(cfg.model, cfg.loss, outputs, batch)
                reduced = all_reduce_mean(torch.stack([loss.detach().float(),
                                                       torch.tensor(float(stop_flag[0]), device=device)]), info)
                mean_loss = float(reduced[0])
                if not math.isfinite(mean_loss):
                    raise TrainingDiverged(
                        f"loss became {mean_loss} at epoch {epoch + 1}, step {step + 1}; {out / 'last.pt'} keeps the "
                        "last good checkpoint (try a lower --lr, or check the data)")
                lr_used = optimizer.param_groups[0]["lr"]
                optimizer.zero_grad(set_to_none=True)
                scaler.scale(loss).backward()
                scaler.step(optimizer)
                scaler.update()
                scheduler.step()
                if device.type == "cuda":
                    torch.cuda.synchronize(device)
                t2 = time.perf_counter()
                step += 1
                step_in_epoch += 1
                n_img = len(batch["L"]) * info.world_size
                images_seen += n_img
                steps_here += 1
                if steps_here > 1:  # the first step of a call warms up (workers, allocator): not timed
                    wait_s += t1 - t0
                    busy_s += t2 - t0
                    timed_images += n_img
                last_loss = mean_loss
                logs["loss"] = mean_loss
                for k in loss_keys:
                    win[k] = win.get(k, 0.0) + float(logs.get(k, float("nan")))
                win_n += 1
                win_imgs += n_img
                win_wait += t1 - t0
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(loss=f"{mean_loss:.4f}", refresh=False)
                if info.is_main and (step % cfg.log_every_steps == 0 or step_in_epoch == steps_per_epoch):
                    dt = time.perf_counter() - win_t0
                    row = {"epoch": epoch, "step": step, "learning_rate": lr_used,
                           **{k: v / win_n for k, v in win.items()},
                           "images_per_s": win_imgs / dt if dt > 0 else float("nan"),
                           "data_share": win_wait / dt if dt > 0 else float("nan")}
                    csv_log.append(row)
                    tb.scalars(step, {k: float(v) for k, v in row.items() if k not in ("epoch", "step")})
                    win, win_n, win_imgs, win_wait, win_t0 = {}, 0, 0, 0.0, time.perf_counter()
                stop_now = bool(reduced[1] > 0)
                if stop_now or (max_steps is not None and step >= max_steps):
                    status = "interrupted" if stop_now else "stopped"
                    if step_in_epoch == steps_per_epoch:
                        epoch, step_in_epoch = epoch + 1, 0
                    checkpoint(last_loss)
                    break
                if (cfg.checkpoint_every_steps and step % cfg.checkpoint_every_steps == 0
                        and step_in_epoch < steps_per_epoch):
                    checkpoint(last_loss)
            if bar is not None:
                bar.close()
            del it, loader
            if status != "finished":
                break
            # End of epoch: validation, a sample picture, a checkpoint.
            epoch, step_in_epoch = epoch + 1, 0
            val_loss = _validate(net, val_ds, cfg, info, compute_loss) if val_ds is not None else None
            if info.is_main:
                if val_loss is not None:
                    val_log.append({"epoch": epoch - 1, "step": step, "val_loss": val_loss})
                    tb.scalars(step, {"val_loss": val_loss}, prefix="val")
                _sample_picture(model, sample_ds, cfg, device, out / "samples" / f"epoch_{epoch:03d}.png")
            checkpoint(last_loss)

    model_path = None
    if status == "finished" and info.is_main:
        model_path = out / "model.pt"
        save_checkpoint(model_path, {"kind": "model", "config": cfg.to_dict(), "weights": "inference",
                                     "model": inference_state_dict(model.state_dict(), cfg.model.kind),
                                     "epoch": epoch, "step": step, "step_in_epoch": 0, "total_steps": total_steps,
                                     "images_seen": images_seen, "loss": last_loss, "val_loss": val_loss,
                                     "rig": rig_meta, "data": data_meta})
    seconds = time.perf_counter() - t_start
    summary = RunSummary(out, status, epoch, step, total_steps, images_seen, last_loss, val_loss, out / "last.pt",
                         model_path, seconds, timed_images / busy_s if busy_s > 0 else 0.0,
                         wait_s / busy_s if busy_s > 0 else 0.0, rig_meta)
    if info.is_main:
        atomic_write_json(out / "summary.json", summary.to_dict())
    barrier(info)
    return summary


@torch.no_grad()
def _validate(net: torch.nn.Module, val_ds: D.TripletDataset, cfg: TrainConfig, info: DistInfo, compute_loss) -> float:
    """Mean loss over the val split (sharded over processes, no augmentation)."""
    model = _unwrap(net)
    model.eval()
    sampler = DistributedSampler(val_ds, num_replicas=info.world_size, rank=info.rank, shuffle=False)
    loader = DataLoader(val_ds, batch_size=cfg.optim.batch_size, sampler=sampler, num_workers=cfg.data.workers)
    total = torch.zeros(2, device=info.device)
    for batch in loader:
        batch = _to_device(batch, info.device, cfg.channels_last)
        with torch.autocast(info.device.type, enabled=cfg.amp and info.device.type == "cuda"):
            outputs = model(batch["L"])
        loss, _ = compute_loss(cfg.model, cfg.loss, outputs, batch)
        total += torch.stack([loss.detach().float() * len(batch["L"]), torch.tensor(float(len(batch["L"])), device=info.device)])
    model.train()
    if info.distributed:
        import torch.distributed as dist

        dist.all_reduce(total)
    return float(total[0] / total[1]) if total[1] > 0 else float("nan")


@torch.no_grad()
def _sample_picture(model: torch.nn.Module, ds: D.TripletDataset, cfg: TrainConfig, device: torch.device,
                    path: Path) -> None:
    model.eval()
    item = ds[0]
    L = item["L"][None].to(device)
    disp = model.infer(L)[0, 0].float().cpu().numpy()
    model.train()
    max_disp = cfg.model.max_disp_wide if cfg.model.kind == "multi" else cfg.model.single_max_disp
    disparity_picture(item["L"].permute(1, 2, 0).numpy(), disp, max_disp, path)
