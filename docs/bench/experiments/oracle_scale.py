"""How far the supervised oracle gets with more scenes and images: score the epoch snapshots of one
oracle run (copies of its last.pt taken at each epoch end) on the bench's 40 test scenes, with the
prior rows, and draw the curve with the project's learning-curve writer.

    python docs/bench/experiments/oracle_scale.py --data D --split-file split240.json \
        --name "supervised (oracle), 1000 scenes" --out OUT snap/oracle-big-epoch*.pt

The split file gives the test scenes and the scenes the priors are fitted on (the 240-scene
bench's 200 training scenes, so the prior rows are those of its tables).
"""
from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import torch

from mbrig.tools.depth_curves import write_curves
from mbrig.train.eval_report import evaluate_runs
from mbrig.train.predict import load_model


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True)
    ap.add_argument("--split-file", required=True)
    ap.add_argument("--name", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("snapshots", nargs="+")
    a = ap.parse_args()
    torch.set_num_threads(1)
    loaded = sorted((load_model(p) for p in a.snapshots), key=lambda m: int(m.extra["meta"].get("images_seen", 0)))
    seen = [int(m.extra["meta"].get("images_seen", 0)) for m in loaded]
    steps = [int(m.extra["meta"].get("step", 0)) for m in loaded]
    models = [dataclasses.replace(m, label=f"{a.name} @ {n}") for m, n in zip(loaded, seen)]
    report = evaluate_runs(models, [a.data], a.out, split_file=a.split_file, figure_scenes=0, references=True,
                           title=f"{a.name}: abs_rel at each epoch end")
    res = report.result
    points = []
    for model, n, step in zip(models, seen, steps):
        ranges = {r.depth_range.label: {**r.metrics, "n_images": r.n_images}
                  for r in res.rows if r.label == model.label and not r.pp}
        points.append({"step": step, "images_seen": n, "ranges": ranges})
    write_curves(Path(a.out), {a.name: points}, res, title=f"{a.name} (ResNet-18, 128x256): test split of 40 scenes")
    print(report.markdown)
    print(f"wrote {report.md_path} and {Path(a.out) / 'learning_curves.png'}")


if __name__ == "__main__":
    main()
