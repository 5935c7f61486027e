"""Capture range on near pixels: the mean photometric loss over a benchmark's near pixels when the whole near
region is at s x its true disparity, at full resolution (monodepth2 / full_res_loss) and at pyramid scales 1-3
(the paper's per-scale loss), normalised to s = 1; ``--levels 6`` adds 1/16 and 1/32 (the recipe's
``coarse_scales``). A loss that keeps falling from where the models sit (s ~ 0.2)
to s = 1 pulls the network towards the truth.

    python docs/bench/experiments/near_basin.py --data OUT/data/small-objects-256x128-seed0 --split-file OUT/split.json \
        --near 0.15-0.5 --pair wide
    python docs/bench/experiments/near_basin.py --data OUT/data/street-256x128-seed0 --split-file OUT/split.json \
        --near 1.6-3 --pair wide --levels 6

Everything outside the near region is at the disparity of ``--rest-m`` (default: the far end of the near range x 3).
The first ``--scenes`` training scenes with at least 50 near pixels are used. The first table of
docs/bench/recipes-and-far-bias.md was measured by the first version of this script, on 12 training scenes of an
earlier session's small-objects set, with the rest at 1.5 m.
"""
from __future__ import annotations

import argparse
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from mbrig.train.data import read_depth_m, read_rgb
from mbrig.train.evaluate import select_scenes, session_geometry
from mbrig.train.losses import appearance_map, scale_pyramid
from mbrig.train.metrics import parse_ranges
from mbrig.train.warp import reconstruct_left

__all__ = ["SCALES", "capture_table"]

SCALES: tuple[float, ...] = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0, 1.2, 1.5)


def _tensor(rgb: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(rgb).permute(2, 0, 1)[None].float() / 255.0


def capture_table(data: str, split_file: str, near: str, pair: str = "wide", scenes: int = 12,
                  rest_m: float | None = None, scales: Sequence[float] = SCALES, levels: int = 4) -> dict[str, np.ndarray]:
    """{"full", "1/2", "1/4", "1/8", ...} (``levels`` pyramid levels): the mean loss over near pixels per
    ``scales`` entry, normalised to s = 1."""
    (near_range,) = parse_ranges(near)
    geometry = session_geometry(data)
    baseline_m = geometry.baselines_mm[0 if pair == "small" else 1] / 1000.0
    view = "R1" if pair == "small" else "R2"
    rest = rest_m if rest_m is not None else 3.0 * near_range.max_m
    names = ["full"] + [f"1/{2**j}" for j in range(1, levels)]
    acc = {k: np.zeros(len(scales)) for k in names}
    used = 0
    for scene in select_scenes([data], "train", split_file):
        z = torch.from_numpy(read_depth_m(scene.depth))[None, None]
        mask = ((z > near_range.min_m) & (z < near_range.max_m)).float()
        if mask.sum() < 50:
            continue
        left, right = _tensor(read_rgb(scene.L)), _tensor(read_rgb(getattr(scene, view)))
        f_frac = geometry.at_width(left.shape[-1]).fx_px / left.shape[-1]
        d_true = f_frac * baseline_m / z.clamp(min=near_range.min_m / 2)
        pl, pr = scale_pyramid(left, levels), scale_pyramid(right, levels)
        for k, s in enumerate(scales):
            d = torch.where(mask > 0, s * d_true, torch.full_like(d_true, f_frac * baseline_m / rest))
            m = appearance_map(left, reconstruct_left(right, d)).mean(1, keepdim=True)
            acc["full"][k] += float((m * mask).sum() / mask.sum())
            for j, name in enumerate(names[1:], start=1):
                dj = F.interpolate(d, size=pl[j].shape[-2:], mode="area")
                nj = F.interpolate(mask, size=pl[j].shape[-2:], mode="area")
                mj = appearance_map(pl[j], reconstruct_left(pr[j], dj)).mean(1, keepdim=True)
                acc[name][k] += float((mj * nj).sum() / nj.sum())
        used += 1
        if used >= scenes:
            break
    if not used:
        raise SystemExit(f"no training scene of {data} has 50 pixels in {near_range.label}")
    one = list(scales).index(1.0)
    return {name: v / v[one] for name, v in acc.items()}


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--split-file", required=True)
    ap.add_argument("--near", default="0.15-0.5", help="the near range in m")
    ap.add_argument("--pair", choices=("small", "wide"), default="wide")
    ap.add_argument("--scenes", type=int, default=12)
    ap.add_argument("--rest-m", type=float, default=None, help="depth of everything else (m)")
    ap.add_argument("--levels", type=int, default=4, choices=range(1, 8), metavar="N",
                    help="pyramid levels, full resolution first (default 4, the paper's; 6 adds 1/16 and 1/32)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    table = capture_table(args.data, args.split_file, args.near, args.pair, args.scenes, args.rest_m, levels=args.levels)
    print("| scale | " + " | ".join(f"s={s:g}" for s in SCALES) + " |")
    print("|---|" + "---:|" * len(SCALES))
    for name, v in table.items():
        print(f"| {name} | " + " | ".join(f"{x:.3f}" for x in v) + " |")


if __name__ == "__main__":
    main()
