"""Where a full-range abs_rel comes from: each model's error per ground-truth depth bin.

    python docs/bench/experiments/depth_bins.py --data OUT/data/street-256x128-seed0 --split-file OUT/split.json \
        --full 0.1-80 --bins 1.6,3,5,10,20,40,80 OUT/runs/multi OUT/runs/single_small OUT/runs/single_wide

The benchmark's range rows clamp each prediction to the range (`mbrig eval`'s convention), so a near pixel
predicted at 50 m counts as 10 m in the 0.1-10 m row but as 50 m in the 0.1-80 m one: the full range can be
worse than both of its parts. This script clamps to the full range only and splits the pixels of the test
scenes by their true depth. Per bin it prints the share of the pixels, their mean abs_rel (pooled over the
pixels, not averaged per image as the benchmark does), the bin's part of the pooled full-range abs_rel, the
median predicted / true depth, and the shares predicted more than 1.25x too far and too near. The priors
(`mbrig eval --references`, fitted on the split's training scenes) get the same rows.

`--best-of A,B` adds the pooled abs_rel of a predictor that would take, in each bin, the better of runs A and B
(an upper bound on what combining the two baselines per depth can give, for bins this coarse; it needs the true
depth to choose, so no model can be it).
"""
from __future__ import annotations

import argparse
from collections.abc import Sequence

import numpy as np
import torch

from mbrig.train.data import read_depth_m, read_rgb
from mbrig.train.eval_report import fit_references
from mbrig.train.evaluate import select_scenes, session_geometry
from mbrig.train.metrics import parse_ranges
from mbrig.train.predict import infer_disparity, load_model
from mbrig.train.references import valid_depth

__all__ = ["BinTable", "add_set_args", "best_of", "bin_errors", "parse_edges"]


class BinTable:
    """Pooled per-pixel errors of one predictor, split by true depth (``edges`` in m, ascending)."""

    def __init__(self, edges: Sequence[float]) -> None:
        self.edges = np.asarray(edges, dtype=np.float64)
        n = len(self.edges) - 1
        self.count = np.zeros(n)
        self.abs_rel = np.zeros(n)
        self.too_far = np.zeros(n)
        self.too_near = np.zeros(n)
        self.ratios: list[list[np.ndarray]] = [[] for _ in range(n)]

    def add(self, pred_m: np.ndarray, gt_m: np.ndarray) -> None:
        """One image: ``pred_m`` already clamped to the full range; invalid ``gt_m`` (0, saturated) is skipped."""
        valid = valid_depth(gt_m)
        which = np.digitize(gt_m, self.edges) - 1
        for b in range(len(self.count)):
            m = valid & (which == b)
            if not m.any():
                continue
            ratio = pred_m[m] / gt_m[m]
            self.count[b] += m.sum()
            self.abs_rel[b] += np.abs(ratio - 1.0).sum()
            self.too_far[b] += (ratio > 1.25).sum()
            self.too_near[b] += (ratio < 1 / 1.25).sum()
            self.ratios[b].append(ratio.astype(np.float32))

    def rows(self) -> list[dict[str, float]]:
        """Per bin: share of pixels, mean abs_rel, part of the pooled total, median ratio, too far / near."""
        total = max(self.count.sum(), 1.0)
        out = []
        for b in range(len(self.count)):
            n = max(self.count[b], 1.0)
            med = float(np.median(np.concatenate(self.ratios[b]))) if self.ratios[b] else float("nan")
            out.append({"lo": float(self.edges[b]), "hi": float(self.edges[b + 1]), "share": self.count[b] / total,
                        "abs_rel": self.abs_rel[b] / n, "part": self.abs_rel[b] / total, "median_ratio": med,
                        "too_far": self.too_far[b] / n, "too_near": self.too_near[b] / n})
        return out


def best_of(tables: Sequence[BinTable]) -> float:
    """Pooled abs_rel of taking, in each bin, the table with the lowest mean abs_rel there (same bins and pixels)."""
    total = max(tables[0].count.sum(), 1.0)
    parts = np.min(np.stack([t.abs_rel for t in tables]), axis=0)
    return float(parts.sum() / total)


def bin_errors(runs: Sequence[str], data: str, split_file: str, full: str, edges: Sequence[float]) -> dict[str, BinTable]:
    """A :class:`BinTable` per run and per prior on the split's test scenes."""
    (full_range,) = parse_ranges(full)
    models = [load_model(r) for r in runs]
    test = select_scenes([data], "test", split_file)
    priors = fit_references([data], split_file)
    tables = {m.label: BinTable(edges) for m in models} | {p.method: BinTable(edges) for p in priors}
    geometry = session_geometry(data)
    for scene in test:
        image = read_rgb(scene.L)
        gt = read_depth_m(scene.depth)
        geo = geometry.at_width(gt.shape[1])
        for m in models:
            depth = geo.depth(infer_disparity(m, image), m.depth_pair)
            tables[m.label].add(np.clip(depth, full_range.min_m, full_range.max_m), gt)
        for p in priors:
            tables[p.method].add(np.clip(p.predict(gt.shape), full_range.min_m, full_range.max_m), gt)
    return tables


def _markdown(tables: dict[str, BinTable]) -> str:
    lines = ["| method | true depth (m) | pixels | abs_rel | part of the total | median pred/true | > 1.25x too far | "
             "> 1.25x too near |", "|---|---|---:|---:|---:|---:|---:|---:|"]
    for label, table in tables.items():
        rows = table.rows()
        for r in rows:
            lines.append(f"| {label} | {r['lo']:g}-{r['hi']:g} | {100 * r['share']:.1f} % | {r['abs_rel']:.3f} | "
                         f"{r['part']:.3f} | {r['median_ratio']:.2f} | {100 * r['too_far']:.1f} % | "
                         f"{100 * r['too_near']:.1f} % |")
        lines.append(f"| {label} | all (pooled) | 100 % | {sum(r['part'] for r in rows):.3f} | | | | |")
    return "\n".join(lines)


def parse_edges(text: str) -> list[float]:
    """``"1.6,3,5"`` -> ascending bin edges in m; one clear line (SystemExit) on bad input."""
    try:
        edges = [float(x) for x in text.split(",")]
    except ValueError:
        edges = []
    if len(edges) < 2 or any(b <= a for a, b in zip(edges, edges[1:])):
        raise SystemExit(f"--bins {text}: give two or more ascending edges in m, e.g. 1.6,3,5,10")
    return edges


def add_set_args(ap: argparse.ArgumentParser) -> None:
    """The benchmark set's flags of the per-bin scripts: --data, --split-file, --bins."""
    ap.add_argument("--data", required=True, help="the benchmark's rendered set (OUT/data/...)")
    ap.add_argument("--split-file", required=True, help="the benchmark's split.json")
    ap.add_argument("--bins", default="1.6,3,5,10,20,40,80", help="bin edges in m, ascending")


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_set_args(ap)
    ap.add_argument("--full", default="0.1-80", help="the full range the predictions are clamped to (m)")
    ap.add_argument("--best-of", default="", help="comma-separated run labels (folder names) to combine per bin")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("runs", nargs="+")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    edges = parse_edges(args.bins)
    tables = bin_errors(args.runs, args.data, args.split_file, args.full, edges)
    print(_markdown(tables))
    names = [n.strip() for n in args.best_of.split(",") if n.strip()]
    if names:
        missing = [n for n in names if n not in tables]
        if missing:
            raise SystemExit(f"--best-of: {', '.join(missing)} is not a run label; the labels are {', '.join(tables)}")
        print(f"best per bin of {', '.join(names)}: pooled abs_rel {best_of([tables[n] for n in names]):.3f}")


if __name__ == "__main__":
    main()
