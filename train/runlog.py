"""What a training run writes beside its checkpoints: CSV logs, TensorBoard (when installed),
sample disparity pictures.

RUN/log.csv: one row per logged step: epoch (0-based, the epoch the step belongs to), step (global,
1-based: the number of optimiser steps done), learning_rate (of that step), the loss terms of
:func:`mbrig.train.losses.compute_loss` ("loss" averaged over all processes, the other terms those
of rank 0), images_per_s (global), data_share (fraction of the step time spent waiting for data).
RUN/val.csv: epoch, step, val_loss (mean over the val split) after each epoch.
RUN/samples/epoch_NNN.png: the reference view above its predicted disparity (colour-mapped,
magma, from 0 to the picture's 99th percentile) after epoch NNN (1-based).
"""

from __future__ import annotations

import csv
import io
import logging
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from mbrig.fileio import append_line_fsync, atomic_write_image, atomic_write_text
from mbrig.formats.run import LOG_FILE, VAL_LOG_FILE
from mbrig.train.losses import MULTI_LOG_KEYS, SINGLE_LOG_KEYS
from mbrig.train.supervised import SUPERVISED_LOG_KEYS

if TYPE_CHECKING:
    from mbrig.train.train_config import TrainConfig
    from mbrig.train.train_state import TrainState

__all__ = ["CsvLog", "read_csv", "TensorBoardLog", "RunLogs", "disparity_picture", "truncate_csv_after_step"]

log = logging.getLogger(__name__)


def _fmt(v: object) -> str:
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else str(v)
    return str(v)


class CsvLog:
    """Append-only CSV file with a fixed header; each row is fsynced (a torn last line is skipped
    by :func:`read_csv`)."""

    def __init__(self, path: str | Path, columns: Sequence[str]) -> None:
        self.path = Path(path)
        self.columns = list(columns)
        if not self.path.exists() or self.path.stat().st_size == 0:
            atomic_write_text(self.path, ",".join(self.columns) + "\n")
        else:
            header = self.path.read_text(encoding="utf-8").splitlines()[:1]
            if header and header[0].split(",") != self.columns:
                raise ValueError(f"{self.path}: columns {header[0]} differ from {','.join(self.columns)}")

    def append(self, row: dict[str, object]) -> None:
        """Write one row (missing columns are empty)."""
        append_line_fsync(self.path, ",".join(_fmt(row.get(c, "")) for c in self.columns))


def read_csv(path: str | Path) -> list[dict[str, str]]:
    """Rows of a CSV log; a torn last line (no newline) is dropped."""
    text = Path(path).read_text(encoding="utf-8")
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    return list(csv.DictReader(io.StringIO(text)))


def truncate_csv_after_step(path: str | Path, step: int) -> int:
    """Drop rows whose ``step`` is beyond ``step`` (logged after the checkpoint a run resumes
    from; they will be logged again). Returns the number of rows dropped."""
    path = Path(path)
    if not path.is_file():
        return 0
    text = path.read_text(encoding="utf-8")
    lines = text.splitlines(keepends=True)
    if not lines:
        return 0
    if not lines[-1].endswith("\n"):
        lines = lines[:-1]
    header = lines[0].rstrip("\n").split(",")
    if "step" not in header:
        return 0
    col = header.index("step")
    kept = [lines[0]]
    for line in lines[1:]:
        fields = line.rstrip("\n").split(",")
        try:
            if int(fields[col]) <= step:
                kept.append(line)
        except (ValueError, IndexError):
            continue
    dropped = len(lines) - len(kept)
    if dropped or len(lines) != len(text.splitlines(keepends=True)):
        atomic_write_text(path, "".join(kept))
    return dropped


class TensorBoardLog:
    """Scalars to RUN/tensorboard when the tensorboard package is installed; else does nothing."""

    def __init__(self, folder: str | Path) -> None:
        self.writer = None
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            log.debug("tensorboard is not installed: CSV logs only")
            return
        self.writer = SummaryWriter(str(folder))

    def scalars(self, step: int, values: dict[str, float], prefix: str = "train") -> None:
        if self.writer is None:
            return
        for k, v in values.items():
            self.writer.add_scalar(f"{prefix}/{k}", v, step)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()

    def __enter__(self) -> "TensorBoardLog":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def disparity_picture(left_rgb: np.ndarray, disp_frac: np.ndarray, max_disp_frac: float,
                      path: str | Path) -> str:
    """Write the reference view (H, W, 3 float in [0, 1] or uint8, RGB) above its disparity
    (H, W, fraction of width, at most ``max_disp_frac``) colour-mapped from 0 to its 99th
    percentile; returns the PNG's SHA-256."""
    left = np.asarray(left_rgb)
    if left.dtype != np.uint8:
        left = np.clip(np.round(left * 255.0), 0, 255).astype(np.uint8)
    d = np.clip(np.asarray(disp_frac, dtype=np.float32) / max(max_disp_frac, 1e-9), 0.0, 1.0)
    # Spread the colours over what the model uses: up to its 99th percentile (disparities of a
    # far scene are a few per cent of the head's range).
    top = max(float(np.percentile(d, 99)), 1e-6)
    colored = cv2.applyColorMap(np.round(np.clip(d / top, 0, 1) * 255).astype(np.uint8), cv2.COLORMAP_MAGMA)
    return atomic_write_image(path, np.concatenate([cv2.cvtColor(left, cv2.COLOR_RGB2BGR), colored], axis=0))


class RunLogs:
    """Rank 0's log.csv (a row of window means every ``log_every_steps``), val.csv and TensorBoard
    (nothing is written with ``out`` None or on other ranks), and this call's throughput: the wait
    for data and the step time over its steps after the first (warm-up: workers, allocator)."""

    def __init__(self, out: Path | None, cfg: TrainConfig, is_main: bool = True) -> None:
        keys = {"multi": MULTI_LOG_KEYS, "supervised": SUPERVISED_LOG_KEYS}.get(cfg.model.kind, SINGLE_LOG_KEYS)
        self.loss_keys: list[str] = list(keys)
        self.log_every = cfg.log_every_steps
        self.on = out is not None and is_main
        self.csv = CsvLog(out / LOG_FILE, ["epoch", "step", "learning_rate", *self.loss_keys, "images_per_s",
                                            "data_share"]) if self.on else None
        self.val = CsvLog(out / VAL_LOG_FILE, ["epoch", "step", "val_loss"]) if self.on else None
        self.tb = TensorBoardLog(out / "tensorboard") if self.on else None
        self.wait_s, self.busy_s, self.timed_images, self.steps = 0.0, 0.0, 0, 0
        self._reset_window()

    def _reset_window(self) -> None:
        self.win: dict[str, float] = {}
        self.win_n, self.win_imgs, self.win_wait, self.win_t0 = 0, 0, 0.0, time.perf_counter()

    def step(self, logs: dict[str, Any], n_img: int, t0: float, t1: float, t2: float) -> None:
        """Count one step: fetched its batch from t0 to t1, done at t2."""
        self.steps += 1
        if self.steps > 1:  # the first step of a call warms up: not timed
            self.wait_s += t1 - t0
            self.busy_s += t2 - t0
            self.timed_images += n_img
        for k in self.loss_keys:
            self.win[k] = self.win.get(k, 0.0) + float(logs.get(k, float("nan")))
        self.win_n += 1
        self.win_imgs += n_img
        self.win_wait += t1 - t0

    def maybe_row(self, state: TrainState, lr: float, epoch_end: bool) -> None:
        """Write the window's row at every ``log_every_steps``-th step and at an epoch's last step."""
        if not self.on or not (state.step % self.log_every == 0 or epoch_end):
            return
        dt = time.perf_counter() - self.win_t0
        row = {"epoch": state.epoch, "step": state.step, "learning_rate": lr,
               **{k: v / self.win_n for k, v in self.win.items()},
               "images_per_s": self.win_imgs / dt if dt > 0 else float("nan"),
               "data_share": self.win_wait / dt if dt > 0 else float("nan")}
        self.csv.append(row)
        self.tb.scalars(state.step, {k: float(v) for k, v in row.items() if k not in ("epoch", "step")})
        self._reset_window()

    def val_row(self, epoch: int, step: int, val_loss: float) -> None:
        if self.on:
            self.val.append({"epoch": epoch, "step": step, "val_loss": val_loss})
            self.tb.scalars(step, {"val_loss": val_loss}, prefix="val")

    def rates(self) -> tuple[float, float]:
        """(images per second, data share) over this call's timed steps (0, 0 without any)."""
        if self.busy_s <= 0:
            return 0.0, 0.0
        return self.timed_images / self.busy_s, self.wait_s / self.busy_s
