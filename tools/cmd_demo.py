"""``mbrig demo``: the main job end to end on the virtual rig, with one report."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
from pathlib import Path

from mbrig.errors import UsageError
from mbrig.imagesize import ImageSize
from mbrig.tools.args import parse_size
from mbrig.tools.demo_pipeline import DemoConfig, run_demo
from mbrig.tools.depth_experiment import replace_budget
from mbrig.train.config import input_multiple

__all__ = ["DESCRIPTION", "EPILOG", "register", "run"]

log = logging.getLogger(__name__)

DESCRIPTION = """\
Runs the lab workflow on the virtual rig with the same code a lab uses: starts the simulated
Zaber stage on a pseudo-terminal (driven by mbrig's real driver over pyserial), writes a ChArUco
board spec, captures an intrinsics set, a stage set and N small-object scenes at 0, 2 and 10 mm
through the capture session, calibrates the camera (report.png), the stage axis and the true
baselines, rectifies the scenes and checks the rectification (dy, epipolar picture), trains the
multi-baseline model and single-baseline baselines briefly with the same budget, evaluates them
per depth range and writes OUT/report.md with the pictures. It says at the end where everything is.

The default finishes in about 10 minutes on 2 CPU cores (24 scenes; multi, single(small) and
single(wide) with a ResNet-18 encoder at 192x256); --quick in about 2 minutes (6 scenes, multi and
single(wide) at 96x128). The brief training shows the workflow, not the method: the paper's
comparison at a real budget is `mbrig bench depth`.
"""
EPILOG = """\
examples:
  mbrig demo                      # into ./demo-out, about 10 min on 2 cores
  mbrig demo --quick --out /tmp/demo
  mbrig demo --scenes 40 --epochs 8 --out demo-long
"""


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="demo-out", metavar="DIR",
                        help="demo folder (default ./demo-out; an earlier demo there is replaced)")
    parser.add_argument("--quick", action="store_true", help="the small demo (about 2 min on 2 cores)")
    parser.add_argument("--scenes", type=int, default=None, help="small-object scenes to capture (default 24, quick 6)")
    parser.add_argument("--test-scenes", type=int, default=None, help="of those, held out for evaluation (default 4, quick 2)")
    parser.add_argument("--epochs", type=int, default=None, help="training epochs per model (default 4, quick 2)")
    parser.add_argument("--encoder", choices=("resnet18", "vgg"), default=None,
                        help="encoder of every model (default resnet18: VGG is the paper's, too slow for a CPU demo)")
    parser.add_argument("--size", default=None, metavar="HxW", help="training size (default 192x256, quick 96x128)")
    parser.add_argument("--seed", type=int, default=None, help="seed of the scenes and the training (default 0)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--device", default=None, help="training device: auto (default), cpu, cuda")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars while training")


def run(args: argparse.Namespace) -> int:
    for name in ("scenes", "epochs", "threads"):
        v = getattr(args, name)
        if v is not None and v < (0 if name == "threads" else 1):
            raise UsageError(f"--{name} must be >= {0 if name == 'threads' else 1}, got {v}")
    if args.test_scenes is not None and args.test_scenes < 1:
        raise UsageError(f"--test-scenes must be >= 1, got {args.test_scenes}")
    cfg = DemoConfig.preset(args.quick, scenes=args.scenes, test_scenes=args.test_scenes, seed=args.seed,
                            debug=bool(getattr(args, "debug", False)), progress=not args.no_progress)
    if cfg.test_scenes >= cfg.scenes:
        raise UsageError(f"--test-scenes {cfg.test_scenes} must be fewer than --scenes {cfg.scenes} (some scenes train)")
    size = parse_size(args.size)
    budget = replace_budget(cfg.budget, epochs=args.epochs, encoder=args.encoder, threads=args.threads,
                            device=args.device, seed=args.seed,
                            height=size[0] if size else None, width=size[1] if size else None)
    if args.encoder == "vgg" and size is None:  # VGG needs sides divisible by 128
        budget = replace_budget(budget, height=128, width=256)
    multiple = input_multiple(budget.encoder)
    if not ImageSize(budget.height, budget.width).divisible_by(multiple):
        raise UsageError(f"--size {budget.height}x{budget.width}: the {budget.encoder} encoder needs both sides divisible "
                         f"by {multiple}")

    cfg = dataclasses.replace(cfg, budget=budget)
    out = Path(args.out)
    print(f"mbrig demo{' --quick' if cfg.quick else ''}: the lab workflow on the virtual rig, into {out.resolve()}")
    result = run_demo(cfg, out, say=lambda text: print(text, flush=True))
    print("")
    print(f"finished in {result.seconds:.0f} s" + ("" if result.ok else " with steps that did not run:"))
    for s in result.steps:
        if s.status != "done":
            print(f"  {s.title}: {s.status}" + (f" ({s.lines[-1]})" if s.lines else ""))
    print("where everything is:")
    print(f"  report:       {result.report}")
    print(f"  session:      {out / 'session'} (board, calib/, scenes/, rig.json, report.png, rectified/)")
    print(f"  runs:         {out / 'runs'}")
    print(f"  evaluation:   {out / 'eval'} (eval.md, eval.csv, metrics_table.png, qualitative.png)")
    sys.stdout.flush()
    return 0 if result.ok else 1
