"""How far the supervised oracle gets with more scenes and images: score the epoch snapshots of one
oracle run (copies of its last.pt taken at each epoch end) on the bench's 40 test scenes, with the
prior rows, and draw the curve with the project's learning-curve writer.

    python docs/bench/experiments/oracle_scale.py --data D --split-file split240.json \
        --name "supervised (oracle), 1000 scenes" --out OUT snap/oracle-big-epoch*.pt

The split file gives the test scenes and the scenes the priors are fitted on (the 240-scene
bench's 200 training scenes, so the prior rows are those of its tables).
"""
from __future__ import annotations

from pathlib import Path

import torch

from mbrig.tools.depth_curves import write_curves
from snapshot_curve import score_parser, score_snapshots  # this folder: the script's own directory is on sys.path


def main() -> None:
    a = score_parser().parse_args()
    torch.set_num_threads(1)
    report, points = score_snapshots(a.snapshots, a.name, a.data, a.split_file, a.out,
                                     title=f"{a.name}: abs_rel at each epoch end")
    write_curves(Path(a.out), {a.name: points}, report.result,
                 title=f"{a.name} (ResNet-18, 128x256): test split of 40 scenes")
    print(report.markdown)
    print(f"wrote {report.md_path} and {Path(a.out) / 'learning_curves.png'}")


if __name__ == "__main__":
    main()
