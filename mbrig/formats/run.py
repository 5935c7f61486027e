"""The run folder of ``mbrig train --out RUN``: the one place its file names are spelled.

::

    RUN/
      train_config.json   the TrainConfig, saved whole (CONFIG_FILE)
      split.json          the scenes of each split (SPLIT_FILE)
      log.csv, val.csv    one row per logged step / per validation (LOG_FILE, VAL_LOG_FILE)
      samples/            sample predictions per epoch (SAMPLES_DIR); tensorboard/ (TENSORBOARD_DIR)
      last.pt             the checkpoint --resume continues from (LAST_FILE)
      model.pt            the final weights eval, predict and export load (MODEL_FILE)
      summary.json        what the run did, written when it stops (SUMMARY_FILE)

The rules for writing into a run folder (a finished or started run is replaced only on purpose)
are :mod:`mbrig.train.run_folder`'s; the checkpoint format is :mod:`mbrig.train.checkpoint`'s.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["CONFIG_FILE", "SPLIT_FILE", "LOG_FILE", "VAL_LOG_FILE", "SAMPLES_DIR", "TENSORBOARD_DIR", "LAST_FILE",
           "MODEL_FILE", "SUMMARY_FILE", "RUN_FILES", "RUN_MARKS", "RunFolder"]

log = logging.getLogger(__name__)

CONFIG_FILE = "train_config.json"
SPLIT_FILE = "split.json"
LOG_FILE = "log.csv"
VAL_LOG_FILE = "val.csv"
SAMPLES_DIR = "samples"
TENSORBOARD_DIR = "tensorboard"
LAST_FILE = "last.pt"
MODEL_FILE = "model.pt"
SUMMARY_FILE = "summary.json"

#: What a run folder holds (the files and folders the trainer writes there).
RUN_FILES: tuple[str, ...] = (LAST_FILE, MODEL_FILE, SUMMARY_FILE, LOG_FILE, VAL_LOG_FILE, SPLIT_FILE, CONFIG_FILE,
                              SAMPLES_DIR, TENSORBOARD_DIR)
#: Any of these marks a folder as holding a finished or started run.
RUN_MARKS: tuple[str, ...] = (LAST_FILE, MODEL_FILE, SUMMARY_FILE, LOG_FILE)


@dataclass(frozen=True)
class RunFolder:
    """Paths of one run folder, and its summary as written (``summary()``: {} when absent or unreadable)."""

    path: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "path", Path(self.path))

    @property
    def last(self) -> Path:
        return self.path / LAST_FILE

    @property
    def model(self) -> Path:
        return self.path / MODEL_FILE

    @property
    def config(self) -> Path:
        return self.path / CONFIG_FILE

    @property
    def split(self) -> Path:
        return self.path / SPLIT_FILE

    @property
    def summary_path(self) -> Path:
        return self.path / SUMMARY_FILE

    def summary(self) -> dict[str, Any]:
        try:
            data = json.loads(self.summary_path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return {}
        return data if isinstance(data, dict) else {}

    def finished(self) -> bool:
        """True when the run stopped at the end of its budget and wrote model.pt."""
        return self.summary().get("status") == "finished" and self.model.is_file()
