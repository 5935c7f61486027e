"""SSIM over 3x3 windows, same-size output, as the multi-baseline code computes it.

Means, variances and covariance come from 3x3 box filters (stride 1); at the image border the
window is the part inside the image (TensorFlow's ``avg_pool2d(..., 'SAME')`` averages only the
valid entries, as ``count_include_pad=False`` does here). Population (biased) variances,
C1 = 0.01^2 and C2 = 0.03^2 for data in [0, 1]. In the interior this equals
``skimage.metrics.structural_similarity(win_size=3, gaussian_weights=False,
use_sample_covariance=False, data_range=1)``'s map.
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor

__all__ = ["SSIM_C1", "SSIM_C2", "ssim_map", "ssim_dissimilarity"]

SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2


def _box3(x: Tensor) -> Tensor:
    return F.avg_pool2d(x, kernel_size=3, stride=1, padding=1, count_include_pad=False)


def ssim_map(x: Tensor, y: Tensor, c1: float = SSIM_C1, c2: float = SSIM_C2) -> Tensor:
    """Per-pixel, per-channel SSIM of x and y.

    x, y: (B,C,H,W) of the same shape (images in [0, 1], or disparities). Returns (B,C,H,W)
    with values in [-1, 1].
    """
    if x.dim() != 4 or x.shape != y.shape:
        raise ValueError(
            f"SSIM needs two (B,C,H,W) tensors of the same shape, got {tuple(x.shape)} "
            f"and {tuple(y.shape)}"
        )
    mu_x = _box3(x)
    mu_y = _box3(y)
    sigma_x = _box3(x * x) - mu_x * mu_x
    sigma_y = _box3(y * y) - mu_y * mu_y
    sigma_xy = _box3(x * y) - mu_x * mu_y
    num = (2.0 * mu_x * mu_y + c1) * (2.0 * sigma_xy + c2)
    den = (mu_x * mu_x + mu_y * mu_y + c1) * (sigma_x + sigma_y + c2)
    return num / den


def ssim_dissimilarity(x: Tensor, y: Tensor) -> Tensor:
    """(1 - SSIM) / 2 clipped to [0, 1], per pixel and channel: (B,C,H,W)."""
    return ((1.0 - ssim_map(x, y)) * 0.5).clamp(0.0, 1.0)
