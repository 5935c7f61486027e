"""The plan of ``mbrig bench depth``: its budgets, presets and scene counts, the settings a run is
started or resumed with (:class:`Plan`, saved in ``OUT/bench_depth.json``), and the command line
that reproduces it."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from mbrig.errors import UsageError
from mbrig.imagesize import ImageSize
from mbrig.sim.scene.presets import CLUTTERED_NEAREST_M, SMALL_OBJECTS_NEAREST_M, STREET_NEAREST_M
from mbrig.sim.stats import PRESET_POSITIONS_MM as SIM_POSITIONS_MM
from mbrig.tools.args import parse_size
from mbrig.tools.depth_experiment import MODELS_ALL, MODELS_EXTRA, SUPERVISED, ModelSpec, TrainBudget, replace_budget
from mbrig.tools.recipe_flags import SWITCHES, given_switches, recipe_with_switches
from mbrig.train.config import ConfigError, input_multiple

__all__ = ["BUDGETS", "PRESET_POSITIONS_MM", "PRESET_NEAR_M", "MARKER", "Plan", "settings_plan", "resume_plan",
           "data_dir", "command_line", "models_text"]

log = logging.getLogger(__name__)

#: the compared presets (stage positions of L, R1, R2 in mm: :data:`mbrig.sim.stats.PRESET_POSITIONS_MM`, one
#: definition for the benchmark and ``mbrig sim stats``)
PRESET_POSITIONS_MM: dict[str, tuple[float, float, float]] = {
    p: SIM_POSITIONS_MM[p] for p in ("small-objects", "cluttered", "street")}

#: name -> (scenes, validation scenes, test scenes, TrainBudget fields); the split by scene id:
#: the first scenes train, the next ones validate (curves, tuning), the last ones test (scored once)
BUDGETS: dict[str, tuple[int, int, int, dict[str, Any]]] = {
    "tiny": (10, 2, 2, dict(encoder="resnet18", height=64, width=128, epochs=1, batch=2, workers=0)),
    # 1000 train scenes x 10 epochs = 10000 images per model, the "about 90 min of training" of issue 12:
    # measured on 2 idle cores (AMD EPYC with AVX-512, ResNet-18 at 128x256, 2 threads), multi 2052 s, single(small)
    # 1057 s, single(wide) 1208 s and the oracle 934 s; rendering 134 s. Fewer images do not reach the
    # models' depth (docs/bench/depth-small-objects-cpu-10k.md: at 4000 images every model is at 0.7-0.8 of
    # the best prior), and at 10000 images 200 scenes would be seen 50 times each.
    # scenes 0-999 train (the training scenes of every earlier CPU-budget run of seed 0), 1000-1099
    # validate (they hold the 40 scenes 1000-1039 that were the test split before three splits existed,
    # on which earlier decisions were made), 1100-1299 test: never seen by any earlier run or decision
    "cpu": (1300, 100, 200, dict(encoder="resnet18", height=128, width=256, epochs=10, batch=4, workers=0)),
    "gpu": (2100, 100, 200, dict(encoder="vgg", height=256, width=512, epochs=30, batch=8, workers=4)),
}
#: the nearest depth each preset's scenes hold: the disparity heads are sized to it (--near-m)
PRESET_NEAR_M: dict[str, float] = {"small-objects": SMALL_OBJECTS_NEAREST_M, "cluttered": CLUTTERED_NEAREST_M,
                                   "street": STREET_NEAREST_M}
MARKER = "bench_depth.json"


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
    val: int = 0
    train_seeds: tuple[int, ...] = (0,)
    jobs: int = 1

    def settings(self) -> dict[str, Any]:
        return {"budget": self.name, "preset": self.preset, "scenes": self.scenes, "test_scenes": self.test,
                "val_scenes": self.val, "train_seeds": list(self.train_seeds),
                "budget_settings": dataclasses.asdict(self.budget), "tiny": self.tiny,
                "models": [m.saved() for m in self.models]}


def _models(text: str | None, supervised: bool) -> list[Any]:
    """``--models``: the compared models in the order given, then the oracle when ``supervised`` or
    when the list names ``supervised``."""
    by_name = {m.name: m for m in (*MODELS_ALL, *MODELS_EXTRA, SUPERVISED)}
    models = []
    for m in (s.strip() for s in (text or "multi,single_small,single_wide").split(",") if s.strip()):
        if m not in by_name:
            raise UsageError(f"--models: {m!r} is unknown; use {', '.join(by_name)}")
        if by_name[m] not in models:
            models.append(by_name[m])
    supervised = supervised or SUPERVISED in models
    models = [m for m in models if m != SUPERVISED]
    if not any(m.kind == "multi" for m in models) or not any(m.kind == "single" and not m.recipe for m in models):
        raise UsageError("--models needs multi and at least one single model, single_small or single_wide (the "
                         "comparison)")
    return models + ([SUPERVISED] if supervised else [])


def _added_models(saved: list[Any], text: str | None, out: Path) -> list[Any]:
    """The models of a resumed benchmark: the saved ones, then those ``--models`` adds (compared
    models before the oracle). A list that leaves a saved model out is refused."""
    if text is None:
        return saved
    given = _models(text, False)
    left_out = [m.name for m in saved if m not in given]
    if left_out:
        raise UsageError(f"--models {text}: {out} holds {', '.join(left_out)} too; a resume can only add models "
                         f"(give all of them: {','.join(m.name for m in saved)} and the new ones)")
    compared = [m for m in (*saved, *given) if m != SUPERVISED]
    compared = list(dict.fromkeys(compared))
    return compared + ([SUPERVISED] if SUPERVISED in saved or SUPERVISED in given else [])


def _check_budget(budget: Any) -> None:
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


def settings_plan(args: argparse.Namespace) -> Plan:
    name = "tiny" if args.tiny else (args.budget or ("gpu" if torch.cuda.is_available() else "cpu"))
    preset = args.preset or "small-objects"
    scenes, val, test, fields = BUDGETS[name]
    scenes = args.scenes if args.scenes is not None else scenes
    test = args.test_scenes if args.test_scenes is not None else min(test, max(1, scenes // 4))
    if scenes < 2 or not 1 <= test < scenes:
        raise UsageError(f"--scenes {scenes} / --test-scenes {test}: need >= 2 scenes and 1 <= test < scenes")
    val = args.val_scenes if args.val_scenes is not None else min(val, max(0, scenes - test - 1))
    if not 0 <= val <= scenes - test - 1:
        raise UsageError(f"--val-scenes {val}: need 0 <= val <= scenes - test - 1 = {scenes - test - 1} "
                         "(at least one training scene)")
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
    seeds = _seeds(args.train_seeds, budget.seed)
    models = _models(args.models, not args.no_supervised)
    if args.no_supervised and SUPERVISED in models:  # (only when --models names it)
        raise UsageError("--models names supervised and --no-supervised leaves it out: give one of them")
    return Plan(name, preset, scenes, test, budget, models, Path(args.out),
                tiny=bool(args.tiny), val=val, train_seeds=seeds, jobs=_jobs(args.jobs))


def _seeds(text: str | None, default: int) -> tuple[int, ...]:
    """``--train-seeds 0,1,2`` as a tuple of distinct seeds in the order given (default: (default,))."""
    if text is None:
        return (int(default),)
    try:
        seeds = tuple(int(t) for t in text.split(",") if t.strip())
    except ValueError:
        raise UsageError(f"--train-seeds {text!r}: give comma-separated integers, e.g. 0,1,2") from None
    if not seeds or len(set(seeds)) < len(seeds) or min(seeds) < 0:
        raise UsageError(f"--train-seeds {text!r}: give distinct seeds >= 0, e.g. 0,1,2")
    return seeds


def _jobs(jobs: int | None) -> int:
    """``--jobs``: 0 (not given) picks :func:`mbrig.tools.bench.depth_jobs.default_parallel`."""
    if jobs is not None and jobs < 1:
        raise UsageError(f"--jobs {jobs}: give 1 or more training runs side by side")
    return int(jobs or 0)


_RESUME_FIXED = ("preset", "budget", "scenes", "test_scenes", "val_scenes", "batch", "size", "encoder", "near_m",
                 "seed", "recipe", "oracle_recipe")


def resume_plan(args: argparse.Namespace) -> Plan:
    """The saved plan of ``--resume OUT``, with --epochs (never fewer), --threads, --device, and the
    seeds (``--train-seeds``) and models (``--models``, ``supervised`` for the oracle) it adds."""
    given = [f"--{k.replace('_', '-')}" for k in _RESUME_FIXED if getattr(args, k) is not None]
    given += [s.flag for s in SWITCHES if getattr(args, s.dest, None) is not None]
    given += [f for f, on in (("--tiny", args.tiny), ("--no-supervised", args.no_supervised), ("--amp", args.amp)) if on]
    if given:
        raise UsageError(f"--resume takes the benchmark's saved settings; {', '.join(given)} cannot change them "
                         "(only --epochs, --train-seeds (to add seeds), --models (to add models), --jobs, --threads, "
                         "--device, --no-progress and "
                         "--score-only may be given)")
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
    saved_seeds = tuple(int(x) for x in saved.get("train_seeds", [budget.seed]))
    seeds = _seeds(args.train_seeds, budget.seed) if args.train_seeds is not None else saved_seeds
    if not set(saved_seeds) <= set(seeds):
        raise UsageError(f"--train-seeds {args.train_seeds}: {out} holds seeds {','.join(map(str, saved_seeds))}; "
                         "a resume can only add seeds (give all of them)")
    seeds = saved_seeds + tuple(x for x in seeds if x not in saved_seeds)
    models = _added_models(models, args.models, out)
    return Plan(saved["budget"], saved["preset"], int(saved["scenes"]), int(saved["test_scenes"]), budget, models,
                out, tiny=bool(saved.get("tiny")), resumed=True, val=int(saved.get("val_scenes", 0)),
                train_seeds=seeds, jobs=_jobs(args.jobs))



def data_dir(out: Path, preset: str, budget: Any) -> Path:
    """The benchmark's rendered set in its folder ``out``."""
    return Path(out) / "data" / f"{preset}-{budget.width}x{budget.height}-seed{budget.seed}"



def models_text(plan: Plan) -> str:
    """The models' titles; the supervised oracle's with its own recipe."""
    return ", ".join(f"{m.title} (recipe {plan.budget.oracle_recipe_text})" if m.kind == "supervised" else m.title
                     for m in plan.models)


def command_line(plan: Plan) -> str:
    scenes, val, test, _ = BUDGETS["tiny" if plan.tiny else plan.name]
    counts = "" if (plan.scenes, plan.val, plan.test) == (scenes, val, test) else \
        f" --scenes {plan.scenes} --val-scenes {plan.val} --test-scenes {plan.test}"
    seeds = "" if plan.train_seeds == (plan.budget.seed,) else f" --train-seeds {','.join(map(str, plan.train_seeds))}"
    trained = [m for m in plan.models if m != SUPERVISED]
    models = "" if trained == list(MODELS_ALL) else " --models " + ",".join(m.name for m in trained)
    return (f"mbrig bench depth --preset {plan.preset}" + (" --tiny" if plan.tiny else f" --budget {plan.name}")
            + counts + models + seeds + f" --epochs {plan.budget.epochs}" + ("" if plan.budget.recipe_text == "paper" else f" --recipe {plan.budget.recipe_text}")
            + ("" if SUPERVISED in plan.models else " --no-supervised")
            + ("" if SUPERVISED not in plan.models or plan.budget.oracle_recipe == "fast"
               else f" --oracle-recipe {plan.budget.oracle_recipe}")
            + (f" --threads {plan.budget.threads}" if plan.budget.threads else ""))


