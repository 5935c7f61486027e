"""The method's premise on a real translation-stage capture (Middlebury 2001 Venus: L = im2,
R1 = im3 one step, R2 = im6 four steps, the 1:4 of a multi-baseline rig; ground-truth disparity
disp2.png / 8 px for four steps). The photometric loss the trainer uses (mbrig.train.losses:
0.85 (1 - SSIM) / 2 + 0.15 L1, through mbrig.train.warp), with the true disparity scaled by s:

* is lowest at s = 1 for both pairs (self-supervision points at the true depth on real images);
* is far more sharply curved about s = 1 for the wide pair (it resolves depth better);
* leaves more pixels with a large error at the true disparity for the wide pair (occlusions at
  the objects' edges): the two effects the paper's multi-baseline training combines.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from mbrig.train.losses import appearance_map
from mbrig.train.warp import reconstruct_left

SCALES = (0.8, 0.9, 0.95, 1.0, 1.05, 1.1, 1.2)


@pytest.fixture(scope="module")
def venus(test_data):
    folder = test_data / "middlebury2001-venus"

    def rgb(k: int) -> torch.Tensor:
        img = cv2.imread(str(folder / f"im{k}.png"), cv2.IMREAD_COLOR)
        return torch.from_numpy(img[:, :, ::-1].astype(np.float32) / 255.0).permute(2, 0, 1)[None]

    disp = cv2.imread(str(folder / "disp2.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 8.0
    assert disp.shape == (383, 434) and 0.9 * disp.size < np.count_nonzero(disp)
    return rgb(2), {"small": (rgb(3), disp / 4.0), "wide": (rgb(6), disp)}


def _error_maps(venus, pair: str) -> tuple[dict[float, np.ndarray], np.ndarray]:
    """({s: per-pixel photometric error with s x the true disparity}, the pixels scored: valid
    ground truth whose match stays inside the right view up to s = 1.3)."""
    left, views = venus
    right, disp_px = views[pair]
    w = disp_px.shape[1]
    mask = (disp_px > 0) & (np.arange(w)[None, :] - 1.3 * disp_px >= 0)
    maps = {}
    for s in SCALES:
        estimate = reconstruct_left(right, torch.from_numpy(s * disp_px / w)[None, None])
        maps[s] = appearance_map(left, estimate).mean(1)[0].numpy()
    return maps, mask


@pytest.mark.parametrize("pair", ["small", "wide"])
def test_the_photometric_loss_is_lowest_at_the_true_disparity(venus, pair):
    maps, mask = _error_maps(venus, pair)
    loss = {s: float(m[mask].mean()) for s, m in maps.items()}
    assert min(loss, key=loss.get) == 1.0, loss


def test_the_wide_pair_resolves_depth_more_sharply_and_errs_more_at_occlusions(venus):
    curvature, large = {}, {}
    for pair in ("small", "wide"):
        maps, mask = _error_maps(venus, pair)
        loss = {s: float(m[mask].mean()) for s, m in maps.items()}
        curvature[pair] = loss[0.9] + loss[1.1] - 2 * loss[1.0]
        large[pair] = float((maps[1.0][mask] > 0.2).mean())  # measured: 0.5 % small, 2.0 % wide
    assert curvature["wide"] > 4 * curvature["small"] > 0, curvature  # measured: about 8x
    assert large["wide"] > 2 * large["small"], large  # measured: about 3.8x
