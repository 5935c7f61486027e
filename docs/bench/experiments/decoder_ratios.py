"""What each decoder of a multi-baseline run predicts, per true-depth bin, on a benchmark's test scenes.

    python docs/bench/experiments/decoder_ratios.py --data OUT/data/street-256x128-seed0 --split-file OUT/split.json \
        --bins 1.6,3,5,10 OUT/runs/multi

The whole model of the checkpoint (all decoders, not the inference graph) runs on each test image at full
resolution. Per bin it prints the median of each output over the true wide-pair disparity: decoder 1's d_s times
r (the baseline ratio, so on the wide pair's scale), decoder 2's d_l and d_r, decoder 3's d_m (what inference
uses), and the share of pixels with the occlusion mask M = 1 (where the distillation pulls d_m towards r d_s).
"""
from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from mbrig.train.checkpoint import load_checkpoint
from mbrig.train.data import read_depth_m, read_rgb
from mbrig.train.evaluate import select_scenes, session_geometry
from mbrig.train.geometry import disparity_from_depth
from mbrig.train.references import valid_depth
from mbrig.train.warp import occlusion_mask

from depth_bins import add_set_args, parse_edges  # this folder's script: run as python docs/bench/experiments/decoder_ratios.py

__all__ = ["OUTPUTS", "decoder_ratios"]

OUTPUTS: tuple[str, ...] = ("r d_s", "d_l", "d_r", "d_m", "M=1")


def decoder_ratios(run: str, data: str, split_file: str, edges: Sequence[float]) -> list[dict[str, float]]:
    """Per bin: {"lo", "hi", "pixels", and each of OUTPUTS}: medians of output / true wide disparity, M's share."""
    path = Path(run) / "last.pt" if Path(run).is_dir() else Path(run)  # model.pt holds decoder 3 only
    model, cfg, _ = load_checkpoint(path)
    if cfg.model.kind != "multi":
        raise SystemExit(f"{run}: a {cfg.model.kind} model; this script reads the decoders of a multi one")
    model.eval()
    geometry = session_geometry(data)
    ratio = cfg.model.baseline_ratio
    threshold = cfg.loss.occlusion_threshold_px
    acc: dict[str, list[list[np.ndarray]]] = {k: [[] for _ in edges[:-1]] for k in OUTPUTS}
    for scene in select_scenes([data], "test", split_file):
        image = read_rgb(scene.L)
        gt = read_depth_m(scene.depth)
        valid = valid_depth(gt)
        geo = geometry.at_width(gt.shape[1])
        true = disparity_from_depth(np.where(valid, gt, 1.0), fx_px=geo.fx_px, width_px=gt.shape[1],
                                    baseline_m=geo.baselines_mm[1] / 1000.0)
        x = torch.from_numpy(image).permute(2, 0, 1)[None].float() / 255.0
        with torch.no_grad():
            out = model(x)
        mask = occlusion_mask(out["d_l"][0], out["d_r"][0], gt.shape[1], threshold)[0, 0].numpy()
        values = {"r d_s": ratio * out["d_s"][0][0, 0].numpy(), "d_l": out["d_l"][0][0, 0].numpy(),
                  "d_r": out["d_r"][0][0, 0].numpy(), "d_m": out["d_m"][0][0, 0].numpy()}
        which = np.digitize(gt, edges) - 1
        for b in range(len(edges) - 1):
            sel = valid & (which == b)
            if not sel.any():
                continue
            for k, v in values.items():
                acc[k][b].append(v[sel] / true[sel])
            acc["M=1"][b].append(mask[sel])
    rows = []
    for b in range(len(edges) - 1):
        row: dict[str, float] = {"lo": edges[b], "hi": edges[b + 1],
                                 "pixels": float(sum(a.size for a in acc["M=1"][b]))}
        for k in OUTPUTS:
            v = np.concatenate(acc[k][b]) if acc[k][b] else np.array([np.nan])
            row[k] = float(np.mean(v) if k == "M=1" else np.median(v))
        rows.append(row)
    return rows


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_set_args(ap)
    ap.add_argument("run")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    edges = parse_edges(args.bins)
    print("| true depth (m) | pixels | " + " | ".join(f"{k} / true" if k != "M=1" else "M = 1" for k in OUTPUTS) + " |")
    print("|---|---:|" + "---:|" * len(OUTPUTS))
    for r in decoder_ratios(args.run, args.data, args.split_file, edges):
        cells = " | ".join(f"{100 * r[k]:.0f} %" if k == "M=1" else f"{r[k]:.2f}" for k in OUTPUTS)
        print(f"| {r['lo']:g}-{r['hi']:g} | {int(r['pixels'])} | {cells} |")


if __name__ == "__main__":
    main()
