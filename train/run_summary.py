"""What one call of :func:`mbrig.train.trainer.train` did (:class:`RunSummary`, written to the run
folder's summary.json, whose file name and reading belong to :mod:`mbrig.formats.run`), and the
saved summary of a run that has already finished (:func:`finished_summary`: resuming such a run
trains nothing and rewrites nothing)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mbrig.formats.run import LAST_FILE, MODEL_FILE, RunFolder
from mbrig.train.train_config import TrainConfig

__all__ = ["RunSummary", "finished_summary"]


@dataclass(frozen=True)
class RunSummary:
    """What a call to :func:`mbrig.train.trainer.train` did. status: "finished", "stopped" (max_steps) or "interrupted"
    (Ctrl-C / SIGTERM: a checkpoint was written); images_per_s and data_share (fraction of step
    time spent waiting for data) are over the training steps of this call except its first
    (warm-up), without validation and checkpoints; images_seen counts every process's samples.
    seconds: this call's wall-clock time; seconds_total: that of every call that trained the run
    (each earlier one up to the checkpoint the next resumed from: work a kill lost after its last
    checkpoint is not counted), None when the run was resumed from a checkpoint written before
    mbrig recorded it (and in a summary.json written then)."""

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
    seconds_total: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RunSummary:
        """The summary :meth:`to_dict` wrote (summary.json). Raises KeyError/TypeError/ValueError on another."""
        optional = {"seconds_total"}  # (not in a summary.json written before it was recorded)
        fields = {f.name for f in dataclasses.fields(cls)} - optional
        values: dict[str, Any] = {k: data[k] for k in fields} | {k: data[k] for k in optional if k in data}
        for k in ("out_dir", "checkpoint"):
            values[k] = Path(values[k])
        values["model_path"] = Path(values["model_path"]) if values["model_path"] else None
        return cls(**values)


def finished_summary(run_dir: Path, ckpt: dict[str, Any], cfg: TrainConfig) -> RunSummary | None:
    """The saved summary of a run that has trained all of its epochs (last.pt at the end of the
    last epoch, model.pt and a finished summary.json of the same step), else None. Resuming such a
    run trains nothing, so its files, summary.json's time, rate and last loss among them, stay as
    the call that finished it wrote them."""
    if int(ckpt.get("epoch", 0)) < cfg.optim.epochs or not (run_dir / MODEL_FILE).is_file():
        return None
    try:
        saved = RunSummary.from_dict(RunFolder(run_dir).summary())
    except (KeyError, TypeError, ValueError):
        return None  # (a kill between model.pt and summary.json: the zero-step call writes it)
    if saved.status != "finished" or saved.steps != int(ckpt.get("step", -1)):
        return None
    return dataclasses.replace(saved, out_dir=run_dir, checkpoint=run_dir / LAST_FILE, model_path=run_dir / MODEL_FILE)
