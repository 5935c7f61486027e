"""``mbrig bench depth``: the paper's experiment on the virtual rig.

Renders a virtual-rig set (``small-objects``: stage positions 0, 2, 10 mm; ``street``: 0, 100,
540 mm, the paper's 10 cm / 54 cm), rectified by construction with exact depth, splits it by
scene into train and test, trains the multi-baseline model and the single-baseline models
single(small) and single(wide) with the same budget (same encoder, size, batch, epochs and scenes,
so the same images seen), evaluates them per depth range with and without +pp (the paper's Table
I) and draws the qualitative figure. The single models are the baseline measured in the same
process.

Budgets: ``cpu`` (about 1.5 h on 2 idle AVX-512 cores, 3 h on Zen 3 AVX2 ones, from the times measured per
model in docs/bench/depth-small-objects-cpu-10k.md):
1040 scenes (1000 train, 40 test) at 128x256, ResNet-18 encoder, batch 4, 10 epochs = 10000
images per model. ``gpu``: the paper's settings, VGG encoder at 256x512, batch 8, Adam 1e-4 with the
step schedule, colour augmentation, on 2000 scenes (1800 train, 200 test) for 30 epochs = 54000
images per model (the paper: 70 epochs of 5800 scenes). ``--tiny`` is a smoke test of a few
minutes; ``--scenes``, ``--epochs``, ``--size``, ``--encoder``, ``--batch`` override any budget.

References in the table, scored by the same code on the same test scenes: ``prior (per-pixel
median)`` and ``prior (best constant)``, fitted on the training split's depth maps and never
looking at the test image (:mod:`mbrig.train.references`), and ``supervised (oracle)``, the single
network trained with the same budget on the ground-truth disparity (:mod:`mbrig.train.supervised`;
``--no-supervised`` leaves it out), which bounds what the budget allows.

Learning curves: every model is trained in segments and scored on the test split at fixed points
of images seen (:mod:`mbrig.tools.depth_curves`); OUT/eval/learning_curves.png, .csv, .json.
``--resume OUT`` continues an interrupted benchmark, and with ``--epochs N`` extends a finished
one to N epochs without retraining from zero: the step schedule keeps the total of the budget each
run started with, so the added steps run at its final rate (the output says so).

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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mbrig.errors import UsageError
from mbrig.imagesize import ImageSize
from mbrig.tools.args import parse_size
from mbrig.tools.recipe_flags import SWITCHES, add_switches, given_switches

__all__ = ["HELP", "DESCRIPTION", "EPILOG", "register", "run", "BUDGETS", "PRESET_POSITIONS_MM", "PRESET_NEAR_M", "Plan"]

log = logging.getLogger(__name__)

HELP = "the paper's comparison on the virtual rig: multi vs single(small) and single(wide), per depth range"
DESCRIPTION = __doc__
EPILOG = """\
examples:
  mbrig bench depth --tiny                                # smoke test, a few minutes
  mbrig bench depth --preset small-objects --budget cpu   # 1.5 h on 2 AVX-512 cores, about 3 h on 2 Zen 3 ones
  mbrig bench depth --preset street --budget gpu --out bench-street
  mbrig bench depth --resume out/bench-depth --epochs 30  # extend a finished benchmark
"""

PRESET_POSITIONS_MM: dict[str, tuple[float, float, float]] = {"small-objects": (0.0, 2.0, 10.0),
                                                               "street": (0.0, 100.0, 540.0)}

#: name -> (scenes, test scenes, TrainBudget fields)
BUDGETS: dict[str, tuple[int, int, dict[str, Any]]] = {
    "tiny": (8, 2, dict(encoder="resnet18", height=64, width=128, epochs=1, batch=2, workers=0)),
    # 1000 train scenes x 10 epochs = 10000 images per model, the "about 90 min of training" of issue 12:
    # measured on 2 idle cores (AMD EPYC with AVX-512, ResNet-18 at 128x256, 2 threads), multi 2052 s, single(small)
    # 1057 s, single(wide) 1208 s and the oracle 934 s; rendering 134 s. Fewer images do not reach the
    # models' depth (docs/bench/depth-small-objects-cpu-10k.md: at 4000 images every model is at 0.7-0.8 of
    # the best prior), and at 10000 images 200 scenes would be seen 50 times each.
    "cpu": (1040, 40, dict(encoder="resnet18", height=128, width=256, epochs=10, batch=4, workers=0)),
    "gpu": (2000, 200, dict(encoder="vgg", height=256, width=512, epochs=30, batch=8, workers=4)),
}
#: the nearest depth each preset's scenes hold: the disparity heads are sized to it (--near-m)
PRESET_NEAR_M: dict[str, float] = {"small-objects": 0.15, "street": 1.6}  # street: presets.STREET_NEAREST_M
MARKER = "bench_depth.json"


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", choices=tuple(PRESET_POSITIONS_MM), default=None,
                        help="virtual-rig scenes (default small-objects)")
    parser.add_argument("--budget", choices=("cpu", "gpu"), default=None,
                        help="cpu: 10000 images per model, 1.5 h on 2 AVX-512 cores (about 3 h on 2 Zen 3 AVX2 "
                             "cores, 6-7 h on 2 AVX2 cores at 2 GHz); gpu: the paper's settings "
                             "(default: gpu with CUDA, else cpu)")
    parser.add_argument("--tiny", action="store_true", help="smoke test: 8 scenes, 64x128, 1 epoch")
    parser.add_argument("--scenes", type=int, help="scenes to render (train + test)")
    parser.add_argument("--test-scenes", type=int, help="of those, the test set")
    parser.add_argument("--epochs", type=int, help="epochs per model (with --resume: extend the runs to this many)")
    parser.add_argument("--batch", type=int, help="batch size")
    parser.add_argument("--size", metavar="HxW", help="training size (and render size)")
    parser.add_argument("--encoder", choices=("vgg", "resnet18"), help="encoder of every model")
    parser.add_argument("--models", default=None,
                        help="comma list of multi, single_small, single_wide (default all three)")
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
    parser.add_argument("--seed", type=int, default=None, help="seed of the scenes and the training (default 0)")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--device", default="auto", help="auto (CUDA when present), cpu or cuda")
    parser.add_argument("--amp", action="store_true", help="mixed precision (CUDA)")
    parser.add_argument("--out", default="out/bench-depth", metavar="DIR",
                        help="where data, runs and the table go (default out/bench-depth)")
    parser.add_argument("--resume", metavar="OUT", default=None,
                        help="continue the benchmark in OUT (interrupted, or finished with --epochs N for more); "
                             "its settings are the saved ones")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


@dataclass(frozen=True)
class Plan:
    """What a benchmark run does: the budget name, preset, scene counts, the training budget, the
    models (the compared ones, then the supervised reference), the output folder; ``resumed``."""

    name: str
    preset: str
    scenes: int
    test: int
    budget: Any
    models: list[Any]
    out: Path
    tiny: bool = False
    resumed: bool = False

    def settings(self) -> dict[str, Any]:
        return {"budget": self.name, "preset": self.preset, "scenes": self.scenes, "test_scenes": self.test,
                "budget_settings": dataclasses.asdict(self.budget), "tiny": self.tiny,
                "models": [dataclasses.asdict(m) for m in self.models]}


def _models(text: str | None, supervised: bool) -> list[Any]:
    from mbrig.tools.depth_experiment import MODELS_ALL, SUPERVISED

    by_name = {m.name: m for m in MODELS_ALL}
    models = []
    for m in (s.strip() for s in (text or "multi,single_small,single_wide").split(",") if s.strip()):
        if m not in by_name:
            raise UsageError(f"--models: {m!r} is unknown; use multi, single_small, single_wide")
        models.append(by_name[m])
    if not any(m.kind == "multi" for m in models) or not any(m.kind == "single" for m in models):
        raise UsageError("--models needs multi and at least one single model (the comparison)")
    return models + ([SUPERVISED] if supervised else [])


def _check_budget(budget: Any) -> None:
    from mbrig.tools.recipe_flags import recipe_with_switches
    from mbrig.train.config import ConfigError, input_multiple

    if budget.epochs < 1 or budget.batch < 1:
        raise UsageError("--epochs and --batch must be >= 1")
    try:
        recipe_with_switches(budget.recipe, budget.recipe_switches)
    except ConfigError as exc:
        raise UsageError(f"recipe {budget.recipe_text}: {exc}") from None
    multiple = input_multiple(budget.encoder)
    if not ImageSize(budget.height, budget.width).divisible_by(multiple):
        raise UsageError(f"--size {budget.height}x{budget.width}: the {budget.encoder} encoder needs both sides "
                         f"divisible by {multiple}")


def _settings(args: argparse.Namespace) -> Plan:
    import torch

    from mbrig.tools.depth_experiment import TrainBudget, replace_budget

    name = "tiny" if args.tiny else (args.budget or ("gpu" if torch.cuda.is_available() else "cpu"))
    preset = args.preset or "small-objects"
    scenes, test, fields = BUDGETS[name]
    scenes = args.scenes if args.scenes is not None else scenes
    test = args.test_scenes if args.test_scenes is not None else min(test, max(1, scenes // 4))
    if scenes < 2 or not 1 <= test < scenes:
        raise UsageError(f"--scenes {scenes} / --test-scenes {test}: need >= 2 scenes and 1 <= test < scenes")
    size = parse_size(args.size)
    budget = replace_budget(TrainBudget(**fields), epochs=args.epochs, batch=args.batch, encoder=args.encoder,
                            height=size[0] if size else None, width=size[1] if size else None, threads=args.threads,
                            device=args.device, amp=args.amp or None, seed=args.seed)
    near_m = PRESET_NEAR_M[preset] if args.near_m is None else args.near_m
    if near_m < 0:
        raise UsageError(f"--near-m {near_m}: give the nearest depth in m (> 0), or 0 for the official head ranges")
    budget = dataclasses.replace(budget, near_m=near_m or None, recipe=args.recipe or "paper",
                                 recipe_switches=tuple(given_switches(args).items()),
                                 oracle_recipe=args.oracle_recipe or budget.oracle_recipe)
    _check_budget(budget)
    return Plan(name, preset, scenes, test, budget, _models(args.models, not args.no_supervised), Path(args.out),
                tiny=bool(args.tiny))


_RESUME_FIXED = ("preset", "budget", "scenes", "test_scenes", "batch", "size", "encoder", "models", "near_m", "seed",
                 "recipe", "oracle_recipe")


def _resume_plan(args: argparse.Namespace) -> Plan:
    """The saved plan of ``--resume OUT``, with --epochs (never fewer), --threads and --device."""
    from mbrig.tools.depth_experiment import ModelSpec, TrainBudget, replace_budget

    given = [f"--{k.replace('_', '-')}" for k in _RESUME_FIXED if getattr(args, k) is not None]
    given += [s.flag for s in SWITCHES if getattr(args, s.dest, None) is not None]
    given += [f for f, on in (("--tiny", args.tiny), ("--no-supervised", args.no_supervised), ("--amp", args.amp)) if on]
    if given:
        raise UsageError(f"--resume takes the benchmark's saved settings; {', '.join(given)} cannot change them "
                         "(only --epochs, --threads, --device and --no-progress may be given)")
    out = Path(args.resume)
    try:
        saved = json.loads((out / MARKER).read_text(encoding="utf-8"))["settings"]
        budget = TrainBudget.from_saved(saved["budget_settings"])
        models = [ModelSpec(**m) for m in saved["models"]]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise UsageError(f"--resume {out}: no benchmark settings in {out / MARKER} ({type(exc).__name__}); "
                         "start it without --resume") from None
    if args.epochs is not None and args.epochs < budget.epochs:
        raise UsageError(f"--epochs {args.epochs}: {out} was run with {budget.epochs} epochs; a resume can only extend it")
    budget = replace_budget(budget, epochs=args.epochs, threads=args.threads, device=args.device)
    _check_budget(budget)
    return Plan(saved["budget"], saved["preset"], int(saved["scenes"]), int(saved["test_scenes"]), budget, models,
                out, tiny=bool(saved.get("tiny")), resumed=True)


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


def data_dir(out: Path, preset: str, budget: Any) -> Path:
    """The benchmark's rendered set in its folder ``out``."""
    return Path(out) / "data" / f"{preset}-{budget.width}x{budget.height}-seed{budget.seed}"


def _data(plan: Plan, progress: bool) -> tuple[Path, Path, float]:
    """Render (or reuse) the scenes and write the split: (data folder, split file, seconds)."""
    from mbrig.formats.rectified import RectifiedSet
    from mbrig.tools.depth_experiment import write_split_file
    from mbrig.train.virtual_sets import write_virtual_set

    t0 = time.perf_counter()
    b = plan.budget
    data = data_dir(plan.out, plan.preset, b)
    write_virtual_set(data, plan.scenes, preset=plan.preset, size=(b.width, b.height), seed=b.seed,
                      positions_mm=PRESET_POSITIONS_MM[plan.preset], progress=progress, workers=None)
    ids = RectifiedSet(data).scene_names(digits_only=True)[:plan.scenes]
    split = plan.out / "split.json"
    write_split_file(split, ids, plan.test)
    seconds = time.perf_counter() - t0
    print(f"  rendered / reused {len(ids)} scenes in {seconds:.1f} s: {data}")
    return data, split, seconds


def _train_all(plan: Plan, data: Path, split: Path, progress: bool) -> tuple[list[Any], dict[str, Any], list[str]]:
    """Train every model in segments, scoring each on the test split along the way: (runs, curves
    {title: points}, notes). The curve file is rewritten after each point, so --resume goes on."""
    from mbrig.fileio import atomic_write_json
    from mbrig.tools.depth_curves import CURVES_JSON, EXTENSION_NOTE, extend_run, load_points, run_epochs, train_with_curve
    from mbrig.tools.cmd_eval import pick_device
    from mbrig.tools.depth_experiment import _train_config
    from mbrig.train.evaluate import select_scenes
    from mbrig.train.metrics import parse_ranges

    curves_path = plan.out / "eval" / CURVES_JSON
    saved = load_points(curves_path) if plan.resumed else {"curves": {}}
    curves: dict[str, list[dict[str, Any]]] = saved["curves"]
    notes: list[str] = list(saved.get("notes", []))
    test_scenes = select_scenes([data], "test", split)
    ranges, device = parse_ranges(plan.preset), pick_device(plan.budget.device)

    def save() -> None:
        atomic_write_json(curves_path, {"status": "running", "curves": curves, "notes": notes})

    runs = []
    for spec in plan.models:
        cfg = _train_config(spec, plan.budget, [data])
        run_dir = plan.out / "runs" / spec.name
        have = run_epochs(run_dir)
        if have is not None and extend_run(run_dir, plan.budget.epochs):
            note = f"{spec.title}: {EXTENSION_NOTE} ({have[0]} -> {plan.budget.epochs} epochs, schedule total {have[2]} steps)"
            print(f"  {note}")
            notes.append(note)
        print(f"  training {spec.title} (baseline ratio {cfg.model.baseline_ratio:.3f}) into {run_dir}"
              + (f", on from step {have[1]}" if have else "") + " ...")
        run = train_with_curve(spec, cfg, [data], split, run_dir, test_scenes=test_scenes, ranges=ranges,
                               device=device, points=curves.setdefault(spec.title, []), save=save, progress=progress)
        print("  " + run.line())
        runs.append(run)
    return runs, curves, notes


def _prior_text(result: Any) -> tuple[str, dict[str, Any] | None]:
    """The SUMMARY's distance of each model from the best prior."""
    from mbrig.tools.depth_experiment import prior_comparison

    pc = prior_comparison(result)
    if pc is None:
        return "", None
    parts = ", ".join(f"{m} {v:.3f}" for m, v in pc["ratios"].items())
    return f"; vs best prior {pc['best_prior_name']} {pc['best_prior']:.4f}: ratio {parts}", pc


def _near_far(result: Any) -> list[str]:
    near_m, near_s = _range_value(result, "multi", "near"), _range_value(result, "single(small)", "near")
    far_m, far_w = _range_value(result, "multi", "far"), _range_value(result, "single(wide)", "far")
    extra = []
    if near_m and near_s and near_s[1] > 0:
        extra.append(f"near {near_m[0]}: multi/single(small) {near_m[1] / near_s[1]:.3f} (target <= 1.05)")
    if far_m and far_w and far_w[1] > 0:
        extra.append(f"far {far_m[0]}: multi/single(wide) {far_m[1] / far_w[1]:.3f} (target <= 1.05)")
    return extra


def _models_text(plan: Plan) -> str:
    """The models' titles; the supervised oracle's with its own recipe."""
    return ", ".join(f"{m.title} (recipe {plan.budget.oracle_recipe_text})" if m.kind == "supervised" else m.title
                     for m in plan.models)


def _command(plan: Plan) -> str:
    from mbrig.tools.depth_experiment import MODELS_ALL, SUPERVISED

    scenes, test, _ = BUDGETS["tiny" if plan.tiny else plan.name]
    counts = "" if (plan.scenes, plan.test) == (scenes, test) else f" --scenes {plan.scenes} --test-scenes {plan.test}"
    trained = [m for m in plan.models if m != SUPERVISED]
    models = "" if trained == list(MODELS_ALL) else " --models " + ",".join(m.name for m in trained)
    return (f"mbrig bench depth --preset {plan.preset}" + (" --tiny" if plan.tiny else f" --budget {plan.name}")
            + counts + models + f" --epochs {plan.budget.epochs}" + ("" if plan.budget.recipe_text == "paper" else f" --recipe {plan.budget.recipe_text}")
            + ("" if SUPERVISED in plan.models else " --no-supervised")
            + ("" if SUPERVISED not in plan.models or plan.budget.oracle_recipe == "fast"
               else f" --oracle-recipe {plan.budget.oracle_recipe}")
            + (f" --threads {plan.budget.threads}" if plan.budget.threads else ""))


def run(args: argparse.Namespace) -> int:
    from mbrig.fileio import atomic_write_json
    from mbrig.tools.depth_curves import write_curves
    from mbrig.tools.depth_experiment import evaluate_test_split
    from mbrig.train.eval_report import fit_references

    plan = _resume_plan(args) if args.resume else _settings(args)
    if not plan.resumed:
        _prepare(plan.out)
    elif not (plan.out / MARKER).is_file():
        raise UsageError(f"--resume {plan.out}: not a benchmark folder")
    out, budget, progress = plan.out, plan.budget, not args.no_progress
    atomic_write_json(out / MARKER, {"status": "running", "settings": plan.settings()})
    n_train = plan.scenes - plan.test
    print(f"bench depth: preset {plan.preset} (stage positions {', '.join(f'{p:g}' for p in PRESET_POSITIONS_MM[plan.preset])} mm), "
          f"budget {plan.name}" + (f", resumed from {out}" if plan.resumed else ""))
    print(f"  data: {plan.scenes} virtual-rig scenes ({n_train} train, {plan.test} test, split by scene), rendered at "
          f"{budget.width}x{budget.height} with an ideal mount (rectified by construction) and exact depth")
    print(f"  training, the same for every model: {budget.describe(n_train)}")
    print(f"  models: {_models_text(plan)}; device {budget.device}")
    data, split, t_render = _data(plan, progress)
    priors = fit_references([data], split)
    print(f"  references: {', '.join(p.method for p in priors)} fitted on the {n_train} training depth maps "
          f"(best constant {priors[1].constant:.4g} m)")
    t1 = time.perf_counter()
    try:
        runs, curves, notes = _train_all(plan, data, split, progress)
    except KeyboardInterrupt:
        print(f"interrupted: continue with `mbrig bench depth --resume {out}`")
        raise
    t_train = time.perf_counter() - t1
    t2 = time.perf_counter()
    title = f"bench depth ({plan.preset}, budget {plan.name})"
    outcome = evaluate_test_split(runs, [data], split, out / "eval", ranges=plan.preset, pp=True, figure_scenes=2,
                                  device=budget.device, title=title, progress=progress, references=priors)
    outcome.files.update(write_curves(out / "eval", curves, outcome.result, title=title, notes=notes))
    t_eval = time.perf_counter() - t2
    return _report(plan, outcome, runs, notes, (t_render, t_train, t_eval))


def _report(plan: Plan, outcome: Any, runs: list[Any], notes: list[str], times: tuple[float, float, float]) -> int:
    """Print and write the table, the notes, the timing and the SUMMARY line; 0, or 1 without a comparison."""
    from mbrig.fileio import atomic_write_json, atomic_write_text
    from mbrig.tools.depth_experiment import full_range_comparison

    t_render, t_train, t_eval = times
    print("")
    print(outcome.table_md)
    for n in outcome.notes + notes:
        print(f"- {n}")
    print(f"timing: render {t_render:.0f} s, training and learning curves {t_train:.0f} s "
          f"({', '.join(f'{r.spec.title} {r.seconds:.0f} s' for r in runs)}), evaluation {t_eval:.0f} s")
    for path in outcome.files.values():
        print(f"wrote {path}")
    cmp = full_range_comparison(outcome.result)
    cmp_pp = full_range_comparison(outcome.result, pp=True)
    extra = _near_far(outcome.result)
    for line in extra:
        print(line)
    prior_text, pc = _prior_text(outcome.result)
    n_train = plan.scenes - plan.test
    summary = {**plan.settings(), "images_per_model": [r.images_seen for r in runs],
               "seconds": {"render": t_render, "train": t_train, "eval": t_eval}, "comparison": cmp,
               "comparison_pp": cmp_pp, "prior_comparison": pc, "near_far": extra, "notes": notes,
               "status": "done", "settings": plan.settings()}
    atomic_write_json(plan.out / MARKER, summary)
    md = (f"# bench depth: {plan.preset}, budget {plan.name}\n\nCommand: `{_command(plan)}`\n\n"
          f"{n_train} train / {plan.test} test scenes; {plan.budget.describe(n_train)}; models: {_models_text(plan)}.\n\n"
          f"{outcome.table_md}\n" + "".join(f"- {n}\n" for n in outcome.notes + notes + extra)
          + "\nLearning curves: learning_curves.png (points in learning_curves.csv / .json).\n")
    atomic_write_text(plan.out / "eval" / "bench_depth.md", md)
    images = runs[0].images_seen if runs else 0
    if cmp is None:
        print(f"SUMMARY depth: no comparison (no finite full-range abs_rel){prior_text}; budget {plan.name}, {plan.preset}")
        return 1
    pp_text = "" if cmp_pp is None else f"; +pp ratio {cmp_pp['ratio']:.3f}"
    pct = cmp["lower_pct"]
    change = f"{pct:.1f} % lower" if pct >= 0 else f"{-pct:.1f} % higher"
    print(f"SUMMARY depth: full range {cmp['range']} abs_rel multi {cmp['multi']:.4f} vs best single "
          f"{cmp['best_single_name']} {cmp['best_single']:.4f}: ratio {cmp['ratio']:.3f} "
          f"({change}; target >= 24 % lower){pp_text}{prior_text}; {plan.preset}, budget {plan.name}, "
          f"{images} images per model")
    return 0
