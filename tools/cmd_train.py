"""``mbrig train``: train the multi-baseline network (or a single-baseline baseline) on rectified sessions."""

from __future__ import annotations

import argparse
import dataclasses
import functools
import logging
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from mbrig.errors import UsageError
from mbrig.formats.run import RunFolder
from mbrig.tools import args as args_mod
from mbrig.tools.args import image_size_arg
from mbrig.tools.recipe_flags import add_switches
from mbrig.train import data as D
from mbrig.train.config import ENCODERS, MODEL_KINDS, PAIRS
from mbrig.train.recipe import RECIPES, recipe_by_name
from mbrig.train.config_for_data import config_for_data
from mbrig.train.run_folder import existing_run_files
from mbrig.train.train_config import TrainConfig
from mbrig.train.run_options import TrainOptions
from mbrig.train.trainer import resume, train

DESCRIPTION = """\
Trains on one or more rectified SESSION folders (SESSION/rectified/NNNN/{L,R1,R2}.png, written by
`mbrig rectify`). The network sees only L; --model multi is the paper's three-decoder network
(decoder 3 gives the disparity at inference), --model single a Monodepth-style stereo baseline on
one pair (--pair small: L,R1; wide: L,R2). Scenes are split into train/val/test by --split FILE
(JSON {"train": [...], "val": [...], "test": [...]} of scene ids) or by a seed; the split is saved
as RUN/split.json for `mbrig eval`.

The run folder RUN gets log.csv (and TensorBoard logs when tensorboard is installed), a sample
disparity picture per epoch in samples/, last.pt (an atomic checkpoint at every epoch end and
every --checkpoint-every steps: model, optimiser, scheduler, RNG states, config, data
fingerprint) and model.pt when training finishes. `--resume RUN` continues exactly where the run
stopped (Ctrl-C checkpoints and stops after the current step). A NaN or infinite loss stops the
run with a one-line message and keeps the last good checkpoint.

Defaults follow the official code: 256x512, batch 8, Adam lr 1e-4 halved at 3/5 and quartered at
4/5 of all steps, colour augmentation with p = 0.5, no flips, 100 epochs (the paper trained 70).
CUDA is used when present. Several GPUs or machines: run under torchrun (DDP; --batch is per
process, rank 0 logs and checkpoints).
"""
EPILOG = """\
examples:
  mbrig train --data lab/session1 lab/session2 --model multi --epochs 70 --out runs/multi
  mbrig train --data lab/session1 --model single --pair wide --size 128x256 --batch 4 --out runs/wide
  mbrig train --resume runs/multi
  mbrig train --data lab/session1 --model multi --near-m 0.15 --out runs/multi   # heads sized to a 2/10 mm rig
  mbrig train --data lab/session1 --model multi --recipe fast --full-res-loss off --out runs/fast-per-scale
  torchrun --nproc-per-node 4 --no-python mbrig train --data lab/session1 --amp --out runs/multi4
"""

__all__ = ["DESCRIPTION", "EPILOG", "register", "run", "default_workers"]

log = logging.getLogger(__name__)

# Flags that shape the run but are no config field: refused beside --resume like the field flags.
_RUN_ARGS = ("split", "baseline_ratio", "near_m")


def default_workers() -> int:
    """DataLoader workers per process: this machine's cores shared by torchrun's local processes, 1-8.

    Workers change speed only, never results (augmentation draws are per sample)."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    local = max(1, int(os.environ.get("LOCAL_WORLD_SIZE", "1") or 1))
    return max(1, min(8, cores // local))


def _field_default(path: str) -> Any:
    """The default of the TrainConfig field at ``path`` ("optim.batch_size"): the dataclasses hold
    the only defaults."""

    value: Any = TrainConfig()
    for part in path.split("."):
        value = getattr(value, part)
    return value


def _show(value: Any) -> str:
    if isinstance(value, bool):
        return "on" if value else "off"
    return f"{value:g}" if isinstance(value, float) else str(value)


def _pair_fields(first: str, second: str) -> Callable[[Any], dict[str, Any]]:
    """A flag whose value is a pair (height, width / small, wide) that sets two fields; a value
    with named ``height`` and ``width`` (an image size object) is read by name."""

    def fields_of(value: Any) -> dict[str, Any]:
        if hasattr(value, "height") and hasattr(value, "width"):
            value = (value.height, value.width)
        a, b = value
        return {first: a, second: b}

    return fields_of


def _recipe_field(name: str) -> dict[str, Any]:
    return {"recipe": recipe_by_name(name)}


def _recipe_switch(name: str) -> Callable[[Any], dict[str, Any]]:
    """A flag that sets one switch of the recipe chosen by --recipe (paper when not given)."""
    return lambda value: {f"recipe.{name}": value}


def _config_flag(parser: argparse.ArgumentParser, flag: str, fields: str | Callable[[Any], dict[str, Any]],
                 help: str, *, default_text: str | None = None, **kw: Any) -> None:
    """Add ``flag`` (default None: not given) that sets the TrainConfig field ``fields`` (a dotted
    path, or a function from the value to {path: value}); its help shows the dataclass default."""
    dest = flag.lstrip("-").replace("-", "_")
    if default_text is None:
        default_text = _show(_field_default(fields)) if isinstance(fields, str) else ""
    text = f"{help} (default {default_text})" if default_text else help
    if kw.get("action") is None and "choices" not in kw and "metavar" not in kw:
        kw["metavar"] = dest.upper()
    parser.add_argument(flag, dest=dest, default=None, help=text, **kw)
    parser.get_default("_config_fields")[dest] = fields


def register(parser: argparse.ArgumentParser) -> None:
    parser.set_defaults(_config_fields={})
    flag = functools.partial(_config_flag, parser)
    parser.add_argument("--data", nargs="+", metavar="SESSION", help="rectified session folder(s)")
    parser.add_argument("--out", metavar="RUN", help="run folder to create")
    parser.add_argument("--resume", metavar="RUN", help="continue the run in RUN with its saved settings")
    parser.add_argument("--overwrite", action="store_true",
                        help="--out may hold a finished or started run (model.pt, summary.json, log.csv, last.pt): "
                             "replace it (its files are removed once the data are read); without it such a folder "
                             "is refused")
    flag("--model", "model.kind", "network", choices=MODEL_KINDS)
    flag("--pair", "model.pair", "pair of the single model", choices=PAIRS)
    flag("--encoder", "model.encoder", "encoder", choices=ENCODERS)
    flag("--epochs", "optim.epochs", "epochs", type=int)
    flag("--batch", "optim.batch_size", "batch size per process", type=int)
    flag("--size", _pair_fields("data.height", "data.width"), "training size", type=image_size_arg, metavar="HxW",
         default_text=f"{_field_default('data.height')}x{_field_default('data.width')}")
    flag("--lr", "optim.lr", "Adam learning rate", type=float)
    flag("--amp", "amp", "mixed precision (CUDA)", action="store_true")
    flag("--channels-last", "channels_last", "channels_last memory format", action="store_true")
    flag("--workers", "data.workers", "data loading processes", type=int,
         default_text="CPU cores / processes on this machine, at most 8")
    flag("--device", "device", "auto (CUDA if present), cpu, cuda, cuda:N")
    flag("--seed", "seed", "seed of weights, order and augmentation", type=int)
    parser.add_argument("--baseline-ratio", default=None, metavar="auto|R",
                        help="wide/small baseline ratio for the multi model (default auto: from rig.json or the plan)")
    heads = parser.add_mutually_exclusive_group()
    flag = functools.partial(_config_flag, heads)
    flag("--max-disp", _pair_fields("model.max_disp_small", "model.max_disp_wide"),
         "disparity head ranges as fractions of the width, set for 10/54 cm street baselines", type=_max_disp,
         metavar="SMALL,WIDE",
         default_text=f"the official {_show(_field_default('model.max_disp_small'))},"
                      f"{_show(_field_default('model.max_disp_wide'))}")
    heads.add_argument("--near-m", type=float, default=None, metavar="Z",
                       help="size the heads to the rig instead: twice the disparity of a point at Z m, from "
                            "rig.json's focal length and baselines (e.g. 0.15 for a 2/10 mm lab rig)")
    flag = functools.partial(_config_flag, parser)
    parser.add_argument("--split", metavar="FILE", default=None, help="JSON split file by scene")
    flag("--split-seed", "data.split_seed", "seed of the automatic split", type=int)
    flag("--val-fraction", "data.val_fraction", "automatic split: val share", type=float)
    flag("--test-fraction", "data.test_fraction", "automatic split: test share", type=float)
    flag("--color-aug-prob", "data.color_aug_prob", "colour augmentation probability", type=float)
    flag("--checkpoint-every", "checkpoint_every_steps", "also checkpoint every STEPS steps inside an epoch",
         type=int, metavar="STEPS", default_text="0: epoch ends only")
    flag("--log-every", "log_every_steps", "CSV row every STEPS", type=int, metavar="STEPS")
    flag("--threads", "threads", "torch CPU threads", type=int, default_text="0: torch's choice")
    flag("--recipe", _recipe_field, "training recipe: paper (the official code's), fast (full-resolution multi-scale "
         "loss, heads started at 1 m, warm-up and a 3x rate, per-pixel pair minimum) or monodepth2 (single: "
         "full-resolution loss and auto-masking); mbrig.train.recipe",
         choices=tuple(RECIPES), default_text="paper")
    switches = parser.add_argument_group(
        "recipe switches", "each sets one field of mbrig.train.recipe.Recipe on top of --recipe (so --recipe fast "
        "--min-pairs off is the fast recipe without the pair minimum); the run's train_config.json and checkpoints keep "
        "the result")
    add_switches(switches, lambda group, sw: _config_flag(group, sw.flag, _recipe_switch(sw.field), sw.help,
                                                          type=sw.type, metavar=sw.metavar,
                                                          default_text="the recipe's"))
    parser.add_argument("--max-steps", type=int, default=None, help="stop (with a checkpoint) after this many steps in all")
    parser.add_argument("--allow-data-change", action="store_true", help="resume even if the data fingerprint differs")
    args_mod.add_progress(parser)


def _max_disp(text: str) -> tuple[float, float]:
    try:
        small, wide = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give two fractions of the width, SMALL,WIDE (e.g. 0.02,0.1)") from None
    if not (0 < small <= 1 and 0 < wide <= 1):
        raise argparse.ArgumentTypeError(f"{text!r}: both ranges must be in (0, 1] (fractions of the width)")
    return small, wide


def _given_fields(args: argparse.Namespace) -> dict[str, Any]:
    """{dotted field path: value} of the config flags given on the command line."""
    out: dict[str, Any] = {}
    for dest, fields in args._config_fields.items():
        value = getattr(args, dest, None)
        if value is not None:
            out.update({fields: value} if isinstance(fields, str) else fields(value))
    return out


def _replace_fields(config: Any, values: dict[str, Any]) -> Any:
    """``config`` with the fields at the dotted paths of ``values`` replaced (dataclasses.replace,
    once per nested config, so its checks see all its new values together)."""
    here: dict[str, Any] = {}
    nested: dict[str, dict[str, Any]] = {}
    for path, value in values.items():
        head, _, rest = path.partition(".")
        if rest:
            nested.setdefault(head, {})[rest] = value
        else:
            here[head] = value
    for name, sub in nested.items():  # on top of a whole value given for it (--recipe, then its switches)
        here[name] = _replace_fields(here.get(name, getattr(config, name)), sub)
    return dataclasses.replace(config, **here) if here else config


def _build_config(args: argparse.Namespace, rig: Any = None):
    """The TrainConfig of the flags given (the dataclasses' defaults elsewhere; workers default to
    :func:`default_workers`) and the sessions' rig (``rig``: read once by the caller)."""

    values = _given_fields(args)
    values.setdefault("data.workers", default_workers())
    cfg = _replace_fields(TrainConfig(), values)
    ratio = "auto" if args.baseline_ratio is None else args.baseline_ratio
    if ratio == "auto":
        return config_for_data(cfg, args.data, near_m=args.near_m, rig=rig)
    if args.near_m is not None:
        raise UsageError("--near-m sizes the heads from the rig's baselines: use it with --baseline-ratio auto")
    try:
        r = float(ratio)
    except ValueError:
        raise UsageError(f"--baseline-ratio {ratio!r} must be 'auto' or a number (wide / small baseline)") from None
    return _replace_fields(cfg, {"model.baseline_ratio": r})


def _read_rig(data_dirs: Sequence[str]) -> Any:
    """The sessions' combined rig, read once for the config and the trainer (None: a session
    folder is missing; :func:`config_for_data` then says which)."""

    if not all(Path(d).is_dir() for d in data_dirs):
        return None
    return D.combine_rig_info([D.read_rig_info(d) for d in data_dirs])


def run(args: argparse.Namespace) -> int:
    progress = args_mod.show_progress(args)
    if args.max_steps is not None and args.max_steps < 0:
        raise UsageError(f"--max-steps {args.max_steps}: give 0 or more steps")
    if args.resume:
        extra = [f"--{n.replace('_', '-')}" for n in (*args._config_fields, *_RUN_ARGS)
                 if getattr(args, n, None) is not None]
        if extra or args.out:
            raise UsageError(f"--resume uses the run's saved settings; drop {', '.join(extra + (['--out'] if args.out else []))}")
        if args.overwrite:
            raise UsageError("--resume continues the run, --overwrite replaces it: give one of them")
        before = RunFolder(args.resume).summary()
        summary = resume(args.resume, args.data, max_steps=args.max_steps, progress=progress,
                         allow_data_change=args.allow_data_change)
        if before.get("status") == "finished" and before.get("steps") == summary.steps:
            print(f"{args.resume}: the run had already finished; nothing trained (its summary, as saved, follows)")
    else:
        if not args.data:
            raise UsageError("give the training data with --data SESSION [SESSION ...] (folders holding rectified/)")
        if not args.out:
            raise UsageError("give the run folder with --out RUN (or continue one with --resume RUN)")
        replaced = existing_run_files(args.out) if args.overwrite else []
        if replaced:
            print(f"mbrig: note: --overwrite: {args.out} holds a run ({', '.join(replaced)}); it is replaced once the "
                  "data check out", file=sys.stderr)
        rig = _read_rig(args.data)  # once: for the config (baseline ratio, --near-m) and the trainer
        cfg = _build_config(args, rig)
        options = TrainOptions(split_file=args.split, max_steps=args.max_steps, progress=progress,
                               allow_data_change=args.allow_data_change, rig=rig, overwrite=args.overwrite)
        summary = train(cfg, args.data, args.out, options)
    if int(os.environ.get("RANK", "0")) != 0:
        return 0
    val = f", val loss {summary.val_loss:.4f}" if summary.val_loss is not None else ""
    last = f"{summary.last_loss:.4f}" if summary.last_loss is not None else "-"
    # the rate is measured over this call's steps after the first: none when it ran one step or none
    rate = (f"{summary.images_per_s:.2f} images/s, data share {100 * summary.data_share:.1f} %"
            if summary.images_per_s > 0 else "no speed measured (fewer than 2 steps in this call)")
    took = f"{summary.seconds:.0f} s in this call" + (
        "" if summary.seconds_total is None else f", {summary.seconds_total:.0f} s over all calls")
    print(f"{summary.status}: {summary.epochs_done} epoch(s), step {summary.steps}/{summary.total_steps}, "
          f"{summary.images_seen} images seen ({took}), {rate}; last loss {last}{val}")
    print(f"run: {summary.out_dir} (log.csv, samples/, last.pt{', model.pt' if summary.model_path else ''})")
    if summary.status != "finished":
        print(f"continue with: mbrig train --resume {summary.out_dir}")
    return 130 if summary.status == "interrupted" else 0
