"""Score the snapshots of one training run (copies of its last.pt taken at the learning-curve
points) on a benchmark's test split, with the prior rows, and draw its learning curve beside
curves of an earlier benchmark (its learning_curves.json) on the same data and split.

    python docs/bench/experiments/snapshot_curve.py --data D --split-file OUT/split.json \
        --name "single(wide), fast recipe" --beside docs/bench/small-objects-cpu-10k-paper/learning_curves.json \
        --beside-methods "single(wide)" --beside-suffix ", paper recipe" --out OUT/curve snap/sw-fast-step*.pt

The split file gives the test scenes and the scenes the priors are fitted on, so with the earlier
benchmark's split the prior rows must equal its own (the script prints both to check).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import torch

from mbrig.tools.depth_curves import write_curves
from mbrig.train.eval_report import EvalConfig, evaluate_runs
from mbrig.train.predict import load_model


def _beside(path: str | None, methods: str, suffix: str) -> tuple[dict[str, list], dict[str, float], str]:
    """The named curves of an earlier learning_curves.json (renamed with ``suffix``), its priors'
    full-range abs_rel and the full range's label."""
    if not path:
        return {}, {}, ""
    data = json.loads(Path(path).read_text(encoding="utf-8"))
    names = [m.strip() for m in methods.split(",") if m.strip()]
    full = data["full_range"]
    priors = {m: r[full]["abs_rel"] for m, r in data["references"].items()}
    return {f"{m}{suffix}": data["curves"][m] for m in names}, priors, full


def score_snapshots(snapshots: list[str], name: str, data: str, split_file: str, out: str, *, title: str):
    """Score the snapshots on the split's test scenes with the prior rows (``mbrig eval
    --references``); returns (the report, the curve points in images-seen order)."""
    loaded = sorted((load_model(p) for p in snapshots), key=lambda m: int(m.extra["meta"].get("images_seen", 0)))
    seen = [int(m.extra["meta"].get("images_seen", 0)) for m in loaded]
    steps = [int(m.extra["meta"].get("step", 0)) for m in loaded]
    models = [dataclasses.replace(m, label=f"{name} @ {n}") for m, n in zip(loaded, seen)]
    report = evaluate_runs(models, [data], out, EvalConfig(split_file=split_file, figure_scenes=0), references=True,
                           title=title)
    points = []
    for model, n, step in zip(models, seen, steps):
        ranges = {r.depth_range.label: {**r.metrics, "n_images": r.n_images}
                  for r in report.result.rows if r.label == model.label and not r.pp}
        points.append({"step": step, "images_seen": n, "ranges": ranges})
    return report, points


def score_parser() -> argparse.ArgumentParser:
    """The arguments of :func:`score_snapshots`: --data, --split-file, --name, --out, snapshots."""
    ap = argparse.ArgumentParser()
    for flag in ("--data", "--split-file", "--name", "--out"):
        ap.add_argument(flag, required=True)
    ap.add_argument("snapshots", nargs="+")
    return ap


def main() -> None:
    ap = score_parser()
    ap.add_argument("--beside", help="an earlier benchmark's learning_curves.json")
    ap.add_argument("--beside-methods", default="", help="comma list of its methods to draw")
    ap.add_argument("--beside-suffix", default="", help="appended to their names")
    a = ap.parse_args()
    torch.set_num_threads(2)
    report, points = score_snapshots(a.snapshots, a.name, a.data, a.split_file, a.out,
                                     title=f"{a.name}: abs_rel at each learning-curve point")
    res = report.result
    curves, earlier_priors, full = _beside(a.beside, a.beside_methods, a.beside_suffix)
    write_curves(Path(a.out), {a.name: points, **curves}, res,
                 title=f"{a.name} (ResNet-18, 128x256): test split of the benchmark")
    print(report.markdown)
    for method, earlier in earlier_priors.items():
        here = [r.metrics["abs_rel"] for r in res.rows if r.method == method and not r.pp and r.depth_range.label == full]
        print(f"prior check {method} ({full}): earlier {earlier:.4f}, here {', '.join(f'{v:.4f}' for v in here)}")
    print(f"wrote {report.md_path} and {Path(a.out) / 'learning_curves.png'}")


if __name__ == "__main__":
    main()
