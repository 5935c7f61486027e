"""A run folder's files, and the rules for writing into one (what :mod:`mbrig.train.trainer` checks first).

* A folder holding a finished or started run (``model.pt``, ``summary.json``, ``log.csv`` or
  ``last.pt``) is not written into by a new run unless it is replaced on purpose
  (:func:`check_new_run`; ``mbrig train --overwrite``), and then the earlier run's files go
  (:func:`remove_run_files`) once the new run's data have been read.
* A resume takes ``last.pt`` only when it is of the run's own model (:func:`check_last_is_the_runs`:
  ``train_config.json``'s model kind, pair and encoder).
"""

from __future__ import annotations

import json
import logging
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from mbrig.formats.run import CONFIG_FILE, LAST_FILE, MODEL_FILE, RUN_FILES, RUN_MARKS
from mbrig.train.errors import CheckpointError, TrainError

__all__ = ["RUN_FILES", "existing_run_files", "check_new_run", "remove_run_files", "check_last_is_the_runs"]

log = logging.getLogger(__name__)

def existing_run_files(out: str | Path) -> list[str]:
    """The names of :data:`RUN_FILES` present in ``out`` (empty when it holds no run)."""
    out = Path(out)
    return [n for n in RUN_FILES if (out / n).exists() or (out / n).is_symlink()] if out.is_dir() else []


def check_new_run(out: Path, overwrite: bool) -> None:
    """Refuse a run folder holding a finished or started run, unless ``overwrite``."""
    marks = [n for n in RUN_MARKS if (out / n).exists()]
    if marks and not overwrite:
        what = "a finished run" if MODEL_FILE in marks else "a started run"
        resume = f"resume it with `mbrig train --resume {out}`, " if LAST_FILE in marks else ""
        raise TrainError(f"{out} already holds {what} ({', '.join(marks)}); {resume}choose another --out, or pass "
                         "--overwrite to replace it")


def remove_run_files(out: Path, names: Sequence[str], overwrite: bool) -> None:
    """Remove the run files ``names`` from ``out`` (a folder whole); with ``overwrite``, say so in
    one info line (a replaced run; the command line says so before)."""
    if overwrite and names:
        log.info("%s: --overwrite: replacing the earlier run's %s", out, ", ".join(names))
    for name in names:
        path = out / name
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        else:
            path.unlink(missing_ok=True)


def check_last_is_the_runs(run_dir: Path, config: Any) -> None:
    """Refuse a ``last.pt`` (its saved ``config``) whose model kind, pair or encoder differ from
    the run's ``train_config.json`` (another run's checkpoint copied in)."""
    saved = run_dir / CONFIG_FILE
    if not saved.is_file():
        return
    try:
        run_model = json.loads(saved.read_text(encoding="utf-8")).get("model", {})
    except (OSError, ValueError, AttributeError) as exc:
        raise CheckpointError(f"{saved}: not readable JSON ({exc}); restore it or start a new run") from None
    ckpt_model = config.get("model", {}) if isinstance(config, dict) else {}
    for key in ("kind", "pair", "encoder"):
        if isinstance(run_model, dict) and key in run_model and run_model.get(key) != ckpt_model.get(key):
            raise CheckpointError(f"{run_dir / LAST_FILE}: model.{key} {ckpt_model.get(key)!r} differs from the run's "
                                  f"{saved.name} ({run_model.get(key)!r}): it is another run's checkpoint; put that "
                                  "run's last.pt back, or start a new run with --out")
