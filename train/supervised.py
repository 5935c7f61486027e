"""The supervised oracle's loss: the single network trained on the ground-truth disparity.

The reference that bounds what a training budget allows (``mbrig bench depth``'s
``supervised (oracle)`` row): the same encoder and decoder as ``single`` with pair wide, the same
images seen, but trained on the renderer's exact depth instead of the photometric loss.

Target: the wide pair's disparity as a fraction of width, ``t = wide_disp_at_1m / Z`` with
``wide_disp_at_1m = fx_px * B_wide / width_px`` (:attr:`mbrig.train.config.ModelConfig.wide_disp_at_1m`,
set from the rig by :func:`mbrig.train.config_for_data.config_for_data`) and Z the depth in m
(``batch["depth"]``, 0 = invalid). Loss, summed over the scales like the photometric ones, each
scale's left disparity upsampled bilinearly to the depth map's resolution first (so every scale
is compared with the same exact target)::

    L = sum_i mean_{valid pixels} |ln d_i - ln t|

Pixels whose depth is not finite or not > 0 are masked out; the prediction is clamped to
>= 1e-6 before the logarithm (a sigmoid head never outputs 0, but float32 can round to it).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from mbrig.train.config import LossConfig, ModelConfig

__all__ = ["SUPERVISED_LOG_KEYS", "target_disparity", "log_disparity_l1", "supervised_loss"]

log = logging.getLogger(__name__)

SUPERVISED_LOG_KEYS: tuple[str, ...] = ("loss", "log_l1_full", "valid_frac")
_MIN_DISP = 1e-6


def target_disparity(depth_m: Tensor, wide_disp_at_1m: float) -> tuple[Tensor, Tensor]:
    """(target disparity, valid mask) from depth.

    depth_m: (B,1,H,W) metres, 0 (or not finite) = invalid; wide_disp_at_1m > 0: the disparity
    (fraction of width) of a point at 1 m. Returns (B,1,H,W) float32 ``wide_disp_at_1m / depth``
    (1 where invalid, so its log is finite) and the (B,1,H,W) bool mask of valid pixels.
    """
    if depth_m.dim() != 4 or depth_m.shape[1] != 1:
        raise ValueError(f"depth must be (B,1,H,W) metres, got {tuple(depth_m.shape)}")
    if not wide_disp_at_1m > 0:
        raise ValueError(f"wide_disp_at_1m {wide_disp_at_1m!r} must be > 0 (fx_px * B_wide / width_px)")
    z = depth_m.float()
    valid = torch.isfinite(z) & (z > 0)
    safe = torch.where(valid, z, torch.ones_like(z))
    return torch.where(valid, wide_disp_at_1m / safe, torch.ones_like(z)), valid


def log_disparity_l1(disp: Tensor, target: Tensor, valid: Tensor) -> Tensor:
    """mean over valid pixels of |ln disp - ln target|: a scalar (0 when no pixel is valid).

    disp: (B,1,h,w) predicted disparity (fraction of width), upsampled bilinearly to the
    target's (H,W) when smaller; target: (B,1,H,W) > 0; valid: (B,1,H,W) bool.
    """
    if disp.dim() != 4 or disp.shape[1] != 1 or disp.shape[0] != target.shape[0]:
        raise ValueError(f"disparity must be (B,1,h,w) with the target's B, got {tuple(disp.shape)} "
                         f"and {tuple(target.shape)}")
    if target.shape != valid.shape:
        raise ValueError(f"target {tuple(target.shape)} and mask {tuple(valid.shape)} must match")
    d = disp.float()
    if d.shape[2:] != target.shape[2:]:
        d = F.interpolate(d, size=tuple(target.shape[2:]), mode="bilinear", align_corners=False)
    err = (torch.log(d.clamp_min(_MIN_DISP)) - torch.log(target)).abs()
    m = valid.to(err.dtype)
    return (err * m).sum() / m.sum().clamp_min(1.0)


def supervised_loss(model_cfg: ModelConfig, loss_cfg: LossConfig, out: Mapping[str, Sequence[Tensor]],
                    batch: Mapping[str, Tensor]) -> tuple[Tensor, dict[str, float]]:
    """The oracle's loss of ``out = model(batch["L"])`` (``out["d_l"]``: 4 scales, full first).

    batch["depth"]: (B,1,H,W) metres (the data loader's ``with_depth``). Sums
    :func:`log_disparity_l1` over ``loss_cfg.num_scales`` scales. Returns (scalar, {term: float})
    with the keys :data:`SUPERVISED_LOG_KEYS`.
    """
    if "depth" not in batch:
        raise ValueError("the supervised model needs ground-truth depth in the batch (every training scene needs "
                         "rectified/NNNN/depth.png; the loader loads it with with_depth)")
    if "d_l" not in out or len(out["d_l"]) < loss_cfg.num_scales:
        raise ValueError(f"model output needs 'd_l' with {loss_cfg.num_scales} scales (keys: {', '.join(out)})")
    if not model_cfg.wide_disp_at_1m > 0:
        raise ValueError("the supervised model needs the rig's focal length and wide baseline (wide_disp_at_1m; "
                         "config_for_data sets it from rig.json)")
    target, valid = target_disparity(batch["depth"], model_cfg.wide_disp_at_1m)
    terms = [log_disparity_l1(out["d_l"][i], target, valid) for i in range(loss_cfg.num_scales)]
    total = torch.stack(terms).sum()
    values = torch.stack([total.detach(), terms[0].detach(), valid.float().mean()]).tolist()
    return total, dict(zip(SUPERVISED_LOG_KEYS, values))
