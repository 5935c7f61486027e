"""Scoring and reporting of ``mbrig bench depth``: every run on the test split once (each training
seed's table, the per-scene rows with their seeds, a median-scaled diagnostic pass), the verdict
with its intervals (:mod:`mbrig.tools.bench.depth_verdict`), the summary file and the SUMMARY line."""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

from mbrig.errors import UsageError
from mbrig.fileio import atomic_write_json, atomic_write_text
from mbrig.tools.bench.depth_jobs import job_list
from mbrig.tools.bench.depth_plan import MARKER, Plan, command_line, models_text
from mbrig.tools.bench.depth_verdict import TITLES, compute_verdict, load_table, summary_words, verdict_markdown
from mbrig.tools.cmd_eval import pick_device
from mbrig.tools.depth_experiment import evaluate_test_split, full_range_comparison, prior_comparison
from mbrig.train.evaluate import EvalConfig, evaluate_models, format_scene_csv, select_scenes
from mbrig.train.metrics import parse_ranges
from mbrig.train.predict import load_model

__all__ = ["evaluate_seeds", "curve_references", "report", "range_value", "SCORE_ONLY_NOTE"]

#: how the note of a ``--score-only`` call begins
SCORE_ONLY_NOTE = "scored the finished seeds"

log = logging.getLogger(__name__)


def range_value(result: Any, model_prefix: str, which: str, pp: bool = False) -> tuple[str, float] | None:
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



def _prior_text(result: Any) -> tuple[str, dict[str, Any] | None]:
    """The SUMMARY's distance of each model from the best prior."""
    pc = prior_comparison(result)
    if pc is None:
        return "", None
    parts = ", ".join(f"{m} {v:.3f}" for m, v in pc["ratios"].items())
    return f"; vs best prior {pc['best_prior_name']} {pc['best_prior']:.4f}: ratio {parts}", pc


def _prior_text_over_seeds(pc: dict[str, Any] | None, verdict: Any) -> str:
    """The SUMMARY's distance of each model from the best prior over the full range, as the
    verdict has it (every seed's test scenes, not the first seed's table); "" without priors."""
    full = [p for p in (verdict.priors if verdict is not None else []) if p["role"] == "full"]
    if pc is None or not full:
        return ""
    parts = ", ".join(f"{TITLES.get(p['run'], p['run'])} {p['interval'].value:.3f}"
                      + ("" if len(p["seeds"]) == len(verdict.seeds) else f" (seed {','.join(map(str, p['seeds']))})")
                      for p in full)
    return (f"; vs best prior {pc['best_prior_name']} {pc['best_prior']:.4f}: ratio over {len(verdict.seeds)} "
            f"seed(s) {parts}")


def _near_far(result: Any) -> list[str]:
    near_m, near_s = range_value(result, "multi", "near"), range_value(result, "single(small)", "near")
    far_m, far_w = range_value(result, "multi", "far"), range_value(result, "single(wide)", "far")
    extra = []
    if near_m and near_s and near_s[1] > 0:
        extra.append(f"near {near_m[0]}: multi/single(small) {near_m[1] / near_s[1]:.3f} (target <= 1.05)")
    if far_m and far_w and far_w[1] > 0:
        extra.append(f"far {far_m[0]}: multi/single(wide) {far_m[1] / far_w[1]:.3f} (target <= 1.05)")
    return extra



def evaluate_seeds(plan: Plan, runs: list[Any], data: Path, split: Path, priors: Any, title: str,
                    progress: bool) -> tuple[Any, Path]:
    """Score every run on the test split once: the first seed's table (with the oracle and the
    priors) in OUT/eval, each further seed's in OUT/eval/s{seed}; every per-scene row, with its seed,
    in OUT/eval/scenes.csv. Returns (the first seed's outcome, the scenes.csv path)."""
    texts = []
    first = None
    for i, seed in enumerate(plan.train_seeds):
        seed_runs = [r for r, j in zip(runs, _jobs_of(plan)) if j.seed == seed]
        folder = plan.out / "eval" / ("" if i == 0 else f"s{seed}")
        config = EvalConfig(split_file=split, ranges=parse_ranges(plan.preset), pp=True, figure_scenes=2,
                            device=plan.budget.device)
        outcome = evaluate_test_split(seed_runs, [data], folder, config, title=f"{title}, training seed {seed}",
                                      progress=progress, references=priors if i == 0 else False)
        scaled = _median_scaled(seed_runs, data, split, plan)
        for j, res in enumerate((outcome.result, scaled)):
            text = format_scene_csv(res, {"seed": str(seed)})
            texts.append(text if i == j == 0 else text.split("\n", 1)[1])
        first = first or outcome
    assert first is not None
    return first, atomic_write_text(plan.out / "eval" / "scenes.csv", "".join(texts))


def _median_scaled(runs: list[Any], data: Path, split: Path, plan: Plan) -> Any:
    """The compared runs scored with per-image median scaling (a diagnostic: it removes each
    image's scale error and keeps the structure error)."""
    device = pick_device(plan.budget.device)
    models = [load_model(r.run_dir, device=device, label=r.spec.name) for r in runs if r.spec.kind != "supervised"]
    config = EvalConfig(ranges=parse_ranges(plan.preset), median_scaling=True, figure_scenes=0)
    return evaluate_models(models, select_scenes([data], "test", split), config)


def curve_references(plan: Plan, data: Path, split: Path, priors: Any) -> Any:
    """The priors scored on the validation split, the curves' own scenes (the learning curves are
    scored there; the test split's prior rows would compare other scenes), or None without a
    validation split. ``split``: the three-way split file."""
    scenes = select_scenes([data], "val", split)
    if not scenes or not priors:
        return None
    config = EvalConfig(ranges=parse_ranges(plan.preset), figure_scenes=0)
    return evaluate_models([], scenes, config, references=priors)


def _jobs_of(plan: Plan) -> list[Any]:
    return job_list(plan.models, plan.train_seeds)


def report(plan: Plan, outcome: Any, runs: list[Any], notes: list[str], times: tuple[float, float, float],
           saved: Plan | None = None) -> int:
    """Print and write the table, the notes, the timing and the SUMMARY line; 0, or 1 without a comparison.
    ``saved``: the plan whose settings OUT/bench_depth.json keeps (``--score-only`` scores a cut of it)."""
    t_render, t_train, t_eval = times
    print("")
    print(outcome.table_md)
    for n in outcome.notes + notes:
        print(f"- {n}")
    if any(n.startswith(SCORE_ONLY_NOTE) for n in notes):  # nothing trained: the runs' times are their own
        print(f"timing: render {t_render:.0f} s, evaluation {t_eval:.0f} s (--score-only: no training in this call)")
    else:
        print(f"timing: render {t_render:.0f} s, training and learning curves {t_train:.0f} s "
              f"({', '.join(f'{r.spec.title} {r.seconds:.0f} s' for r in runs)}), evaluation {t_eval:.0f} s")
    for path in outcome.files.values():
        print(f"wrote {path}")
    cmp = full_range_comparison(outcome.result)
    cmp_pp = full_range_comparison(outcome.result, pp=True)
    # the first seed's table alone (the verdict below is over every seed)
    extra = [f"training seed {plan.train_seeds[0]}: {line}" for line in _near_far(outcome.result)]
    for line in extra:
        print(line)
    prior_text, pc = _prior_text(outcome.result)
    n_train = plan.scenes - plan.test - plan.val
    settings = (saved or plan).settings()
    summary = {**settings, "scored_seeds": list(plan.train_seeds), "images_per_model": [r.images_seen for r in runs],
               "seconds": {"render": t_render, "train": t_train, "eval": t_eval}, "comparison": cmp,
               "comparison_pp": cmp_pp, "prior_comparison": pc, "near_far": extra, "notes": notes,
               "status": "done", "settings": settings}
    atomic_write_json(plan.out / MARKER, summary)
    md = (f"# bench depth: {plan.preset}, budget {plan.name}\n\nCommand: `{command_line(plan)}`\n\n"
          f"{n_train} train / {plan.val} validation / {plan.test} test scenes; {plan.budget.describe(n_train)}; models: {models_text(plan)}.\n\n"
          f"{outcome.table_md}\n" + "".join(f"- {n}\n" for n in outcome.notes + notes + extra)
          + "\nLearning curves: learning_curves.png (points in learning_curves.csv / .json).\n")
    atomic_write_text(plan.out / "eval" / "bench_depth.md", md)
    images = runs[0].images_seen if runs else 0
    verdict = _verdict(plan, outcome)
    if cmp is None or verdict is None:
        print(f"SUMMARY depth: no comparison (no finite full-range abs_rel){prior_text}; budget {plan.name}, {plan.preset}")
        return 1
    full = verdict.cell("full")
    prior_text = _prior_text_over_seeds(pc, verdict) or prior_text
    pct = 100.0 * (1.0 - full.interval.value)
    change = f"{pct:.1f} % lower" if pct >= 0 else f"{-pct:.1f} % higher"
    print(f"SUMMARY depth: full range {full.range_label} abs_rel multi {full.means[0]:.4f} vs best single "
          f"{full.other} {full.means[1]:.4f}: ratio {summary_words(verdict, change)}{prior_text}; {plan.preset}, "
          f"budget {plan.name}, {images} images per model")
    return 0


def _verdict(plan: Plan, outcome: Any) -> Any:
    """The verdict over every seed's per-scene rows (OUT/eval/verdict.md), printed; None without
    a per-scene file of multi and a single model."""
    try:
        verdict = compute_verdict(load_table([outcome.files["scenes.csv"]]))
    except (UsageError, KeyError, ValueError) as exc:
        print(f"no verdict: {exc}")
        return None
    md = verdict_markdown(verdict)
    print("")
    print(md)
    path = atomic_write_text(plan.out / "eval" / "verdict.md", f"# The verdict: {plan.preset}, budget {plan.name}\n\n"
                                                                f"Command: `{command_line(plan)}`\n\n{md}")
    print(f"wrote {path}")
    return verdict
