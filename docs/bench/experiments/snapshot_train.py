"""Train one model of a benchmark outside `mbrig bench depth`, on the benchmark's rendered data and
split and at its saved settings, keeping a copy of ``last.pt`` at each of its learning-curve points.
Score the copies with snapshot_curve.py.

    python docs/bench/experiments/snapshot_train.py --bench OUT/so-fast-10k --model multi \
        --run OUT/mu-fast --snapshots OUT/snap/mu-fast
    python docs/bench/experiments/snapshot_train.py --bench OUT/so-fast-10k --model single --pair small \
        --run OUT/ss-fast --snapshots OUT/snap/ss-fast --dry-run     # print the commands only
    # add --no-progress when the output goes to a log file; --train-seed N for a second run on the same data

It runs `mbrig train` once per curve point: the first with --out and --max-steps, the others with
--resume and --max-steps, so an interrupted run (a session that ended) goes on where its last.pt is.
Points whose snapshot exists are skipped; a snapshot is written under a temporary name and renamed.
Used when the whole benchmark is too long for one sitting on a slow machine: each model can then be
trained on its own, with the same data, split and settings as the benchmark's.
"""
from __future__ import annotations

import argparse
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

from mbrig.tools.bench.depth_plan import data_dir
from mbrig.tools.depth_curves import curve_steps
from mbrig.tools.depth_experiment import TrainBudget
from mbrig.tools.recipe_flags import switches_text


def train_flags(bench: Path, model: str, pair: str | None) -> tuple[list[str], int]:
    """The `mbrig train` flags of one model at the saved settings of the benchmark in ``bench`` (the
    oracle with its own recipe, as the benchmark trains it), and the run's total optimiser steps."""
    saved = json.loads((bench / "bench_depth.json").read_text(encoding="utf-8"))["settings"]
    b = TrainBudget.from_saved(saved["budget_settings"])
    split = bench / "train_split.json"  # the trainer's split (no val pass); benchmarks before three splits: split.json
    split = split if split.is_file() else bench / "split.json"
    n_train = len(json.loads(split.read_text(encoding="utf-8"))["train"])
    recipe, switches = b.recipe_for(model)
    flags = ["--data", str(data_dir(bench, saved["preset"], b)), "--model", model, *(["--pair", pair] if pair else []),
             "--encoder", b.encoder, "--size", f"{b.height}x{b.width}", "--batch", str(b.batch),
             "--epochs", str(b.epochs), "--near-m", str(b.near_m), "--split", str(split),
             "--val-fraction", "0", "--test-fraction", "0", "--workers", str(b.workers), "--threads", str(b.threads),
             "--recipe", recipe, *switches_text(switches).split(), "--log-every", "1", "--seed", str(b.seed)]
    return flags, b.epochs * math.ceil(n_train / b.batch)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bench", required=True, type=Path, help="the benchmark's folder (bench_depth.json, split.json, data/)")
    ap.add_argument("--model", required=True, choices=("multi", "single", "supervised"))
    ap.add_argument("--pair", choices=("small", "wide"))
    ap.add_argument("--run", required=True, type=Path, help="the training run's folder")
    ap.add_argument("--snapshots", required=True, help="snapshot prefix: PREFIX-stepN.pt")
    ap.add_argument("--train-seed", type=int, default=None,
                    help="the training's seed (initial weights, batch order, augmentation) instead of the benchmark's; "
                         "the data and split stay the benchmark's (a second run, to measure the run-to-run spread)")
    ap.add_argument("--mbrig", default=str(Path(sys.executable).with_name("mbrig")))
    ap.add_argument("--no-progress", action="store_true", help="no progress bar (for a log file)")
    ap.add_argument("--dry-run", action="store_true", help="print the `mbrig train` commands only")
    args = ap.parse_args(argv)
    flags, total = train_flags(args.bench, args.model, args.pair)
    if args.train_seed is not None:
        flags[flags.index("--seed") + 1] = str(args.train_seed)
    quiet = ["--no-progress"] if args.no_progress else []
    Path(args.snapshots).parent.mkdir(parents=True, exist_ok=True)
    started = (args.run / "last.pt").exists()
    for step in curve_steps(total):
        snap = Path(f"{args.snapshots}-step{step}.pt")
        if snap.exists():
            continue
        if started:
            cmd = [args.mbrig, "train", "--data", flags[1], "--resume", str(args.run), "--max-steps", str(step), *quiet]
        else:
            cmd = [args.mbrig, "train", *flags, *quiet, "--max-steps", str(step), "--out", str(args.run)]
        print(" ".join(cmd), flush=True)
        started = True
        if args.dry_run:
            continue
        subprocess.run(cmd, check=True)
        tmp = snap.with_name(snap.name + ".tmp")
        shutil.copyfile(args.run / "last.pt", tmp)
        tmp.replace(snap)
        print(f"step {step} of {total}: {snap}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
