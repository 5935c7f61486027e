"""Learning curves of ``mbrig bench depth``: each model trained in segments and evaluated on the
validation split at fixed points of images seen (the priors' lines on the same scenes); extending
a finished or interrupted run to more epochs.

Segments: the trainer stops at ``max_steps`` with a checkpoint (:func:`mbrig.train.trainer.train`),
the model in ``last.pt`` is scored on the validation scenes (:func:`mbrig.train.evaluate.evaluate_models`,
the table's code), and :func:`mbrig.train.trainer.resume` goes on to the next point. A resume is
exact (same weights, optimiser, schedule, RNG and sampling order), so the curve's last point is
the model an uninterrupted run of the same budget gives; the learning-rate schedule is the
budget's (its total steps), whatever the segments.

Extension (``--resume OUT --epochs N`` with N above the run's epochs, :func:`extend_run`): the
run's config and step count are raised to N epochs but its step schedule keeps the total it
started with, so every added step runs at the schedule's final rate (1/4 of the base rate with the
paper's schedule). That is not what a fresh run of N epochs does (it would keep the base rate up to
3/5 of N epochs); the output and the curve file say so.
"""

from __future__ import annotations

import dataclasses
import io
import json
import logging
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from mbrig.errors import UsageError
from mbrig.fileio import atomic_write_bytes, atomic_write_json, atomic_write_text
from mbrig.formats.run import CONFIG_FILE, LAST_FILE
from mbrig.tools.depth_experiment import TrainedRun
from mbrig.train.checkpoint import read_checkpoint, save_checkpoint
from mbrig.train.evaluate import EvalConfig, evaluate_models
from mbrig.train.metrics import METRIC_NAMES
from mbrig.train.predict import load_model
from mbrig.train.train_config import TrainConfig
from mbrig.train.run_options import TrainOptions
from mbrig.train.trainer import prepare_run, resume, train

__all__ = ["CURVES_JSON", "CurveRun", "CurveScoring", "curve_steps", "extend_run", "run_epochs", "train_with_curve", "load_points",
           "write_curves", "EXTENSION_NOTE"]

log = logging.getLogger(__name__)

CURVES_JSON = "learning_curves.json"
EXTENSION_NOTE = ("extended run: the step schedule keeps the total of the budget the run started with, so the "
                  "steps beyond it run at the schedule's final rate (not what a fresh run of the larger budget does)")
Say = Callable[[str], None]


def curve_steps(total_steps: int, n: int = 7) -> list[int]:
    """The optimiser steps at which a curve is evaluated: ``total, total/2, ... total/2^(n-1)``
    (rounded, >= 1) and ``3/4 total``, which splits the last octave, where the learning-rate
    schedule drops (at 3/5 and 4/5 of the steps); completed by evenly spaced steps when that gives
    fewer than 6 distinct ones; at most ``total_steps`` points. Ascending, the last one is
    ``total_steps``."""
    total = int(total_steps)
    if total < 1:
        raise ValueError(f"total_steps {total_steps} must be >= 1")
    steps = {max(1, round(total / 2**k)) for k in range(n)} | {max(1, round(total * 3 / 4))}
    if len(steps) < min(6, total):
        steps |= {max(1, round(total * (k + 1) / n)) for k in range(n)}
    return sorted(steps)


def run_epochs(run_dir: Path) -> tuple[int, int, int] | None:
    """(epochs of the config, step, total steps) of the run's last.pt, or None without one."""

    last = Path(run_dir) / LAST_FILE
    if not last.is_file():
        return None
    ckpt = read_checkpoint(last)
    return int(ckpt["config"]["optim"]["epochs"]), int(ckpt["step"]), int(ckpt["total_steps"])


def extend_run(run_dir: Path, epochs: int) -> bool:
    """Raise the run's last.pt (and train_config.json) to ``epochs`` epochs; True when it changed.

    The scheduler's state is left as it is: its step schedule keeps the total steps the run
    started with (see the module doc). Fewer epochs than the run's is a UsageError."""

    last = Path(run_dir) / LAST_FILE
    ckpt = read_checkpoint(last)
    cfg = TrainConfig.from_dict(ckpt["config"])
    old = cfg.optim.epochs
    if epochs == old:
        return False
    if epochs < old:
        raise UsageError(f"--epochs {epochs}: {run_dir} was trained for {old} epochs; a resume can only extend it")
    per_epoch = int(ckpt["total_steps"]) // old
    new_cfg = dataclasses.replace(cfg, optim=dataclasses.replace(cfg.optim, epochs=int(epochs)))
    skip = ("format", "version", "created", "torch_version", "mbrig_version", "path")
    payload = {k: v for k, v in ckpt.items() if k not in skip}
    payload["config"], payload["total_steps"] = new_cfg.to_dict(), per_epoch * int(epochs)
    save_checkpoint(last, payload)
    atomic_write_json(Path(run_dir) / CONFIG_FILE, new_cfg.to_dict())
    log.info("%s: extended from %d to %d epochs (%d to %d steps)", run_dir, old, epochs, per_epoch * old,
             per_epoch * epochs)
    return True


def _score_point(run_dir: Path, scenes: Sequence[Any], ranges: Sequence[Any],
                 device: str) -> tuple[dict[str, dict[str, float]], list[list[Any]]]:
    """({range label: metrics}, per-scene rows) of the model in ``run_dir/last.pt`` on ``scenes``
    (plain rows); a per-scene row is ``[scene, range label, *METRIC_NAMES, n_pixels]``."""

    model = load_model(Path(run_dir) / LAST_FILE, device=device)
    res = evaluate_models([model], scenes, EvalConfig(ranges=tuple(ranges), figure_scenes=0))
    per_scene = [[r.scene, r.depth_range.label, *[float(r.metrics.get(k, math.nan)) for k in METRIC_NAMES], r.n_pixels]
                 for r in res.scene_rows]
    return {r.depth_range.label: {**r.metrics, "n_images": r.n_images} for r in res.rows}, per_scene


def _images_seen(run_dir: Path) -> int:
    last = Path(run_dir) / LAST_FILE
    return int(read_checkpoint(last).get("images_seen", 0)) if last.is_file() else 0


def load_points(path: Path) -> dict[str, Any]:
    """The curve file written so far ({"curves": {name: [point...]}, ...}), or an empty one."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {"curves": {}}
    return data if isinstance(data, dict) and isinstance(data.get("curves"), dict) else {"curves": {}}


@dataclasses.dataclass(frozen=True)
class CurveRun:
    """What :func:`train_with_curve` trains: the model ``spec``
    (:class:`~mbrig.tools.depth_experiment.ModelSpec`), its TrainConfig ``cfg``, the rectified
    ``sessions``, the trainer's ``split_file`` and the ``run_dir``."""

    spec: Any
    cfg: Any
    sessions: tuple[Path, ...]
    split_file: Path
    run_dir: Path


@dataclasses.dataclass(frozen=True)
class CurveScoring:
    """How each curve point is scored: on ``scenes`` (the validation split; ``split_name`` says
    which in the output) per depth range of ``ranges``, on ``device``."""

    scenes: Sequence[Any]
    ranges: Sequence[Any]
    device: str
    split_name: str = "test"


def train_with_curve(run: CurveRun, scoring: CurveScoring, points: list[dict[str, Any]], save: Callable[[], None],
                     *, say: Say = print, progress: bool = False) -> Any:
    """Train ``run.cfg`` into ``run.run_dir`` (a new run, or on from its last.pt) up to the config's
    budget, stopping at each :func:`curve_steps` point not yet in ``points`` to score the model as
    ``scoring`` says; ``points`` (this model's curve) grows in place and ``save()`` is called after
    each point. Returns the :class:`~mbrig.tools.depth_experiment.TrainedRun`; raises
    KeyboardInterrupt after saving when the training was interrupted."""

    cfg, run_dir, sessions = run.cfg, run.run_dir, [str(s) for s in run.sessions]
    have = run_epochs(run_dir)
    step = have[1] if have else 0
    total = have[2] if have else None
    if total is None:

        total = prepare_run(cfg, sessions, split_file=run.split_file).total_steps
    done = {int(p["step"]) for p in points}
    targets = [s for s in curve_steps(total) if s > step]
    seconds, trained, summary = 0.0, 0, None
    prev = _images_seen(run_dir)
    for target in targets or [total]:
        t0 = time.perf_counter()
        stop = None if target >= total else target
        if run_epochs(run_dir) is None:
            # the benchmark's own run folder without a checkpoint: a start killed before its first one
            summary = train(cfg, sessions, run_dir, TrainOptions(split_file=run.split_file, max_steps=stop, overwrite=True,
                            progress=progress))
        else:
            summary = resume(run_dir, max_steps=stop, progress=progress)
        seconds += time.perf_counter() - t0
        trained, prev = trained + summary.images_seen - prev, summary.images_seen
        if summary.status == "interrupted":
            save()
            raise KeyboardInterrupt
        if summary.steps not in done:
            ranges_metrics, per_scene = _score_point(run_dir, scoring.scenes, scoring.ranges, scoring.device)
            points.append({"step": summary.steps, "images_seen": summary.images_seen, "ranges": ranges_metrics,
                           "scenes": per_scene})
            done.add(summary.steps)
            full = max(scoring.ranges, key=lambda r: r.max_m - r.min_m).label
            say(f"    {run.spec.title}: {summary.images_seen} images seen, {scoring.split_name} abs_rel {full} "
                f"{ranges_metrics.get(full, {}).get('abs_rel', math.nan):.4f}")
            save()
    assert summary is not None
    points.sort(key=lambda p: p["step"])
    if trained == 0 and summary.status == "finished":  # finished before this call: nothing trained, no time
        seconds = 0.0
    rate = trained / seconds if seconds > 0 else 0.0  # setup and checkpoints included
    return TrainedRun(run.spec, run_dir, summary.status, summary.steps, summary.images_seen, seconds, rate,
                      summary.last_loss, summary.seconds_total)


def _csv(curves: dict[str, list[dict[str, Any]]], refs: dict[str, dict[str, dict[str, float]]]) -> str:
    head = ["method", "kind", "step", "images_seen", "range", *METRIC_NAMES, "n_images"]
    lines = [",".join(head)]
    for name, pts in curves.items():
        for p in pts:
            for label, m in p["ranges"].items():
                lines.append(",".join([name, "curve", str(p["step"]), str(p["images_seen"]), label,
                                       *[repr(float(m.get(k, math.nan))) for k in METRIC_NAMES], str(m.get("n_images", ""))]))
    for name, by_range in refs.items():
        for label, m in by_range.items():
            lines.append(",".join([name, "reference", "", "", label, *[repr(float(m.get(k, math.nan))) for k in METRIC_NAMES],
                                   str(m.get("n_images", ""))]))
    return "\n".join(lines) + "\n"


def _scenes_csv(curves: dict[str, list[dict[str, Any]]]) -> str:
    """The curve points' per-scene rows: method, step, images_seen, scene, range, metrics, n_pixels."""

    lines = [",".join(["method", "step", "images_seen", "scene", "range", *METRIC_NAMES, "n_pixels"])]
    for name, pts in curves.items():
        for p in pts:
            for scene, label, *vals in p.get("scenes", []):
                metrics, n_pixels = vals[:-1], vals[-1]
                lines.append(",".join([name, str(p["step"]), str(p["images_seen"]), str(scene), label,
                                       *[f"{float(v):.6g}" for v in metrics], str(int(n_pixels))]))
    return "\n".join(lines) + "\n"


def _png(curves: dict[str, list[dict[str, Any]]], refs: dict[str, dict[str, dict[str, float]]], full: str,
         title: str) -> bytes:
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 5), dpi=110)
    ax = fig.add_subplot(1, 1, 1)
    for name, pts in curves.items():
        xs = [p["images_seen"] for p in pts if full in p["ranges"]]
        ys = [p["ranges"][full].get("abs_rel", math.nan) for p in pts if full in p["ranges"]]
        style = "--" if name.startswith("supervised") else "-"
        ax.plot(xs, ys, style, marker="o", label=name)
    for i, (name, by_range) in enumerate(refs.items()):
        v = by_range.get(full, {}).get("abs_rel", math.nan)
        if math.isfinite(v):
            ax.axhline(v, linestyle=":", color=f"C{(len(curves) + i) % 10}", label=f"{name} {v:.3f}")
    if any(len(p) > 1 for p in curves.values()):
        from matplotlib.ticker import FuncFormatter

        ax.set_xscale("log")
        ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        ax.xaxis.set_minor_formatter(FuncFormatter(lambda v, _: ""))
    ax.set_xlabel("images seen per model")
    ax.set_ylabel(f"abs_rel, {full}, validation split (lower is better)")
    ax.set_title(title, fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    return buf.getvalue()


def write_curves(out_dir: Path, curves: dict[str, list[dict[str, Any]]], result: Any, *, title: str,
                 notes: Sequence[str] = ()) -> dict[str, Path]:
    """learning_curves.png / .csv / .json in ``out_dir``: ``curves`` (method -> points) and, as
    lines, the prior rows (plain rows) of ``result``: the priors scored on the curves' own scenes
    (``mbrig bench depth``: the validation split), or a final table's."""
    full = max(result.ranges, key=lambda r: r.max_m - r.min_m).label
    refs: dict[str, dict[str, dict[str, float]]] = {}
    for row in result.rows:
        if row.method.startswith("prior") and not row.pp:
            refs.setdefault(row.method, {})[row.depth_range.label] = {**row.metrics, "n_images": row.n_images}
    out = Path(out_dir)
    data = {"status": "done", "full_range": full, "curves": curves, "references": refs, "notes": list(notes)}
    return {"learning_curves.json": atomic_write_json(out / CURVES_JSON, data),
            "learning_curves.csv": atomic_write_text(out / "learning_curves.csv", _csv(curves, refs)),
            "learning_curves_scenes.csv": atomic_write_text(out / "learning_curves_scenes.csv", _scenes_csv(curves)),
            "learning_curves.png": atomic_write_bytes(out / "learning_curves.png", _png(curves, refs, full, title))}
