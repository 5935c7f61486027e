"""The depth comparison that the demo and ``mbrig bench depth`` share: train the multi-baseline
model and the single-baseline baselines on the same scenes with the same budget, evaluate them
per depth range (the paper's Table I) and draw the table and the qualitative figure.

Everything goes through the training package's public API (``mbrig.train.trainer.train``,
``mbrig.train.evaluate``, ``mbrig.train.eval_figure``); this module only chooses settings,
keeps the budget equal across models and summarises.

Budget: every model gets the same training size, encoder, batch, epochs and scenes, so the
same number of images seen; the summary records what each one actually saw.
"""

from __future__ import annotations

import dataclasses
import io
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from tqdm import tqdm

from mbrig.errors import UsageError
from mbrig.fileio import atomic_write_bytes, atomic_write_json
from mbrig.tools.cmd_eval import pick_device
from mbrig.tools.recipe_flags import recipe_with_switches, switches_text
from mbrig.train import eval_report
from mbrig.train.config import ModelConfig
from mbrig.train.evaluate import METRIC_HEADERS
from mbrig.train.predict import load_model
from mbrig.train.config_for_data import config_for_data
from mbrig.train.train_config import DataConfig, OptimConfig, TrainConfig
from mbrig.train.run_options import TrainOptions
from mbrig.train.trainer import train

__all__ = [
    "ModelSpec",
    "MONODEPTH2_WIDE",
    "MODELS_EXTRA",
    "TrainBudget",
    "TrainedRun",
    "EvalOutcome",
    "MODELS_ALL",
    "SUPERVISED",
    "prior_comparison",
    "write_split_file",
    "write_three_way_split",
    "train_models",
    "evaluate_test_split",
    "full_range_comparison",
    "metrics_table_png",
]

log = logging.getLogger(__name__)

Say = Callable[[str], None]


@dataclass(frozen=True)
class ModelSpec:
    """One model of the comparison: ``kind`` multi|single|supervised, ``pair`` small|wide (single
    only; the supervised oracle predicts the wide pair's disparity); ``recipe``: a named recipe of
    its own (:data:`mbrig.train.recipe.RECIPES`, e.g. ``monodepth2``) instead of the budget's
    (``""``: the budget's)."""

    kind: str
    pair: str = "wide"
    recipe: str = ""

    @property
    def name(self) -> str:
        """Folder name and table label: ``multi``, ``single_small``, ``single_wide``, ``supervised``,
        ``monodepth2_wide`` (a single model with a recipe of its own)."""
        if self.kind == "single":
            return f"{self.recipe or 'single'}_{self.pair}"
        return self.kind

    @property
    def title(self) -> str:
        if self.kind == "single" and self.recipe:
            return f"{self.recipe}-style({self.pair})"
        return {"multi": "multi", "supervised": "supervised (oracle)"}.get(self.kind, f"single({self.pair})")

    def saved(self) -> dict[str, str]:
        """The spec as bench_depth.json keeps it (``recipe`` only when set, so the settings of
        benchmarks saved before the field read the same)."""
        return {k: v for k, v in dataclasses.asdict(self).items() if k != "recipe" or v}


MODELS_ALL: tuple[ModelSpec, ...] = (ModelSpec("multi"), ModelSpec("single", "small"), ModelSpec("single", "wide"))
#: The Monodepth2-style stereo baseline (:meth:`mbrig.train.recipe.Recipe.monodepth2`) on the wide pair: the
#: model the paper's 24 % is measured against; ``mbrig bench depth --models ...,monodepth2_wide``.
MONODEPTH2_WIDE = ModelSpec("single", "wide", "monodepth2")
#: Models ``--models`` accepts beyond :data:`MODELS_ALL`.
MODELS_EXTRA: tuple[ModelSpec, ...] = (MONODEPTH2_WIDE, ModelSpec("single", "small", "monodepth2"))
#: The oracle reference: the single network trained on the ground-truth disparity (:mod:`mbrig.train.supervised`).
SUPERVISED = ModelSpec("supervised")


def _recipe_text(name: str, switches: Sequence[tuple[str, Any]]) -> str:
    return " ".join(filter(None, (name, switches_text(switches))))


@dataclass(frozen=True)
class TrainBudget:
    """What every model of a comparison is trained with (the same for all of them).

    height, width: training input (px; divisible by the encoder's multiple: 128 VGG, 32 ResNet-18);
    epochs, batch: per model; threads: torch CPU threads (0: torch's choice); workers: data loader
    processes; device: auto|cpu|cuda; lr: Adam learning rate; amp: mixed precision (CUDA only);
    near_m: size the disparity heads to the rig for this nearest depth (``mbrig train --near-m``),
    None keeps the official ranges (0.08 / 0.3 of the width, set for street baselines);
    recipe: the training recipe of every model, ``"paper"`` (the official code's) or ``"fast"``
    (:mod:`mbrig.train.recipe`);
    recipe_switches: (Recipe field, value) pairs set on top of it (``--full-res-loss on`` ...,
    :mod:`mbrig.tools.recipe_flags`);
    oracle_recipe: the supervised oracle's recipe. ``"fast"`` (default): ``Recipe.fast()``, whose
    start, warm-up and 3x rate are what the oracle learns fastest with (its loss is the ground
    truth's, so only those act), whatever the models' recipe, so the oracle row is the budget's
    bound for both recipes; ``"same"``: the models' recipe and switches (benchmarks saved before
    the field existed, whose oracle trained at the models' rate).
    """

    encoder: str = "resnet18"
    height: int = 128
    width: int = 256
    epochs: int = 2
    batch: int = 2
    lr: float = 1e-4
    threads: int = 0
    workers: int = 0
    device: str = "auto"
    amp: bool = False
    seed: int = 0
    near_m: float | None = None
    recipe: str = "paper"
    recipe_switches: tuple[tuple[str, Any], ...] = ()
    oracle_recipe: str = "fast"

    #: ``oracle_recipe`` of saved settings that predate the field (their oracle took the models' recipe)
    ORACLE_RECIPE_BEFORE_FIELD: ClassVar[str] = "same"

    def __post_init__(self) -> None:  # pairs read back from JSON come as lists
        object.__setattr__(self, "recipe_switches", tuple((str(k), v) for k, v in self.recipe_switches))
        if self.oracle_recipe not in ("fast", "same"):
            raise ValueError(f"oracle_recipe {self.oracle_recipe!r}: use fast or same")

    @classmethod
    def from_saved(cls, settings: dict[str, Any]) -> "TrainBudget":
        """The budget of a saved ``budget_settings`` dict (bench_depth.json); one saved before the
        ``oracle_recipe`` field gets :attr:`ORACLE_RECIPE_BEFORE_FIELD`."""
        return cls(**{"oracle_recipe": cls.ORACLE_RECIPE_BEFORE_FIELD, **settings})

    def recipe_for(self, kind: str, own: str = "") -> tuple[str, tuple[tuple[str, Any], ...]]:
        """(recipe name, switches) a model of ``kind`` (multi|single|supervised) trains with;
        ``own``: the model's own named recipe (:attr:`ModelSpec.recipe`), which takes no switches."""
        if own:
            return own, ()
        if kind == "supervised" and self.oracle_recipe == "fast":
            return "fast", ()
        return self.recipe, self.recipe_switches

    @property
    def recipe_text(self) -> str:
        """The models' recipe as flags: ``paper``, or ``fast --min-pairs off``."""
        return _recipe_text(self.recipe, self.recipe_switches)

    @property
    def oracle_recipe_text(self) -> str:
        """The supervised oracle's recipe as flags (``fast``, or the models' with ``same``)."""
        return _recipe_text(*self.recipe_for("supervised"))

    def describe(self, n_train: int) -> str:
        steps = self.epochs * math.ceil(n_train / self.batch)
        heads = "official head ranges" if self.near_m is None else f"heads sized to a nearest depth of {self.near_m:g} m"
        return (f"{self.encoder} encoder at {self.height}x{self.width}, batch {self.batch}, {self.epochs} epoch(s) of "
                f"{n_train} training scenes = {steps} steps, about {steps * self.batch} images seen per model; {heads}; "
                f"recipe {self.recipe_text}")


@dataclass(frozen=True)
class TrainedRun:
    """A training run of one model as one call left it: seconds and images_per_s are this call's;
    seconds_total is the training time of every call that trained it (summary.json's; None when
    not recorded)."""

    spec: ModelSpec
    run_dir: Path
    status: str
    steps: int
    images_seen: int
    seconds: float
    images_per_s: float
    last_loss: float | None
    seconds_total: float | None = None

    def line(self) -> str:
        loss = "-" if self.last_loss is None else f"{self.last_loss:.4f}"
        total = self.seconds_total
        if self.status == "finished" and self.seconds == 0:  # (a resume of a finished run: nothing trained)
            took = "" if total is None else f" (its training took {total:.0f} s over its calls)"
            return (f"{self.spec.title}: finished before this call, {self.steps} steps, {self.images_seen} images "
                    f"seen, last loss {loss}; nothing trained{took}; run {self.run_dir}")
        if total is not None and total > self.seconds + 1.0:  # resumed: earlier calls trained it too
            return (f"{self.spec.title}: {self.status}, {self.steps} steps, {self.images_seen} images seen in "
                    f"{total:.1f} s over all calls ({self.seconds:.1f} s and {self.images_per_s:.2f} images/s in "
                    f"this one), last loss {loss}; run {self.run_dir}")
        return (f"{self.spec.title}: {self.status}, {self.steps} steps, {self.images_seen} images seen in "
                f"{self.seconds:.1f} s ({self.images_per_s:.2f} images/s), last loss {loss}; run {self.run_dir}")


@dataclass
class EvalOutcome:
    """The evaluation: the table (markdown), the files written and the raw result."""

    result: Any
    table_md: str
    files: dict[str, Path] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


def write_split_file(path: str | Path, scene_ids: Sequence[str], n_test: int) -> tuple[list[str], list[str]]:
    """A by-scene split: the last ``n_test`` scene ids are the test set, the rest train.

    Returns (train, test). At least one scene stays in each part."""
    train, _, test = write_three_way_split(path, scene_ids, 0, n_test)
    return train, test


def write_three_way_split(path: str | Path, scene_ids: Sequence[str], n_val: int,
                          n_test: int) -> tuple[list[str], list[str], list[str]]:
    """A by-scene split into train, val and test: the last ``n_test`` scene ids (in sorted order)
    are the test set, the ``n_val`` before them the validation set, the rest train. Returns
    (train, val, test); train and test keep at least one scene each, val may be empty."""
    ids = sorted(scene_ids)
    if len(ids) < 2:

        raise UsageError(f"{len(ids)} scene(s): the comparison needs at least 2 (train and test)")
    n_test = min(max(1, int(n_test)), len(ids) - 1)
    n_val = min(max(0, int(n_val)), len(ids) - 1 - n_test)
    n_train = len(ids) - n_test - n_val
    train, val, test = ids[:n_train], ids[n_train:n_train + n_val], ids[n_train + n_val:]
    atomic_write_json(path, {"train": train, "val": val, "test": test})
    return train, val, test


def _train_config(spec: ModelSpec, budget: TrainBudget, sessions: Sequence[Path]):
    cfg = TrainConfig(
        model=ModelConfig(kind=spec.kind, pair=spec.pair, encoder=budget.encoder),
        data=DataConfig(height=budget.height, width=budget.width, workers=budget.workers, val_fraction=0.0,
                        test_fraction=0.0),
        optim=OptimConfig(epochs=budget.epochs, batch_size=budget.batch, lr=budget.lr),
        seed=budget.seed, device=budget.device, amp=budget.amp, threads=budget.threads, log_every_steps=1,
        recipe=recipe_with_switches(*budget.recipe_for(spec.kind, spec.recipe)),
    )
    return config_for_data(cfg, [str(s) for s in sessions], near_m=budget.near_m)


def train_models(specs: Sequence[ModelSpec], budget: TrainBudget, sessions: Sequence[str | Path], split_file: Path,
                 runs_dir: Path, *, say: Say = print, progress: bool = False) -> list[TrainedRun]:
    """Train each model in turn with the same budget; returns what each run did."""

    sessions = [Path(s) for s in sessions]
    out: list[TrainedRun] = []
    for spec in specs:
        cfg = _train_config(spec, budget, sessions)
        run_dir = Path(runs_dir) / spec.name
        say(f"  training {spec.title} (baseline ratio {cfg.model.baseline_ratio:.3f}) into {run_dir} ...")
        t0 = time.perf_counter()
        summary = train(cfg, [str(s) for s in sessions], run_dir, TrainOptions(split_file=split_file, progress=progress))
        run = TrainedRun(spec, run_dir, summary.status, summary.steps, summary.images_seen,
                         time.perf_counter() - t0, summary.images_per_s, summary.last_loss, summary.seconds_total)
        say("  " + run.line())
        out.append(run)
        if summary.status == "interrupted":  # Ctrl-C: the trainer checkpointed; stop the comparison too
            raise KeyboardInterrupt
    return out


def evaluate_test_split(runs: Sequence[TrainedRun], sessions: Sequence[str | Path], out_dir: Path,
                        config: eval_report.EvalConfig, *, title: str = "Evaluation", progress: bool = False,
                        references: Any = False) -> EvalOutcome:
    """Evaluate the runs (:func:`mbrig.train.eval_report.evaluate_runs`: eval.md, eval.csv,
    qualitative.png) on ``config``'s split (its ``device``: ``auto`` picks one), plus
    metrics_table.png, in ``out_dir``; ``progress``: a bar over the scenes; ``references``: True
    or the fitted priors (:mod:`mbrig.train.references`) add their rows."""

    config = dataclasses.replace(config, device=pick_device(config.device))
    out_dir = Path(out_dir)
    models = [load_model(r.run_dir, device=config.device, label=r.spec.name) for r in runs]
    report = eval_report.evaluate_runs(models, [str(s) for s in sessions], out_dir, config, title=title,
                                       progress=_scene_bar if progress else None, references=references)
    files: dict[str, Path] = {"eval.md": report.md_path, "eval.csv": report.csv_path,
                              "metrics_table.png": metrics_table_png(report.result, out_dir / "metrics_table.png",
                                                                     title=title)}
    if report.figure_path is not None:
        files["qualitative.png"] = report.figure_path
    return EvalOutcome(report.result, report.markdown, files, list(report.result.notes))


def _scene_bar(it):
    return tqdm(it, desc="eval", unit="scene", leave=False)


def full_range_comparison(result: Any, pp: bool = False) -> dict[str, Any] | None:
    """The multi model's abs_rel over the widest range against the best single model's.

    Returns {"range", "multi", "best_single", "best_single_name", "ratio", "lower_pct"} or None
    when the table has no multi row or no single row with a finite value."""
    if not result.ranges:
        return None
    widest = max(result.ranges, key=lambda r: r.max_m - r.min_m)
    rows = [r for r in result.rows if r.depth_range == widest and r.pp == pp]
    multi = [r for r in rows if r.model.startswith("multi")]
    singles = [r for r in rows if r.model.startswith("single") and math.isfinite(r.metrics.get("abs_rel", math.nan))]
    if not multi or not singles or not math.isfinite(multi[0].metrics.get("abs_rel", math.nan)):
        return None
    best = min(singles, key=lambda r: r.metrics["abs_rel"])
    m, s = float(multi[0].metrics["abs_rel"]), float(best.metrics["abs_rel"])
    ratio = m / s if s > 0 else math.nan
    return {"range": widest.label, "multi": m, "best_single": s, "best_single_name": best.model, "ratio": ratio,
            "lower_pct": 100.0 * (1.0 - ratio) if math.isfinite(ratio) else math.nan, "pp": pp}


def _short(model: str) -> str:
    """``single(wide), resnet18`` -> ``single(wide)``; the oracle's ``oracle, ...`` -> ``supervised``."""
    name = model.split(",")[0].strip()
    return "supervised" if name == "oracle" else name


def prior_comparison(result: Any) -> dict[str, Any] | None:
    """Each trained row's full-range abs_rel against the best prior row's (plain rows, the widest range).

    Returns {"range", "best_prior", "best_prior_name", "ratios": {model: its abs_rel / the best prior's}}
    (models named ``multi``, ``single(small)``, ``supervised``; a ratio < 1: the model beats the prior
    that never sees the image) or None without a finite prior."""
    if not result.ranges:
        return None
    widest = max(result.ranges, key=lambda r: r.max_m - r.min_m)
    rows = [r for r in result.rows if r.depth_range == widest and not r.pp]
    priors = [r for r in rows if r.method.startswith("prior") and math.isfinite(r.metrics.get("abs_rel", math.nan))]
    if not priors:
        return None
    best = min(priors, key=lambda r: r.metrics["abs_rel"])
    p = float(best.metrics["abs_rel"])
    ratios = {_short(r.model): float(r.metrics.get("abs_rel", math.nan)) / p if p > 0 else math.nan
              for r in rows if not r.method.startswith("prior")}
    return {"range": widest.label, "best_prior": p, "best_prior_name": best.method, "ratios": ratios}


def metrics_table_png(result: Any, path: str | Path, title: str = "Evaluation") -> Path:
    """The table as a picture (one block per range), written atomically."""

    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    names = list(METRIC_HEADERS)
    cells = []
    for row in result.rows:
        vals = [row.metrics.get(n, math.nan) for n in names]
        cells.append([row.depth_range.label, row.method] + ["-" if not math.isfinite(v) else f"{v:.4f}" for v in vals]
                     + [str(row.n_images)])
    header = ["Range", "Method"] + [METRIC_HEADERS[n] for n in names] + ["Images"]
    fig = Figure(figsize=(13, 0.6 + 0.28 * (len(cells) + 1)), dpi=110)
    ax = fig.add_axes((0.01, 0.01, 0.98, 0.86))
    ax.set_axis_off()
    if cells:
        tab = ax.table(cellText=cells, colLabels=header, loc="upper center", cellLoc="center")
        tab.auto_set_font_size(False)
        tab.set_fontsize(8)
        tab.auto_set_column_width(list(range(len(header))))
    fig.suptitle(f"{title}: lower is better for the errors, higher for the δ columns", fontsize=10)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight", pad_inches=0.1)
    return atomic_write_bytes(path, buf.getvalue())


def replace_budget(budget: TrainBudget, **changes: Any) -> TrainBudget:
    """``dataclasses.replace`` for budgets (options that override a preset)."""
    return dataclasses.replace(budget, **{k: v for k, v in changes.items() if v is not None})


__all__ += ["replace_budget"]
