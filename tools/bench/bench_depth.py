"""``mbrig bench depth``: the paper's experiment on the virtual rig.

Renders a virtual-rig set (``small-objects``: stage positions 0, 2, 10 mm; ``street``: 0, 100,
540 mm, the paper's 10 cm / 54 cm), rectified by construction with exact depth, splits it by
scene into train and test, trains the multi-baseline model and the single-baseline models
single(small) and single(wide) with the same budget (same encoder, size, batch, epochs and scenes,
so the same images seen), evaluates them per depth range with and without +pp (the paper's Table
I) and draws the qualitative figure. The single models are the baseline measured in the same
process.

Budgets: ``cpu`` (about an hour on 2 idle cores, an estimate from the trainer's images/s):
240 scenes (200 train, 40 test) at 128x256, ResNet-18 encoder, batch 4, 20 epochs = 4000 images
per model. ``gpu``: the paper's settings, VGG encoder at 256x512, batch 8, Adam 1e-4 with the
step schedule, colour augmentation, on 2000 scenes (1800 train, 200 test) for 30 epochs = 54000
images per model (the paper: 70 epochs of 5800 scenes). ``--tiny`` is a smoke test of a few
minutes; ``--scenes``, ``--epochs``, ``--size``, ``--encoder``, ``--batch`` override any budget.

Targets (goals, never asserted): multi's abs_rel over the full range >= 24 % lower than the best
single model's; its near-range abs_rel within 5 % of single(small)'s and its far-range abs_rel
within 5 % of single(wide)'s.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import shutil
import time
from pathlib import Path
from typing import Any

from mbrig.errors import UsageError
from mbrig.imagesize import ImageSize
from mbrig.tools.args import parse_size

__all__ = ["HELP", "DESCRIPTION", "EPILOG", "register", "run", "BUDGETS", "PRESET_POSITIONS_MM", "PRESET_NEAR_M"]

log = logging.getLogger(__name__)

HELP = "the paper's comparison on the virtual rig: multi vs single(small) and single(wide), per depth range"
DESCRIPTION = __doc__
EPILOG = """\
examples:
  mbrig bench depth --tiny                                # smoke test, a few minutes
  mbrig bench depth --preset small-objects --budget cpu   # about an hour on 2 cores
  mbrig bench depth --preset street --budget gpu --out bench-street
"""

PRESET_POSITIONS_MM: dict[str, tuple[float, float, float]] = {"small-objects": (0.0, 2.0, 10.0),
                                                               "street": (0.0, 100.0, 540.0)}

#: name -> (scenes, test scenes, TrainBudget fields)
BUDGETS: dict[str, tuple[int, int, dict[str, Any]]] = {
    "tiny": (8, 2, dict(encoder="resnet18", height=64, width=128, epochs=1, batch=2, workers=0)),
    # 200 train scenes x 15 epochs = 3000 images per model: about 36 min for multi and 12 min for each
    # single model at the rates measured on 2 idle cores (ResNet-18, 128x256: 1.4 and 4.2 images/s)
    "cpu": (240, 40, dict(encoder="resnet18", height=128, width=256, epochs=15, batch=4, workers=0)),
    "gpu": (2000, 200, dict(encoder="vgg", height=256, width=512, epochs=30, batch=8, workers=4)),
}
#: the nearest depth each preset's scenes hold: the disparity heads are sized to it (--near-m)
PRESET_NEAR_M: dict[str, float] = {"small-objects": 0.15, "street": 0.5}
MARKER = "bench_depth.json"


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", choices=tuple(PRESET_POSITIONS_MM), default="small-objects",
                        help="virtual-rig scenes (default small-objects)")
    parser.add_argument("--budget", choices=("cpu", "gpu"), default=None,
                        help="cpu: about 1 h on 2 cores; gpu: the paper's settings (default: gpu with CUDA, else cpu)")
    parser.add_argument("--tiny", action="store_true", help="smoke test: 8 scenes, 64x128, 1 epoch")
    parser.add_argument("--scenes", type=int, help="scenes to render (train + test)")
    parser.add_argument("--test-scenes", type=int, help="of those, the test set")
    parser.add_argument("--epochs", type=int, help="epochs per model")
    parser.add_argument("--batch", type=int, help="batch size")
    parser.add_argument("--size", metavar="HxW", help="training size (and render size)")
    parser.add_argument("--encoder", choices=("vgg", "resnet18"), help="encoder of every model")
    parser.add_argument("--models", default="multi,single_small,single_wide",
                        help="comma list of multi, single_small, single_wide (default all three)")
    parser.add_argument("--near-m", type=float, default=None, metavar="Z",
                        help="size the disparity heads to the rig for this nearest depth (default: the preset's, "
                             "0.15 m small-objects, 0.5 m street); 0 keeps the official 0.08 / 0.3 ranges")
    parser.add_argument("--seed", type=int, default=0, help="seed of the scenes and the training (default 0)")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--device", default="auto", help="auto (CUDA when present), cpu or cuda")
    parser.add_argument("--amp", action="store_true", help="mixed precision (CUDA)")
    parser.add_argument("--out", default="out/bench-depth", metavar="DIR",
                        help="where data, runs and the table go (default out/bench-depth)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def _settings(args: argparse.Namespace) -> tuple[str, int, int, Any, list[Any]]:
    import torch

    from mbrig.tools.depth_experiment import MODELS_ALL, TrainBudget, replace_budget
    from mbrig.train.config import input_multiple

    if args.tiny:
        name = "tiny"
    else:
        name = args.budget or ("gpu" if torch.cuda.is_available() else "cpu")
    scenes, test, fields = BUDGETS[name]
    scenes = args.scenes if args.scenes is not None else scenes
    test = args.test_scenes if args.test_scenes is not None else min(test, max(1, scenes // 4))
    if scenes < 2 or not 1 <= test < scenes:
        raise UsageError(f"--scenes {scenes} / --test-scenes {test}: need >= 2 scenes and 1 <= test < scenes")
    size = parse_size(args.size)
    budget = replace_budget(TrainBudget(**fields), epochs=args.epochs, batch=args.batch, encoder=args.encoder,
                            height=size[0] if size else None, width=size[1] if size else None, threads=args.threads,
                            device=args.device, amp=args.amp or None, seed=args.seed)
    near_m = PRESET_NEAR_M[args.preset] if args.near_m is None else args.near_m
    if near_m < 0:
        raise UsageError(f"--near-m {near_m}: give the nearest depth in m (> 0), or 0 for the official head ranges")
    budget = dataclasses.replace(budget, near_m=near_m or None)
    if budget.epochs < 1 or budget.batch < 1:
        raise UsageError("--epochs and --batch must be >= 1")
    multiple = input_multiple(budget.encoder)
    if not ImageSize(budget.height, budget.width).divisible_by(multiple):
        raise UsageError(f"--size {budget.height}x{budget.width}: the {budget.encoder} encoder needs both sides "
                         f"divisible by {multiple}")
    by_name = {m.name: m for m in MODELS_ALL}
    models = []
    for m in (s.strip() for s in args.models.split(",") if s.strip()):
        if m not in by_name:
            raise UsageError(f"--models: {m!r} is unknown; use multi, single_small, single_wide")
        models.append(by_name[m])
    if not any(m.kind == "multi" for m in models) or not any(m.kind == "single" for m in models):
        raise UsageError("--models needs multi and at least one single model (the comparison)")
    return name, scenes, test, budget, models


def _prepare(out: Path) -> None:
    """Clear an earlier benchmark's runs and table (the rendered data is kept and reused)."""
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not (out / MARKER).is_file():
        raise UsageError(f"--out {out}: the folder is not empty and was not written by `mbrig bench depth`; choose another --out")
    for sub in ("runs", "eval"):
        if (out / sub).is_dir():
            shutil.rmtree(out / sub)
    out.mkdir(parents=True, exist_ok=True)


def _range_value(result: Any, model_prefix: str, which: str, pp: bool = False) -> tuple[str, float] | None:
    """abs_rel of the first model whose description starts with ``model_prefix`` in the nearest
    ("near") or the farthest ("far") range."""
    ranges = sorted(result.ranges, key=lambda r: (r.max_m - r.min_m, r.min_m))
    if len(ranges) < 2:
        return None
    parts = sorted(ranges[:-1], key=lambda r: r.min_m)  # the partial ranges; the widest is the full one
    r = parts[0] if which == "near" else parts[-1]
    for row in result.rows:
        if row.depth_range == r and row.pp == pp and row.model.startswith(model_prefix):
            return r.label, float(row.metrics.get("abs_rel", math.nan))
    return None


def run(args: argparse.Namespace) -> int:
    from mbrig.fileio import atomic_write_json, atomic_write_text
    from mbrig.formats.rectified import RectifiedSet
    from mbrig.tools.depth_experiment import evaluate_test_split, full_range_comparison, train_models, write_split_file
    from mbrig.train.virtual_sets import write_virtual_set

    name, n_scenes, n_test, budget, models = _settings(args)
    out = Path(args.out)
    _prepare(out)
    atomic_write_json(out / MARKER, {"status": "running"})
    positions = PRESET_POSITIONS_MM[args.preset]
    progress = not args.no_progress
    print(f"bench depth: preset {args.preset} (stage positions {', '.join(f'{p:g}' for p in positions)} mm), budget {name}")
    print(f"  data: {n_scenes} virtual-rig scenes ({n_scenes - n_test} train, {n_test} test, split by scene), rendered at "
          f"{budget.width}x{budget.height} with an ideal mount (rectified by construction) and exact depth")
    print(f"  training, the same for every model: {budget.describe(n_scenes - n_test)}")
    print(f"  models: {', '.join(m.title for m in models)}; device {budget.device}")
    t0 = time.perf_counter()
    data = out / "data" / f"{args.preset}-{budget.width}x{budget.height}-seed{args.seed}"
    write_virtual_set(data, n_scenes, preset=args.preset, size=(budget.width, budget.height), seed=args.seed,
                      positions_mm=positions, progress=progress)
    t_render = time.perf_counter() - t0
    ids = RectifiedSet(data).scene_names(digits_only=True)[:n_scenes]
    split = out / "split.json"
    train_ids, test_ids = write_split_file(split, ids, n_test)
    print(f"  rendered / reused {len(ids)} scenes in {t_render:.1f} s: {data}")
    t1 = time.perf_counter()
    runs = train_models(models, budget, [data], split, out / "runs", progress=progress)
    t_train = time.perf_counter() - t1
    t2 = time.perf_counter()
    outcome = evaluate_test_split(runs, [data], split, out / "eval", ranges=args.preset, pp=True, figure_scenes=2,
                            device=budget.device, title=f"bench depth ({args.preset}, budget {name})",
                            progress=progress)
    t_eval = time.perf_counter() - t2
    print("")
    print(outcome.table_md)
    for n in outcome.notes:
        print(f"- {n}")
    print(f"timing: render {t_render:.0f} s, training {t_train:.0f} s "
          f"({', '.join(f'{r.spec.title} {r.seconds:.0f} s' for r in runs)}), evaluation {t_eval:.0f} s")
    for label, path in outcome.files.items():
        print(f"wrote {path}")
    cmp = full_range_comparison(outcome.result)
    cmp_pp = full_range_comparison(outcome.result, pp=True)
    near_m, near_s = _range_value(outcome.result, "multi", "near"), _range_value(outcome.result, "single(small)", "near")
    far_m, far_w = _range_value(outcome.result, "multi", "far"), _range_value(outcome.result, "single(wide)", "far")
    extra = []
    if near_m and near_s and near_s[1] > 0:
        extra.append(f"near {near_m[0]}: multi/single(small) {near_m[1] / near_s[1]:.3f} (target <= 1.05)")
    if far_m and far_w and far_w[1] > 0:
        extra.append(f"far {far_m[0]}: multi/single(wide) {far_m[1] / far_w[1]:.3f} (target <= 1.05)")
    for line in extra:
        print(line)
    images = runs[0].images_seen if runs else 0
    summary = {"preset": args.preset, "budget": name, "scenes": n_scenes, "test_scenes": n_test,
               "budget_settings": dataclasses.asdict(budget), "images_per_model": [r.images_seen for r in runs],
               "seconds": {"render": t_render, "train": t_train, "eval": t_eval},
               "comparison": cmp, "comparison_pp": cmp_pp, "near_far": extra, "status": "done"}
    atomic_write_json(out / MARKER, summary)
    md = (f"# bench depth: {args.preset}, budget {name}\n\n"
          f"Command: `mbrig bench depth --preset {args.preset}" + (" --tiny" if args.tiny else f" --budget {name}") + "`\n\n"
          f"{n_scenes - n_test} train / {n_test} test scenes; {budget.describe(n_scenes - n_test)}.\n\n"
          f"{outcome.table_md}\n" + "".join(f"- {n}\n" for n in outcome.notes + extra))
    atomic_write_text(out / "eval" / "bench_depth.md", md)
    if cmp is None:
        print(f"SUMMARY depth: no comparison (no finite full-range abs_rel); budget {name}, {args.preset}")
        return 1
    pp_text = "" if cmp_pp is None else f"; +pp ratio {cmp_pp['ratio']:.3f}"
    pct = cmp["lower_pct"]
    change = f"{pct:.1f} % lower" if pct >= 0 else f"{-pct:.1f} % higher"
    print(f"SUMMARY depth: full range {cmp['range']} abs_rel multi {cmp['multi']:.4f} vs best single "
          f"{cmp['best_single_name']} {cmp['best_single']:.4f}: ratio {cmp['ratio']:.3f} "
          f"({change}; target >= 24 % lower){pp_text}; {args.preset}, budget {name}, "
          f"{images} images per model")
    return 0
