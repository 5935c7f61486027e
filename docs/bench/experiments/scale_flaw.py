"""Issue 12 point (a): per scale, the single(wide) photometric term (L from R2) at the trained model's
disparity vs at the true disparity, with the paper's per-scale loss and with full_res_loss.
    nice -n 5 .venv/bin/python tools/experiments/scale_flaw.py /tmp/exp12runs/A_sw_paper
"""
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

torch.set_num_threads(1)
from mbrig.train.checkpoint import load_checkpoint
from mbrig.train.losses import appearance_loss, scale_pyramid
from mbrig.train.recipe import upsample_disp
from mbrig.train.warp import reconstruct_left

DATA = Path("/tmp/exp12data/so")
rig = json.loads((DATA / "rig.json").read_text())
f_frac = rig["K_rect"][0][0] / rig["rect_size"][0]
model, _, _ = load_checkpoint(sys.argv[1])
model.eval()
acc = np.zeros((2, 4, 2))  # mode, scale, (model, truth)
for i in json.loads((DATA.parent / "so_split.json").read_text())["train"][:10]:
    rd = lambda n: torch.from_numpy(cv2.cvtColor(cv2.imread(str(DATA / "rectified" / i / f"{n}.png")), cv2.COLOR_BGR2RGB)).permute(2, 0, 1)[None].float() / 255  # noqa
    L, R = rd("L"), rd("R2")
    z = torch.from_numpy(cv2.imread(str(DATA / "rectified" / i / "depth.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000)[None, None]
    true = f_frac * 0.010 / z
    with torch.no_grad():
        out = model(L)["d_l"]
    pl, pr = scale_pyramid(L, 4), scale_pyramid(R, 4)
    for s in range(4):
        t_s = F.interpolate(true, size=pl[s].shape[-2:], mode="area")
        acc[0, s, 0] += float(appearance_loss(pl[s], reconstruct_left(pr[s], out[s])))
        acc[0, s, 1] += float(appearance_loss(pl[s], reconstruct_left(pr[s], t_s)))
        acc[1, s, 0] += float(appearance_loss(L, reconstruct_left(R, upsample_disp(out[s], L.shape[-2:]))))
        acc[1, s, 1] += float(appearance_loss(L, reconstruct_left(R, upsample_disp(t_s, L.shape[-2:]))))
print("| loss | scale | at the model's disparity | at the true disparity (area-resized) |")
print("|---|---:|---:|---:|")
for m, name in enumerate(("paper per-scale", "full_res_loss")):
    for s in range(4):
        print(f"| {name} | 1/{2**s} | {acc[m, s, 0] / 10:.4f} | {acc[m, s, 1] / 10:.4f} |")
