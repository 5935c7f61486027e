"""``mbrig bench depth``: the paper's experiment on the virtual rig, with a verdict over seeds.

Renders a virtual-rig set (``small-objects`` and ``cluttered``: stage positions 0, 2, 10 mm;
``street``: 0, 100, 540 mm, the paper's 10 cm / 54 cm), rectified by construction with exact depth,
splits it by scene into train, validation and test, trains the multi-baseline model and the
single-baseline models single(small) and single(wide) with the same budget (same encoder, size,
batch, epochs and scenes, so the same images seen) once per training seed (``--train-seeds``),
scores every run once on the test split per depth range with and without +pp (the paper's Table
I), and gives the verdict: each of the paper's comparisons as a ratio with a 95 % paired bootstrap
interval over seeds x test scenes, and one word per goal (:mod:`mbrig.tools.bench.depth_verdict`).

Budgets: ``cpu``: 1300 scenes (1000 train, 100 validation, 200 test) at 128x256, ResNet-18 encoder,
batch 4, 10 epochs = 10000 images per model and seed (about 75 min per seed for the three models
with two 1-thread workers on 2 AVX-512 cores). ``gpu``: the paper's settings, VGG encoder at 256x512,
batch 8, Adam 1e-4 with the step schedule, colour augmentation, on 2100 scenes (1800 train, 100
validation, 200 test) for 30 epochs = 54000 images per model (the paper: 70 epochs of 5800 scenes).
``--tiny`` is a smoke test; ``--scenes``, ``--val-scenes``, ``--test-scenes``, ``--epochs``,
``--size``, ``--encoder``, ``--batch`` override any budget.

References in the table, scored by the same code on the same test scenes: ``prior (per-pixel
median)`` and ``prior (best constant)``, fitted on the training split's depth maps and never
looking at the test image (:mod:`mbrig.train.references`), and ``supervised (oracle)``, the single
network trained with the same budget on the ground-truth disparity (:mod:`mbrig.train.supervised`;
``--no-supervised`` leaves it out), which bounds what the budget allows.

Learning curves: every model is trained in segments and scored on the validation split at fixed
points of images seen (:mod:`mbrig.tools.depth_curves`); OUT/eval/learning_curves.png, .csv, .json,
with per-scene rows. ``--resume OUT`` continues an interrupted benchmark, adds seeds
(``--train-seeds``) or models (``--models``, ``supervised`` for the oracle), or with ``--epochs N``
extends a finished one (the added steps run at the schedule's final rate; the output says so);
``--score-only`` scores the finished seeds.

Targets (goals, never asserted): multi's abs_rel over the full range >= 24 % lower than the best
single model's; its near-range abs_rel within 5 % of single(small)'s and its far-range abs_rel
within 5 % of single(wide)'s.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import shutil
import time
from pathlib import Path
from typing import Any

from mbrig.errors import UsageError
from mbrig.fileio import atomic_write_json
from mbrig.formats.rectified import RectifiedSet
from mbrig.formats.run import SPLIT_FILE
from mbrig.sim.stats import summary_line, virtual_set_stats
from mbrig.tools.bench.depth_jobs import Job, JobSetup, default_parallel, finished_run, job_list, load_curves, run_jobs
from mbrig.tools.bench.depth_plan import (
    MARKER,
    PRESET_POSITIONS_MM,
    Plan,
    data_dir,
    models_text,
    resume_plan,
    settings_plan,
)
from mbrig.tools.bench.depth_report import SCORE_ONLY_NOTE, curve_references, evaluate_seeds, report
from mbrig.tools.cmd_eval import pick_device
from mbrig.tools.depth_curves import write_curves
from mbrig.tools.depth_experiment import SUPERVISED, write_three_way_split
from mbrig.tools.recipe_flags import add_switches
from mbrig.train.eval_report import fit_references
from mbrig.train.virtual_sets import SetWriting, write_virtual_set

__all__ = ["HELP", "DESCRIPTION", "EPILOG", "register", "run"]

log = logging.getLogger(__name__)

HELP = "the paper's comparison on the virtual rig: multi vs single(small) and single(wide), per depth range"
DESCRIPTION = __doc__
EPILOG = """\
examples:
  mbrig bench depth --tiny --train-seeds 0,1              # smoke test: per-seed rows, intervals, words
  mbrig bench depth --preset small-objects --budget cpu --train-seeds 0,1,2
  mbrig bench depth --resume out/bench-depth --score-only # score the seeds finished so far
  mbrig bench depth --preset street --budget gpu --out bench-street
  mbrig bench depth --resume out/bench-depth --epochs 30  # extend a finished benchmark
  mbrig bench depth --resume out/bench-depth --models multi,single_small,single_wide,supervised  # add the oracle
"""


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", choices=tuple(PRESET_POSITIONS_MM), default=None,
                        help="virtual-rig scenes (default small-objects)")
    parser.add_argument("--budget", choices=("cpu", "gpu"), default=None,
                        help="cpu: 10000 images per model and seed, about 75 min per seed on 2 AVX-512 cores; "
                             "gpu: the paper's settings (default: gpu with CUDA, else cpu)")
    parser.add_argument("--tiny", action="store_true", help="smoke test: 10 scenes (6 train, 2 validation, 2 test), 64x128, 1 epoch")
    parser.add_argument("--scenes", type=int, help="scenes to render (train + test)")
    parser.add_argument("--val-scenes", type=int, help="of those, the validation set (learning curves, tuning)")
    parser.add_argument("--test-scenes", type=int, help="of those, the test set (scored once, at the end)")
    parser.add_argument("--train-seeds", metavar="S,S,...", default=None,
                        help="training seeds: each model is trained once per seed on the same data and split "
                             "(default: --seed); with --resume, more seeds extend the set")
    parser.add_argument("--jobs", type=int, default=None,
                        help="training runs side by side in worker processes (default on the CPU: one per core, "
                             "1 thread each, the faster way measured on 2 cores; on CUDA 1)"),
    parser.add_argument("--epochs", type=int, help="epochs per model (with --resume: extend the runs to this many)")
    parser.add_argument("--batch", type=int, help="batch size")
    parser.add_argument("--size", metavar="HxW", help="training size (and render size)")
    parser.add_argument("--encoder", choices=("vgg", "resnet18"), help="encoder of every model")
    parser.add_argument("--models", default=None,
                        help="comma list of multi, single_small, single_wide (default all three), and the "
                             "Monodepth2-style stereo baseline monodepth2_wide (or monodepth2_small): a single model "
                             "with the monodepth2 recipe (full-resolution loss, auto-masking) whatever --recipe; "
                             "with --resume, the saved models and the ones to add (supervised adds the oracle)")
    parser.add_argument("--no-supervised", action="store_true",
                        help="leave out the supervised (oracle) reference (trained on the ground truth, same budget)")
    parser.add_argument("--near-m", type=float, default=None, metavar="Z",
                        help="size the disparity heads to the rig for this nearest depth (default: the preset's, "
                             "0.15 m small-objects, 1.6 m street); 0 keeps the official 0.08 / 0.3 ranges")
    parser.add_argument("--recipe", choices=("paper", "fast"), default=None,
                        help="training recipe of every model (mbrig.train.recipe; default paper)")
    parser.add_argument("--oracle-recipe", choices=("fast", "same"), default=None,
                        help="the supervised oracle's recipe: fast (default: the start, warm-up and 3x rate it "
                             "learns fastest with, whatever --recipe; the budget's bound for both recipes) or same "
                             "(the models' recipe and switches)")
    add_switches(parser.add_argument_group(
        "recipe switches", "each sets one field of mbrig.train.recipe.Recipe on top of --recipe, for every model "
        "(as in mbrig train)"))
    parser.add_argument("--seed", type=int, default=None, help="seed of the scenes (scene i is the preset's scene "
                        "seed+i) and the default training seed (default 0)")
    parser.add_argument("--threads", type=int, default=0,
                        help="torch CPU threads of each training run (default: the cores over --jobs)")
    parser.add_argument("--device", default="auto", help="auto (CUDA when present), cpu or cuda")
    parser.add_argument("--amp", action="store_true", help="mixed precision (CUDA)")
    parser.add_argument("--out", default="out/bench-depth", metavar="DIR",
                        help="where data, runs and the table go (default out/bench-depth)")
    parser.add_argument("--resume", metavar="OUT", default=None,
                        help="continue the benchmark in OUT (interrupted, or finished with --epochs N for more); "
                             "its settings are the saved ones")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace the runs and tables of an earlier benchmark in --out (its rendered data is reused)")
    parser.add_argument("--score-only", action="store_true",
                        help="with --resume: train nothing; score the training seeds whose runs have all finished "
                             "(the others are listed) and write the tables and the verdict")


def _prepare(out: Path, overwrite: bool) -> None:
    """Clear an earlier benchmark's runs and table when ``overwrite`` (the rendered data is kept and
    reused); without it a folder holding them is refused, before anything is removed."""
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not (out / MARKER).is_file():
        raise UsageError(f"--out {out}: the folder is not empty and was not written by `mbrig bench depth`; choose another --out")
    held = [sub for sub in ("runs", "eval") if (out / sub).is_dir()]
    if held and not overwrite:
        raise UsageError(f"--out {out}: holds a benchmark ({', '.join(f'{h}/' for h in held)}); continue it with "
                         f"--resume {out}, choose another --out, or pass --overwrite to replace its runs and tables")
    for sub in held:
        if (out / sub).is_dir():
            shutil.rmtree(out / sub)
    out.mkdir(parents=True, exist_ok=True)



def _data(plan: Plan, progress: bool) -> tuple[Path, tuple[Path, Path], float]:
    """Render (or reuse) the scenes and write the splits: (data folder, (the trainer's split file:
    train and test, no val, so that the trainer runs no validation pass; the three-way split
    file), seconds)."""
    t0 = time.perf_counter()
    b = plan.budget
    data = data_dir(plan.out, plan.preset, b)
    write_virtual_set(data, plan.scenes, preset=plan.preset, size=(b.width, b.height), seed=b.seed,
                      positions_mm=PRESET_POSITIONS_MM[plan.preset], writing=SetWriting(progress=progress, workers=None))
    ids = RectifiedSet(data).scene_names(digits_only=True)[:plan.scenes]
    split = plan.out / SPLIT_FILE
    train, val, test = write_three_way_split(split, ids, plan.val, plan.test)
    train_split = atomic_write_json(plan.out / "train_split.json", {"train": train, "val": [], "test": test})
    seconds = time.perf_counter() - t0
    print(f"  rendered / reused {len(ids)} scenes in {seconds:.1f} s: {data}; they are the preset's scenes "
          f"{b.seed}-{b.seed + plan.scenes - 1} (scene i of --seed N is scene N+i: a set of another --seed overlaps "
          f"this one unless the seeds differ by at least {plan.scenes})")
    stats = virtual_set_stats(data, [int(i) for i in train])
    print(f"  training scenes: {summary_line(stats)}, nearest {stats.depth_min_m:.3f} m (mbrig sim stats)")
    print(f"  split by scene: {len(train)} train ({train[0]}-{train[-1]}), {len(val)} validation"
          + (f" ({val[0]}-{val[-1]})" if val else "") + f", {len(test)} test ({test[0]}-{test[-1]}): {split}")
    return data, (train_split, split), seconds


def _parallel(plan: Plan, n_jobs: int) -> tuple[int, Any, str]:
    """(worker processes, the budget with its threads per run, the line that says which way)."""
    device = pick_device(plan.budget.device)
    workers, threads = default_parallel(n_jobs, device)
    if plan.jobs:
        workers = min(plan.jobs, n_jobs)
        threads = 0 if device.startswith("cuda") else max(1, (os.cpu_count() or 1) // workers)
    if plan.budget.threads:
        threads = plan.budget.threads
    budget = dataclasses.replace(plan.budget, threads=threads)
    how = (f"{workers} training run(s) side by side, {threads or 'default'} thread(s) each"
           + (" (the default on the CPU: two 1-thread runs side by side trained 1.13x more images/s than one 2-thread "
              "run on 2 cores)" if not plan.jobs and workers > 1 else ""))
    return workers, budget, how


def _train_all(plan: Plan, data: Path, splits: tuple[Path, Path], progress: bool) -> tuple[list[Any], dict[str, Any], list[str]]:
    """Train every job (model x training seed, :mod:`mbrig.tools.bench.depth_jobs`), each scored on
    the validation split along the way: (runs in job order, curves {job title: points}, notes)."""
    jobs = job_list(plan.models, plan.train_seeds)
    workers, budget, how = _parallel(plan, len(jobs))
    print(f"  {len(jobs)} training jobs ({', '.join(j.name for j in jobs)}): {how}")
    setup = JobSetup(budget, data, splits[0], splits[1], plan.out, plan.preset, pick_device(plan.budget.device))
    runs, notes = run_jobs(jobs, setup, workers=workers, progress=progress)
    return runs, load_curves(plan.out, jobs), notes


def _finished(plan: Plan) -> tuple[Plan, list[Any], dict[str, Any], list[str]]:
    """``--score-only``: the plan cut to the training seeds whose compared runs have all finished
    (and the oracle when it has), their runs, their curves and a note naming what was left out."""
    compared = [m for m in plan.models if m != SUPERVISED]
    seeds = tuple(s for s in plan.train_seeds if all(finished_run(plan.out, Job(s, m)) for m in compared))
    if not seeds:
        raise UsageError(f"--score-only: no training seed of {plan.out} has all of its runs finished "
                         "(continue it with --resume)")
    models = compared + ([SUPERVISED] if SUPERVISED in plan.models and finished_run(
        plan.out, Job(seeds[0], SUPERVISED)) else [])
    cut = dataclasses.replace(plan, train_seeds=seeds, models=models)
    jobs = job_list(cut.models, seeds)
    left = [j.name for j in job_list(plan.models, plan.train_seeds) if j not in jobs]
    notes = [f"{SCORE_ONLY_NOTE} {','.join(map(str, seeds))}" + (f" only; not finished: {', '.join(left)}" if left else "")]
    for n in notes:
        print(f"  {n}")
    runs = [finished_run(plan.out, j) for j in jobs]
    return cut, runs, load_curves(plan.out, jobs), notes


def run(args: argparse.Namespace) -> int:
    if args.score_only and not args.resume:
        raise UsageError("--score-only scores the finished runs of a benchmark: give --resume OUT")
    plan = resume_plan(args) if args.resume else settings_plan(args)
    if not plan.resumed:
        _prepare(plan.out, args.overwrite)
    elif not (plan.out / MARKER).is_file():
        raise UsageError(f"--resume {plan.out}: not a benchmark folder")
    out, budget, progress = plan.out, plan.budget, not args.no_progress
    atomic_write_json(out / MARKER, {"status": "running", "settings": plan.settings()})
    n_train = plan.scenes - plan.test - plan.val
    print(f"bench depth: preset {plan.preset} (stage positions {', '.join(f'{p:g}' for p in PRESET_POSITIONS_MM[plan.preset])} mm), "
          f"budget {plan.name}" + (f", resumed from {out}" if plan.resumed else ""))
    print(f"  data: {plan.scenes} virtual-rig scenes ({n_train} train, {plan.val} validation, {plan.test} test, split by "
          f"scene), rendered at {budget.width}x{budget.height} with an ideal mount (rectified by construction) and exact depth")
    print(f"  training, the same for every model: {budget.describe(n_train)}; training seeds "
          f"{','.join(map(str, plan.train_seeds))}")
    print(f"  models: {models_text(plan)}; device {budget.device}")
    data, splits, t_render = _data(plan, progress)
    split = splits[1]
    priors = fit_references([data], split)
    print(f"  references: {', '.join(p.method for p in priors)} fitted on the {n_train} training depth maps "
          f"(best constant {priors[1].constant:.4g} m)")
    t1 = time.perf_counter()
    saved = plan
    if args.score_only:
        plan, runs, curves, notes = _finished(plan)
    else:
        try:
            runs, curves, notes = _train_all(plan, data, splits, progress)
        except KeyboardInterrupt:
            print(f"interrupted: continue with `mbrig bench depth --resume {out}`")
            raise
    t_train = time.perf_counter() - t1
    t2 = time.perf_counter()
    title = f"bench depth ({plan.preset}, budget {plan.name})"
    outcome, scene_csv = evaluate_seeds(plan, runs, data, split, priors, title, progress)
    outcome.files["scenes.csv"] = scene_csv
    refs = curve_references(plan, data, split, priors) or outcome.result  # the curves' own (validation) scenes
    outcome.files.update(write_curves(out / "eval", curves, refs, title=title, notes=notes))
    t_eval = time.perf_counter() - t2
    return report(plan, outcome, runs, notes, (t_render, t_train, t_eval), saved=saved)


