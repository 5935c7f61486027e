"""SSIM over 3x3 windows, same-size output, as the multi-baseline code computes it.

Means, variances and covariance come from 3x3 box filters (stride 1); at the image border the
window is the part inside the image (TensorFlow's ``avg_pool2d(..., 'SAME')`` averages only the
valid entries, as ``count_include_pad=False`` does here). Population (biased) variances,
C1 = 0.01^2 and C2 = 0.03^2 for data in [0, 1]. In the interior this equals
``skimage.metrics.structural_similarity(win_size=3, gaussian_weights=False,
use_sample_covariance=False, data_range=1)``'s map.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["SSIM_C1", "SSIM_C2", "ssim_map", "ssim_dissimilarity", "ssim_dissimilarity_fused"]

SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2


def _box3(x: Tensor) -> Tensor:
    return F.avg_pool2d(x, kernel_size=3, stride=1, padding=1, count_include_pad=False)


# Below this many pixels per map, avg_pool2d is faster than the shifted sums (0.34 against 0.50 ms
# fwd + bwd on (4,3,16,32)); above, the shifted sums are (2.0 against 10.1 ms on (4,3,128,256)).
_SHIFTED_SUM_MIN_PIXELS = 4096


def _box_sum3(x: Tensor) -> Tensor:
    """Zero-padded 3x3 box sum, same size: three shifted adds along W, then three along H."""
    p = F.pad(x, (1, 1, 1, 1))
    rows = p[..., :-2] + p[..., 1:-1] + p[..., 2:]
    return rows[..., :-2, :] + rows[..., 1:-1, :] + rows[..., 2:, :]


class _Box3Mean(torch.autograd.Function):
    """:func:`_box3` as shifted sums times 1 / (entries inside the image). The zero-padded box sum
    is its own adjoint, so the backward is the box sum of ``grad / count``."""

    @staticmethod
    def forward(ctx: torch.autograd.function.FunctionCtx, x: Tensor) -> Tensor:  # type: ignore[override]
        inv_count = 1.0 / _box_sum3(x.new_ones(1, 1, x.shape[-2], x.shape[-1]))
        ctx.save_for_backward(inv_count)
        return _box_sum3(x) * inv_count

    @staticmethod
    def backward(ctx: torch.autograd.function.FunctionCtx, grad: Tensor) -> Tensor:  # type: ignore[override]
        (inv_count,) = ctx.saved_tensors  # type: ignore[attr-defined]
        return _box_sum3(grad * inv_count)


def _box3_fast(x: Tensor) -> Tensor:
    """:func:`_box3` (equal up to float rounding), 5x faster fwd + bwd on large maps on the CPU."""
    if x.shape[-2] * x.shape[-1] < _SHIFTED_SUM_MIN_PIXELS:
        return _box3(x)
    return _Box3Mean.apply(x)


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


def ssim_dissimilarity_fused(x: Tensor, y: Tensor) -> Tensor:
    """:func:`ssim_dissimilarity` with the products shared by numerator and denominator formed once
    and the 3x3 means as shifted sums (:class:`_Box3Mean`) on maps of 4096 pixels or more.

    Measured on a 2-core AVX2 CPU (fwd + bwd of a (52,1,128,256) stack): pooling the five maps as
    one ``avg_pool2d`` over their concatenation was 1.2x slower (the copy), a separable 1x3 + 3x1
    ``avg_pool2d`` 1.3-1.5x slower than five direct 3x3 pools; shifted sums with a hand-written
    backward are 5.5x faster than the direct pools (8.1 against 44.2 ms). Equal to
    :func:`ssim_dissimilarity` up to float rounding. x, y: (B,C,H,W). Returns (B,C,H,W).
    """
    if x.dim() != 4 or x.shape != y.shape:
        raise ValueError(
            f"SSIM needs two (B,C,H,W) tensors of the same shape, got {tuple(x.shape)} "
            f"and {tuple(y.shape)}"
        )
    mu_x, mu_y, e_xx, e_yy, e_xy = (_box3_fast(t) for t in (x, y, x * x, y * y, x * y))
    mu_xy = mu_x * mu_y
    mu_sq = mu_x * mu_x + mu_y * mu_y
    num = (2.0 * mu_xy + SSIM_C1) * (2.0 * (e_xy - mu_xy) + SSIM_C2)
    den = (mu_sq + SSIM_C1) * (e_xx + e_yy - mu_sq + SSIM_C2)
    return ((1.0 - num / den) * 0.5).clamp(0.0, 1.0)
