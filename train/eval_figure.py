"""The qualitative figure of the paper's Figs. 3-4: input, ground truth, each model's disparity
and depth, with zoomed crops of a near object boundary and of a far region.

Per scene three rows: the full images (crop boxes drawn), the near-boundary crop and the far
crop. Columns: input, ground-truth depth, then for each model its disparity (px at the image
width) and its depth. Depth panels of one scene share one colour scale (inverse depth, near
bright) taken from the ground truth, so models compare at a glance.
"""

from __future__ import annotations

import io
import logging
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from mbrig.fileio import atomic_write_bytes
from mbrig.train.evaluate import FigureSample

__all__ = ["Crop", "near_boundary_crop", "far_region_crop", "write_figure"]

log = logging.getLogger(__name__)

Crop = tuple[int, int, int, int]  # x0, y0, width, height (px)


def _crop_size(h: int, w: int, frac: float) -> tuple[int, int]:
    return max(8, int(round(w * frac))), max(8, int(round(h * frac)))


def _best_window(score: np.ndarray, cw: int, ch: int) -> Crop:
    """The (x0, y0, cw, ch) window of ``score`` with the largest sum, inside the image."""
    h, w = score.shape
    box = cv2.boxFilter(score.astype(np.float32), -1, (cw, ch), normalize=False, borderType=cv2.BORDER_CONSTANT)
    # centres whose window fits inside the image
    y_lo, y_hi = ch // 2, h - (ch - ch // 2)
    x_lo, x_hi = cw // 2, w - (cw - cw // 2)
    inner = box[y_lo : y_hi + 1, x_lo : x_hi + 1]
    if inner.size == 0:
        return 0, 0, min(cw, w), min(ch, h)
    iy, ix = np.unravel_index(int(np.argmax(inner)), inner.shape)
    return int(ix), int(iy), cw, ch


def near_boundary_crop(gt_depth_m: np.ndarray, frac: float = 0.3) -> Crop:
    """A window around the strongest near depth discontinuity (object boundary) of the ground truth.

    Score: |grad log depth| on pixels nearer than the 30th percentile of valid depth.
    """
    d = np.asarray(gt_depth_m, dtype=np.float32)
    valid = np.isfinite(d) & (d > 0)
    h, w = d.shape
    cw, ch = _crop_size(h, w, frac)
    if not valid.any():
        return 0, 0, cw, ch
    logd = np.log(np.where(valid, d, np.median(d[valid])))
    gx = cv2.Sobel(logd, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(logd, cv2.CV_32F, 0, 1, ksize=3)
    near = valid & (d <= np.percentile(d[valid], 30))
    near = cv2.dilate(near.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    score = np.hypot(gx, gy) * near
    return _best_window(score, cw, ch)


def far_region_crop(gt_depth_m: np.ndarray, frac: float = 0.3) -> Crop:
    """The window whose valid ground truth is farthest on average."""
    d = np.asarray(gt_depth_m, dtype=np.float32)
    valid = np.isfinite(d) & (d > 0)
    h, w = d.shape
    cw, ch = _crop_size(h, w, frac)
    if not valid.any():
        return w - cw, 0, cw, ch
    score = np.where(valid, d, 0.0)
    return _best_window(score, cw, ch)


def _inv(depth: np.ndarray) -> np.ndarray:
    d = np.asarray(depth, dtype=np.float64)
    out = np.zeros_like(d)
    ok = np.isfinite(d) & (d > 0)
    out[ok] = 1.0 / d[ok]
    return out


def write_figure(samples: Sequence[FigureSample], model_labels: Sequence[str], path: str | Path,
                 dpi: int = 100) -> Path:
    """Render the figure to ``path`` (PNG or PDF by extension), atomically."""

    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure
    from matplotlib.patches import Rectangle

    if not samples:
        raise ValueError("no scene to draw")
    n_models = len(model_labels)
    cols = 2 + 2 * n_models
    rows = 3 * len(samples)
    h, w = samples[0].image_rgb.shape[:2]
    panel_w = 2.6
    panel_h = panel_w * h / w
    fig = Figure(figsize=(panel_w * cols, panel_h * rows + 0.4 * len(samples)), dpi=dpi)
    axes = fig.subplots(rows, cols, squeeze=False)
    for si, s in enumerate(samples):
        gt_inv = _inv(s.gt_depth_m)
        valid = gt_inv > 0
        lo, hi = (np.percentile(gt_inv[valid], [2, 98]) if valid.any() else (0.0, 1.0))
        hi = hi if hi > lo else lo + 1e-6
        W = s.image_rgb.shape[1]
        gt_disp_px_hi = None
        crops = [None, near_boundary_crop(s.gt_depth_m), far_region_crop(s.gt_depth_m)]
        panels: list[tuple[str, np.ndarray, dict]] = [
            ("input", s.image_rgb, {}),
            ("ground truth depth", gt_inv, dict(cmap="magma", vmin=lo, vmax=hi)),
        ]
        for label, disp, depth in zip(model_labels, s.disp_frac, s.depth_m):
            disp_px = disp * W
            gt_disp_px_hi = float(np.percentile(disp_px, 98))
            panels.append((f"{label}\ndisparity (px)", disp_px, dict(cmap="magma", vmin=0, vmax=max(gt_disp_px_hi, 1e-6))))
            panels.append((f"{label}\ndepth", _inv(depth), dict(cmap="magma", vmin=lo, vmax=hi)))
        for r, crop in enumerate(crops):
            row = 3 * si + r
            for c, (title, img, kw) in enumerate(panels):
                ax = axes[row][c]
                ax.set_xticks([])
                ax.set_yticks([])
                if crop is None:
                    ax.imshow(img, interpolation="nearest", **kw)
                    if r == 0:
                        ax.set_title(title if si == 0 else "", fontsize=8)
                    for (x0, y0, cw, ch), color in zip(crops[1:], ("cyan", "lime")):
                        ax.add_patch(Rectangle((x0 - 0.5, y0 - 0.5), cw, ch, fill=False, edgecolor=color, linewidth=1.2))
                else:
                    x0, y0, cw, ch = crop
                    ax.imshow(img[y0 : y0 + ch, x0 : x0 + cw], interpolation="nearest", **kw)
                if c == 0:
                    ax.set_ylabel([s.key, "near boundary", "far region"][r], fontsize=8)
    fig.suptitle("input, ground truth, and each model's disparity and depth (depth shown as 1/depth, one scale per scene; "
                 "cyan: near-boundary crop, green: far crop)", fontsize=9)
    fig.tight_layout()
    buf = io.BytesIO()
    path = Path(path)
    fig.savefig(buf, format=path.suffix.lstrip(".") or "png")
    return atomic_write_bytes(path, buf.getvalue())
