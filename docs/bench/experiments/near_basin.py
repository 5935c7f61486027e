"""Capture range on near pixels (0.15-0.5 m): mean photometric loss over near pixels of the wide pair
when the whole near region is at s x its true disparity, at full resolution (monodepth2 / full_res_loss)
and at pyramid scales 1-3 (the paper's per-scale loss). A loss that keeps falling from s = 0.2 (where the
models sit: ~1.5 px for 7 px truths) to s = 1 pulls the network towards the truth.
    nice -n 5 .venv/bin/python tools/experiments/near_basin.py
"""
import json
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

torch.set_num_threads(1)
from mbrig.train.losses import appearance_map, scale_pyramid
from mbrig.train.warp import reconstruct_left

DATA = Path("/tmp/exp12data/so")
rig = json.loads((DATA / "rig.json").read_text())
f_frac = rig["K_rect"][0][0] / rig["rect_size"][0]
S = [0.0, 0.2, 0.4, 0.6, 0.8, 1.0, 1.2, 1.5]
acc = {k: np.zeros(len(S)) for k in ("full", "1/2", "1/4", "1/8")}
for i in json.loads((DATA.parent / "so_split.json").read_text())["train"][:12]:
    rd = lambda n: torch.from_numpy(cv2.cvtColor(cv2.imread(str(DATA / "rectified" / i / f"{n}.png")), cv2.COLOR_BGR2RGB)).permute(2, 0, 1)[None].float() / 255  # noqa
    L, R = rd("L"), rd("R2")
    z = torch.from_numpy(cv2.imread(str(DATA / "rectified" / i / "depth.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000)[None, None]
    near = ((z > 0.15) & (z < 0.5)).float()
    if near.sum() < 50:
        continue
    d_true = f_frac * 0.010 / z.clamp(min=0.05)
    far_d = f_frac * 0.010 / 1.5
    pl, pr = scale_pyramid(L, 4), scale_pyramid(R, 4)
    for k, s in enumerate(S):
        d = torch.where(near > 0, s * d_true, torch.full_like(d_true, far_d))
        m = appearance_map(L, reconstruct_left(R, d)).mean(1, keepdim=True)
        acc["full"][k] += float((m * near).sum() / near.sum())
        for j, name in ((1, "1/2"), (2, "1/4"), (3, "1/8")):
            dj = F.interpolate(d, size=pl[j].shape[-2:], mode="area")
            nj = F.interpolate(near, size=pl[j].shape[-2:], mode="area")
            mj = appearance_map(pl[j], reconstruct_left(pr[j], dj)).mean(1, keepdim=True)
            acc[name][k] += float((mj * nj).sum() / nj.sum())
print("| scale | " + " | ".join(f"s={s:g}" for s in S) + " |")
print("|---|" + "---:|" * len(S))
for name, v in acc.items():
    v = v / v[S.index(1.0)]
    print(f"| {name} | " + " | ".join(f"{x:.3f}" for x in v) + " |")
