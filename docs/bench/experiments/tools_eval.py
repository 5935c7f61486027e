"""Test-split abs_rel of a run, and the image-free priors (best constant depth, per-pixel median of
the training depths), per range. ``python tools/experiments/tools_eval.py priors`` prints the priors."""
from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

from mbrig.train.checkpoint import load_checkpoint
from mbrig.train.metrics import DepthRange, MetricAccumulator, image_metrics

DATA = Path("/tmp/exp12data/so")
SPLIT = Path("/tmp/exp12data/so_split.json")
RANGES = (DepthRange(0.1, 0.5), DepthRange(0.5, 2.0), DepthRange(0.1, 2.0))


def _ids(part: str) -> list[str]:
    return json.loads(SPLIT.read_text())[part]


def _depth(i: str) -> np.ndarray:
    return cv2.imread(str(DATA / "rectified" / i / "depth.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000.0


def _rgb(i: str) -> torch.Tensor:
    img = cv2.cvtColor(cv2.imread(str(DATA / "rectified" / i / "L.png")), cv2.COLOR_BGR2RGB)
    return torch.from_numpy(img).permute(2, 0, 1)[None].float() / 255.0


def _summarise(acc: MetricAccumulator) -> dict:
    return {f"{r.min_m:g}-{r.max_m:g}": round(acc.mean(r)["abs_rel"], 4) for r in RANGES}


def evaluate_run(run: Path, model_name: str) -> dict:
    model, cfg, meta = load_checkpoint(run)
    model.eval()
    rig = json.loads((DATA / "rig.json").read_text())
    f_frac = rig["K_rect"][0][0] / rig["rect_size"][0]
    b = rig["baselines_mm"][0 if model_name == "single_small" else 1] / 1000.0
    acc = MetricAccumulator()
    disps = []
    with torch.inference_mode():
        for i in _ids("test"):
            d = model.infer(_rgb(i))[0, 0].numpy()
            disps.append(float(np.median(d)))
            pred = f_frac * b / np.maximum(d, 1e-6)
            gt = _depth(i)
            for r in RANGES:
                acc.add(r, image_metrics(pred, gt, r))
    out = _summarise(acc)
    out["median_disp_px"] = round(float(np.median(disps)) * 256, 3)
    return out


def priors() -> dict:
    train = np.stack([_depth(i) for i in _ids("train")])
    med = np.median(train, axis=0)
    res = {}
    acc = MetricAccumulator()
    for i in _ids("test"):
        for r in RANGES:
            acc.add(r, image_metrics(med, _depth(i), r))
    res["per-pixel median of train depths"] = _summarise(acc)
    best = None
    for c in np.exp(np.linspace(np.log(0.2), np.log(2.0), 60)):
        acc = MetricAccumulator()
        for i in _ids("test"):
            acc.add(RANGES[2], image_metrics(np.full_like(med, c), _depth(i), RANGES[2]))
        v = acc.mean(RANGES[2])["abs_rel"]
        if best is None or v < best[0]:
            best = (v, c)
    acc = MetricAccumulator()
    for i in _ids("test"):
        for r in RANGES:
            acc.add(r, image_metrics(np.full_like(med, best[1]), _depth(i), r))
    res[f"best constant depth ({best[1]:.3f} m, chosen on the full range)"] = _summarise(acc)
    return res


if __name__ == "__main__":
    if sys.argv[1:] == ["priors"]:
        print(json.dumps(priors(), indent=1))
