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

The run in parts (each callable alone, e.g. in tests): :func:`prepare_run` reads the sessions, the
split and the rig once (:class:`RunData`); :func:`~mbrig.train.train_state.new_state` builds a
:class:`~mbrig.train.train_state.TrainState` and :func:`load_state` puts a last.pt back into it;
:func:`train_epoch` runs the steps of one epoch (or what is left of it), :func:`validate` the val
split, :func:`save_state` writes last.pt from the one payload builder
:func:`~mbrig.train.train_state.checkpoint_payload`.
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
import torch.distributed as dist
from torch.utils.data import DataLoader, DistributedSampler
from tqdm import tqdm

from mbrig.fileio import atomic_write_json, refuse_links_out, remove_stale_temps
from mbrig.formats.run import CONFIG_FILE, LAST_FILE, LOG_FILE, MODEL_FILE, SPLIT_FILE, SUMMARY_FILE, VAL_LOG_FILE
from mbrig.formats.session import SessionFolder
from mbrig.imagesize import ImageSize
from mbrig.train import data as D
from mbrig.train.checkpoint import read_checkpoint, save_checkpoint
from mbrig.train.config_for_data import rig_meta_for_checkpoint
from mbrig.train.distributed import DistInfo, all_reduce_mean, barrier, distributed_context
from mbrig.train.errors import CheckpointError, DatasetError, TrainError, TrainingDiverged
from mbrig.train.losses import compute_loss, training_loss
from mbrig.train.run_folder import (
    RUN_FILES,
    check_last_is_the_runs,
    check_new_run,
    existing_run_files,
    remove_run_files,
)
from mbrig.train.run_options import EpochControl, TrainOptions
from mbrig.train.run_summary import RunSummary, finished_summary
from mbrig.train.runlog import RunLogs, disparity_picture, truncate_csv_after_step
from mbrig.train.train_config import TrainConfig
from mbrig.train.train_state import TrainState, checkpoint_payload, load_state, new_state, save_state

__all__ = ["RunSummary", "RunData", "train", "resume", "prepare_run", "train_epoch", "train_step", "validate"]

log = logging.getLogger(__name__)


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


_SINGLE = DistInfo(0, 1, 0, torch.device("cpu"))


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
        SessionFolder(d).require_ok("train on it")  # a journal that `session check` calls NOT OK is not used
        scenes.extend(D.discover_scenes(d))
    return scenes


def _batches(sampler: DistributedSampler, batch_size: int, skip: int) -> list[list[int]]:
    idx = list(sampler)
    batches = [idx[i:i + batch_size] for i in range(0, len(idx), batch_size)]
    return batches[skip:]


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


@dataclass(frozen=True)
class RunData:
    """What a run reads once from its sessions: the split, the rig (and the checkpoints' ``rig`` and
    ``data`` entries), the datasets and the training sampler, and the step counts."""

    split: dict[str, list[D.SceneRef]]
    rig: D.RigInfo
    rig_meta: dict[str, Any]
    data_meta: dict[str, Any]
    train_ds: D.TripletDataset
    val_ds: D.TripletDataset | None
    sample_ds: D.TripletDataset
    sampler: DistributedSampler
    steps_per_epoch: int
    total_steps: int


def prepare_run(cfg: TrainConfig, data_dirs: Sequence[str | Path], info: DistInfo = _SINGLE, *,
                split_file: str | Path | None = None, rig: D.RigInfo | None = None) -> RunData:
    """Read the sessions ``data_dirs`` once: scenes, split (``split_file``, else the seeded split of
    ``cfg.data``), fingerprint, and the rig (``rig`` when the caller has read it already, as
    ``mbrig train`` does for the config); build the datasets and this process's sampler."""
    scenes = _scenes(data_dirs)
    split = D.resolve_split(scenes, split_file, cfg.data.split_seed, cfg.data.val_fraction, cfg.data.test_fraction)
    used = [s for name in D.SPLITS for s in split[name]]
    data_meta = {"fingerprint": D.data_fingerprint(used), "sessions": [str(Path(d).resolve()) for d in data_dirs],
                 **{f"n_{k}": len(v) for k, v in split.items()}}
    if rig is None:
        rig = D.combine_rig_info([D.read_rig_info(Path(d)) for d in data_dirs])
    if rig.baseline_ratio is not None and abs(rig.baseline_ratio - cfg.model.baseline_ratio) > 0.02 * rig.baseline_ratio:
        log.warning("the model's baseline ratio %.3f differs from the data's %.3f (%s)", cfg.model.baseline_ratio,
                    rig.baseline_ratio, rig.source)
    depth = cfg.model.kind == "supervised"  # the oracle trains on the ground truth
    train_ds = D.TripletDataset.from_config(split["train"], cfg.data, augment=True, seed=cfg.seed, with_depth=depth)
    val_ds = D.TripletDataset.from_config(split["val"], cfg.data, augment=False, seed=cfg.seed,
                                          with_depth=depth) if split["val"] else None
    sample_ds = val_ds or D.TripletDataset.from_config(split["train"][:1], cfg.data, augment=False, seed=cfg.seed)
    sampler = DistributedSampler(train_ds, num_replicas=info.world_size, rank=info.rank, shuffle=True,
                                 seed=cfg.seed, drop_last=False)
    steps_per_epoch = math.ceil(len(sampler) / cfg.optim.batch_size)
    return RunData(split, rig, rig_meta_for_checkpoint(rig, cfg), data_meta, train_ds, val_ds, sample_ds, sampler,
                   steps_per_epoch, cfg.optim.epochs * steps_per_epoch)


def train_step(net: torch.nn.Module, state: TrainState, batch: dict[str, Any], cfg: TrainConfig, info: DistInfo,
               stop_requested: bool = False, checkpoint_path: Path | str = LAST_FILE) -> tuple[float, dict, bool, float]:
    """One optimiser step on ``batch`` (already on the device). Returns (loss averaged over the
    processes, the loss terms, whether any process asked to stop, the learning rate used); the
    counters of ``state`` are the caller's. Raises TrainingDiverged on a NaN/inf loss."""

    device = info.device
    # NaN disparities warp to NaN pixels (mbrig.train.warp), so they give a NaN loss below
    loss, logs = training_loss(net, cfg.model, cfg.loss, batch, state.amp, recipe=cfg.recipe)
    reduced = all_reduce_mean(torch.stack([loss.detach().float(),
                                           torch.tensor(float(stop_requested), device=device)]), info)
    mean_loss = float(reduced[0])
    if not math.isfinite(mean_loss):
        raise TrainingDiverged(
            f"loss became {mean_loss} at epoch {state.epoch + 1}, step {state.step + 1}; {checkpoint_path} keeps the "
            "last good checkpoint (try a lower --lr, or check the data)")
    lr_used = state.optimizer.param_groups[0]["lr"]
    state.optimizer.zero_grad(set_to_none=True)
    state.scaler.scale(loss).backward()
    state.scaler.step(state.optimizer)
    state.scaler.update()
    state.scheduler.step()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    logs["loss"] = mean_loss
    return mean_loss, logs, bool(reduced[1] > 0), lr_used


def _progress_bar(cfg: TrainConfig, state: TrainState, steps_per_epoch: int) -> Any:
    return tqdm(total=steps_per_epoch, initial=state.step_in_epoch, unit="step",
                desc=f"epoch {state.epoch + 1}/{cfg.optim.epochs}", dynamic_ncols=True)


def train_epoch(net: torch.nn.Module, state: TrainState, run: RunData, cfg: TrainConfig, info: DistInfo = _SINGLE,
                control: EpochControl = EpochControl()) -> str:
    """The steps left in epoch ``state.epoch`` (from ``state.step_in_epoch``, in the epoch's seeded
    order). Returns "finished" (the epoch is done: ``state.epoch`` is the next one), "stopped"
    (``control.max_steps`` reached) or "interrupted" (``control.stop[0]`` rose on some process).
    With ``control.out`` (the run folder) last.pt is written every ``cfg.checkpoint_every_steps``
    and on a stop."""
    out, max_steps, progress = control.out, control.max_steps, control.progress
    logs = control.logs if control.logs is not None else RunLogs(None, cfg, info.is_main)
    stop = control.stop if control.stop is not None else [False]
    last = (out or Path()) / LAST_FILE
    run.sampler.set_epoch(state.epoch)
    run.train_ds.epoch = state.epoch
    loader = DataLoader(run.train_ds, batch_sampler=_batches(run.sampler, cfg.optim.batch_size, state.step_in_epoch),
                        num_workers=cfg.data.workers, pin_memory=info.device.type == "cuda", persistent_workers=False)
    bar = _progress_bar(cfg, state, run.steps_per_epoch) if progress and info.is_main else None
    status = "finished"
    net.train()
    try:
        it = iter(loader)
        while True:
            t0 = time.perf_counter()
            try:
                batch = next(it)
            except StopIteration:
                break
            t1 = time.perf_counter()
            batch = _to_device(batch, info.device, cfg.channels_last)
            loss, step_logs, stop_now, lr = train_step(net, state, batch, cfg, info, stop[0], last)
            t2 = time.perf_counter()
            n_img = len(batch["L"]) * info.world_size
            state.step, state.step_in_epoch = state.step + 1, state.step_in_epoch + 1
            state.images_seen += n_img
            state.last_loss = loss
            logs.step(step_logs, n_img, t0, t1, t2)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{loss:.4f}", refresh=False)
            epoch_end = state.step_in_epoch == run.steps_per_epoch
            logs.maybe_row(state, lr, epoch_end)
            if stop_now or (max_steps is not None and state.step >= max_steps):
                status = "interrupted" if stop_now else "stopped"
                if epoch_end:
                    state.epoch, state.step_in_epoch = state.epoch + 1, 0
                _checkpoint(out, cfg, state, run, info)
                break
            if cfg.checkpoint_every_steps and state.step % cfg.checkpoint_every_steps == 0 and not epoch_end:
                _checkpoint(out, cfg, state, run, info)
        del it
    finally:
        if bar is not None:
            bar.close()
    del loader
    if status == "finished":
        state.epoch, state.step_in_epoch = state.epoch + 1, 0
    return status


def _checkpoint(out: Path | None, cfg: TrainConfig, state: TrainState, run: RunData, info: DistInfo) -> None:
    if out is not None:
        save_state(out / LAST_FILE, cfg, state, run.rig_meta, run.data_meta, info)


@torch.no_grad()
def validate(net: torch.nn.Module, val_ds: D.TripletDataset, cfg: TrainConfig, info: DistInfo = _SINGLE) -> float:
    """Mean loss over the val split (sharded over processes, no augmentation); the model is left
    in training mode."""

    model = _unwrap(net)
    model.eval()
    sampler = DistributedSampler(val_ds, num_replicas=info.world_size, rank=info.rank, shuffle=False)
    loader = DataLoader(val_ds, batch_size=cfg.optim.batch_size, sampler=sampler, num_workers=cfg.data.workers)
    total = torch.zeros(2, device=info.device)
    for batch in loader:
        batch = _to_device(batch, info.device, cfg.channels_last)
        with torch.autocast(info.device.type, enabled=cfg.amp and info.device.type == "cuda"):
            outputs = model(batch["L"])
        loss, _ = compute_loss(cfg.model, cfg.loss, outputs, batch, recipe=cfg.recipe)
        total += torch.stack([loss.detach().float() * len(batch["L"]), torch.tensor(float(len(batch["L"])), device=info.device)])
    model.train()
    if info.distributed:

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


def _end_epoch(net: torch.nn.Module, state: TrainState, run: RunData, cfg: TrainConfig, info: DistInfo, out: Path,
               logs: RunLogs) -> None:
    """After epoch ``state.epoch - 1``: validation, a sample picture, a checkpoint."""
    state.val_loss = validate(net, run.val_ds, cfg, info) if run.val_ds is not None else None
    if info.is_main:
        if state.val_loss is not None:
            logs.val_row(state.epoch - 1, state.step, state.val_loss)
        _sample_picture(state.model, run.sample_ds, cfg, info.device, out / "samples" / f"epoch_{state.epoch:03d}.png")
    _checkpoint(out, cfg, state, run, info)


def _read_last(run_dir: Path) -> dict[str, Any]:
    if not (run_dir / LAST_FILE).is_file():
        raise CheckpointError(f"{run_dir}: no last.pt to resume from; start the run with `mbrig train --out {run_dir}`")
    ckpt = read_checkpoint(run_dir / LAST_FILE)
    check_last_is_the_runs(run_dir, ckpt["config"])
    return ckpt


def resume(run_dir: str | Path, data_dirs: Sequence[str | Path] | None = None, *, max_steps: int | None = None,
           progress: bool = True, allow_data_change: bool = False) -> RunSummary:
    """Continue the run in ``run_dir`` from its last.pt, with its saved config and split.

    ``data_dirs`` default to the sessions the run was started with. last.pt is read once. A run
    that has already finished is left as it is and its saved summary returned.
    """
    run_dir = Path(run_dir)
    ckpt = _read_last(run_dir)
    cfg = TrainConfig.from_dict(ckpt["config"])
    dirs = list(data_dirs) if data_dirs else list(ckpt.get("data", {}).get("sessions", []))
    return _launch(cfg, dirs, run_dir, ckpt, TrainOptions(resume=True, max_steps=max_steps, progress=progress,
                                                          allow_data_change=allow_data_change))


def train(cfg: TrainConfig, data_dirs: Sequence[str | Path], out_dir: str | Path,
          options: TrainOptions = TrainOptions()) -> RunSummary:
    """Train ``cfg`` on the rectified sessions ``data_dirs``, writing the run to ``out_dir``, as
    ``options`` (:class:`TrainOptions`: resume, split file, a step limit, ...) say.

    Raises TrainingDiverged when the loss becomes NaN/inf (last.pt is left as it was).
    """
    out = Path(out_dir)
    ckpt = _read_last(out) if options.resume else None
    if ckpt is None and int(os.environ.get("RANK", "0")) == 0:  # (rank 0 writes the folder: the others need not look)
        check_new_run(out, options.overwrite)
    return _launch(cfg, data_dirs, out, ckpt, options)


def _launch(cfg: TrainConfig, data_dirs: Sequence[str | Path], out: Path, ckpt: dict[str, Any] | None,
            options: TrainOptions) -> RunSummary:
    """Check the run folder and the config, set the process's threads, run (DDP under torchrun)."""
    refuse_links_out(out, [out / n for n in RUN_FILES], "run folder")  # before the first byte
    if ckpt is not None:
        if TrainConfig.from_dict(ckpt["config"]) != cfg:
            raise CheckpointError(f"{out}/last.pt was trained with another config; resume without changing settings")
        split_file = out / SPLIT_FILE
        if not split_file.is_file():
            raise CheckpointError(f"{split_file}: missing; the run cannot resume with the same scenes")
        options = dataclasses.replace(options, split_file=split_file)
    elif (out / LAST_FILE).exists() and not options.overwrite:
        raise TrainError(f"{out} already holds a run (last.pt); resume it with --resume {out} or choose another --out")
    multiple = cfg.model.input_multiple
    if not ImageSize(cfg.data.height, cfg.data.width).divisible_by(multiple):
        raise TrainError(f"training size {cfg.data.height}x{cfg.data.width} (HxW): both sides must be divisible by "
                         f"{multiple} for the {cfg.model.encoder} encoder, e.g. --size 256x512")

    threads_before, cudnn_benchmark_before = torch.get_num_threads(), torch.backends.cudnn.benchmark
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    try:
        with distributed_context(cfg.device) as info:
            return _run(cfg, data_dirs, out, info, ckpt, options)
    finally:  # the Python API leaves the caller's process settings as it found them
        torch.set_num_threads(threads_before)
        torch.backends.cudnn.benchmark = cudnn_benchmark_before


def _open_run(out: Path, cfg: TrainConfig, run: RunData, info: DistInfo, ckpt: dict[str, Any] | None,
              allow_data_change: bool, overwrite: bool = False) -> None:
    """Refuse other data on a resume; a new run's folder gets split.json and train_config.json
    (with ``overwrite``, an earlier run's files are removed first: the data have been read)."""
    if ckpt is not None and ckpt.get("data", {}).get("fingerprint") != run.data_meta["fingerprint"] \
            and not allow_data_change:
        raise CheckpointError(f"{out}: the data differ from those the run was trained on (fingerprint); "
                              "give the same --data, or --allow-data-change")
    if info.is_main:
        out.mkdir(parents=True, exist_ok=True)
        remove_stale_temps(out, "run")  # e.g. a .last.pt.mbrig-*.tmp a kill left, as large as last.pt
        if ckpt is None:
            remove_run_files(out, existing_run_files(out) if overwrite else [LOG_FILE, VAL_LOG_FILE], overwrite)
            D.write_split(out / SPLIT_FILE, run.split, run.data_meta["sessions"])
            atomic_write_json(out / CONFIG_FILE, cfg.to_dict())
    barrier(info)


def _run(cfg: TrainConfig, data_dirs: Sequence[str | Path], out: Path, info: DistInfo,
         ckpt: dict[str, Any] | None, options: TrainOptions) -> RunSummary:
    t_start = time.perf_counter()
    max_steps = options.max_steps
    device = info.device
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True  # fixed input size: let cuDNN pick the fastest kernels
    if cfg.amp and device.type != "cuda":
        log.warning("--amp needs CUDA; training in float32 on %s", device)
    run = prepare_run(cfg, data_dirs, info, split_file=options.split_file, rig=options.rig)
    _open_run(out, cfg, run, info, ckpt, options.allow_data_change, options.overwrite)
    done = finished_summary(out, ckpt, cfg) if ckpt is not None else None  # (after _open_run's data check)
    if done is not None:
        log.info("%s: the run has finished (step %d of %d); nothing to train", out, done.steps, done.total_steps)
        return done
    state = new_state(cfg, run.total_steps, device, rig=run.rig)
    state.call_start = t_start  # (the run's time counts this call's setup too)
    if ckpt is not None:
        load_state(state, ckpt)
        if info.is_main:
            for name in (LOG_FILE, VAL_LOG_FILE):
                truncate_csv_after_step(out / name, state.step)
        log.info("resuming %s at epoch %d, step %d of %d", out, state.epoch + 1, state.step, run.total_steps)
    net: torch.nn.Module = state.model
    if info.distributed:
        net = torch.nn.parallel.DistributedDataParallel(
            state.model, device_ids=[device.index] if device.type == "cuda" else None)

    try:
        logs = RunLogs(out, cfg, info.is_main)
    except ValueError as exc:  # log.csv of another model's columns (CsvLog)
        raise CheckpointError(f"{exc}: the run folder holds another run's log; resume the run it belongs to, or "
                              "start a new one with --out") from None
    status = "stopped" if max_steps is not None and state.step >= max_steps else "finished"
    with _stop_on_signals() as stop_flag, contextlib.ExitStack() as stack:
        if logs.tb is not None:
            stack.enter_context(logs.tb)
        while state.epoch < cfg.optim.epochs and status == "finished":
            status = train_epoch(net, state, run, cfg, info, EpochControl(out, logs, stop_flag, max_steps,
                                                                          options.progress))
            if status == "finished":
                _end_epoch(net, state, run, cfg, info, out, logs)

    model_path = None
    if status == "finished" and info.is_main:
        model_path = out / MODEL_FILE
        save_checkpoint(model_path, checkpoint_payload(cfg, state, run.rig_meta, run.data_meta, kind="model"))
    images_per_s, data_share = logs.rates()
    summary = RunSummary(out, status, state.epoch, state.step, run.total_steps, state.images_seen, state.last_loss,
                         state.val_loss, out / LAST_FILE, model_path, time.perf_counter() - t_start, images_per_s,
                         data_share, run.rig_meta, seconds_total=state.seconds_total())
    if info.is_main:
        atomic_write_json(out / SUMMARY_FILE, summary.to_dict())
    barrier(info)
    return summary
