"""What the sessions' rigs tell a training run: the baseline ratio and head ranges of the model
config, and the ``rig`` entry the checkpoints store.

(Not :mod:`mbrig.capture.rig_toml`, the stage's rig.toml.) The rig files are read by
:func:`mbrig.train.data.read_rig_info` (through :mod:`mbrig.formats.rigfile`, the one reader of
the format). These functions are re-exported by :mod:`mbrig.train.trainer`.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from mbrig.imagesize import ImageSize
from mbrig.train import data as D
from mbrig.train.config import ConfigError
from mbrig.train.errors import DatasetError
from mbrig.train.train_config import TrainConfig

__all__ = ["head_ranges_for_rig", "rig_meta_for_checkpoint", "config_for_data"]

log = logging.getLogger(__name__)


def head_ranges_for_rig(rig: D.RigInfo, near_m: float, margin: float = 2.0) -> tuple[float, float]:
    """Disparity head ranges (small, wide) as fractions of the width, sized to the rig.

    The official code's ranges (0.08 and 0.3 of the width) were set for 10 cm / 54 cm street
    baselines; on a 2 mm / 10 mm rig the true disparities are a few per cent of that, and
    heads that start at half their range saturate early in training (docs/training.md, Known
    behaviour). Here each range is ``margin`` times the disparity of a point at ``near_m``:
    ``margin * (fx / width) * baseline / near_m``, capped at the official values
    (:meth:`mbrig.train.geometry.RigGeometry.head_ranges`).
    """
    if not near_m > 0:
        raise ConfigError(f"near_m {near_m}: the nearest depth must be > 0 m", field="near_m")
    geometry = rig.geometry()
    if geometry is None:
        raise DatasetError("--near-m needs the rig's baselines and rectified focal length (rig.json with "
                           "baselines_mm, K_rect and rect_size); calibrate the session first or give --max-disp")
    return geometry.head_ranges(near_m, margin)


def rig_meta_for_checkpoint(rig: D.RigInfo, cfg: TrainConfig) -> dict[str, Any]:
    """The checkpoint's ``rig`` entry: :meth:`RigInfo.to_dict` plus ``train_size`` [w, h] and
    ``focal_px_train`` (fx at the training width). :func:`mbrig.train.geometry.parse_rig` reads it."""
    meta = rig.to_dict()
    train = ImageSize(cfg.data.height, cfg.data.width)
    meta["train_size"] = list(train.wh)  # on disk [w, h]
    meta["focal_px_train"] = (rig.focal_px * train.width / rig.rect_size[0]
                              if rig.focal_px is not None and rig.rect_size else None)
    return meta


def config_for_data(cfg: TrainConfig, data_dirs: Sequence[str | Path], near_m: float | None = None, *,
                    rig: D.RigInfo | None = None) -> TrainConfig:
    """``cfg`` with the model's baseline ratio (wide / small) taken from the sessions' rig files
    (rig.json, else the capture plan); unchanged when the sessions do not say. With ``near_m``
    the disparity heads are also sized to the rig (:func:`head_ranges_for_rig`). ``rig``: the
    sessions' combined rig when the caller has read it (``mbrig train`` hands it on to the
    trainer, so the rig files are read once), else it is read here."""
    for d in data_dirs:
        if not Path(d).is_dir():
            raise DatasetError(f"{d}: no such session folder (give SESSION folders holding rectified/)")
    if rig is None:
        rig = D.combine_rig_info([D.read_rig_info(d) for d in data_dirs])
    model = cfg.model
    if near_m is not None:
        small, wide = head_ranges_for_rig(rig, near_m)
        log.info("disparity heads sized to the rig for a nearest depth of %.3g m: small %.4g, wide %.4g of the width",
                 near_m, small, wide)
        model = dataclasses.replace(model, max_disp_small=small, max_disp_wide=wide)
    if model.kind == "supervised":  # its target disparity needs the focal length and the wide baseline
        geometry = rig.geometry()
        if geometry is None:
            raise DatasetError("the supervised model needs the rig's baselines and rectified focal length (rig.json "
                               "with baselines_mm, K_rect and rect_size)")
        model = dataclasses.replace(model, wide_disp_at_1m=float(geometry.disparity(1.0, "wide")))
    ratio = rig.baseline_ratio
    if ratio is None:
        log.warning("no baselines in %s: keeping baseline ratio %.3g", ", ".join(map(str, data_dirs)),
                    cfg.model.baseline_ratio)
    else:
        model = dataclasses.replace(model, baseline_ratio=float(ratio))
    return dataclasses.replace(cfg, model=model)
