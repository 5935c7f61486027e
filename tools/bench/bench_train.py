"""``mbrig bench train``: training throughput (images/s) and the data pipeline's share of step time.

For each model (multi: the paper's three decoders; single: one decoder on one pair) and size
(128x256, 256x512) it runs the real trainer (:func:`mbrig.train.trainer.train`) for a few steps on
a rectified set stored at a webcam's resolution (default 1280x720 PNGs, made by the layered-plane
maker or rendered by the virtual rig), and reports what the trainer measured over the steps after
the first (warm-up): images/s (forward, loss, backward, Adam step and waiting for data) and the
share of that time spent waiting for the DataLoader (target <= 10 %). It also times decoding and
resizing alone in this process (what one batch costs without workers), as a share of the step.

Then, on a random batch of the same shape in this process (:mod:`mbrig.tools.bench.train_split`):
the FLOPs of one step (forward + backward, 2 per multiply-add), the step timed in turns (A B A B)
beside the dense 3x3 convolutions of ``mbrig bench infer`` (the conv limit, measured in the same
run), the fraction of that limit the step reaches, and the split of the step over encoder,
decoders, warps, SSIM, the other loss terms and the optimiser.

All cases run in the same process on the same data, so their ratios compare directly. CPU by
default on a machine without CUDA; CUDA when present (``--device``). The default run is short (a
couple of minutes on 2 cores): batch 2, 3 timed steps; ``--steps``, ``--batch`` make it longer.
"""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import tempfile
import time
from pathlib import Path

import torch

from mbrig.errors import UsageError
from mbrig.formats.rectified import RectifiedSet
from mbrig.imagesize import ImageSize
from mbrig.tools.bench.train_split import StepCase, analyse_step
from mbrig.tools.recipe_flags import add_switches, given_switches, recipe_with_switches, switches_text
from mbrig.train.config import ModelConfig
from mbrig.train.data import TripletDataset, discover_scenes
from mbrig.train.distributed import pick_device
from mbrig.train.train_config import DataConfig, OptimConfig, TrainConfig
from mbrig.train.run_options import TrainOptions
from mbrig.train.trainer import train
from mbrig.train.virtual_sets import write_layered_set, write_virtual_set

__all__ = ["HELP", "DESCRIPTION", "EPILOG", "register", "run"]

log = logging.getLogger(__name__)

HELP = "training images/s of multi and single at 128x256 and 256x512, and the data pipeline's share of step time"
DESCRIPTION = __doc__
EPILOG = """\
examples:
  mbrig bench train                                   # multi and single, 128x256 and 256x512, short
  mbrig bench train --steps 10 --batch 8 --workers 2  # the paper's batch, longer
  mbrig bench train --source virtual --device cuda --amp --channels-last
  mbrig bench train --models multi --encoder resnet18 --sizes 128x256 --batch 4   # the issue-13 case
  mbrig bench train --no-split                        # the trainer's figures only, no analysis
  mbrig bench train --models multi --encoder resnet18 --sizes 128x256 --batch 4 --recipe fast   # the fast recipe's loss
  mbrig bench train --models multi --encoder resnet18 --sizes 128x256 --batch 4 --coarse-scales 2   # plus a switch
"""

DATA_SHARE_TARGET = 0.10


def _hw(text: str) -> ImageSize:
    try:
        return ImageSize.parse(text)
    except ValueError:
        raise UsageError(f"size {text!r}: give HxW, e.g. 256x512") from None


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--models", default="multi,single", help="comma list of multi, single (default both)")
    parser.add_argument("--sizes", default="128x256,256x512", help="comma list of HxW training sizes")
    parser.add_argument("--encoder", default="vgg", choices=("vgg", "resnet18"), help="encoder (default vgg)")
    parser.add_argument("--steps", type=int, default=3, help="timed steps per case after 1 warm-up step (3)")
    parser.add_argument("--batch", type=int, default=0, help="batch size (default 2 on CPU, 8 on CUDA)")
    parser.add_argument("--workers", type=int, default=2, help="DataLoader workers (default 2)")
    parser.add_argument("--scenes", type=int, default=8, help="scenes in the benchmark set (default 8)")
    parser.add_argument("--source", choices=("layered", "virtual"), default="layered",
                        help="how the set is made: layered planes (fast) or the virtual-rig renderer")
    parser.add_argument("--source-size", default="720x1280", metavar="HxW", help="stored image size (720x1280)")
    parser.add_argument("--device", default="auto", help="auto (CUDA when present), cpu, cuda")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--amp", action="store_true", help="mixed precision (CUDA)")
    parser.add_argument("--channels-last", action="store_true", help="channels_last memory format")
    parser.add_argument("--keep", metavar="DIR", help="keep the set and runs in DIR (default: a temporary folder)")
    parser.add_argument("--recipe", choices=("paper", "fast"), default="paper",
                        help="the training recipe whose loss the steps compute (default paper; see mbrig train --recipe)")
    add_switches(parser.add_argument_group(
        "recipe switches", "each sets one field of mbrig.train.recipe.Recipe on top of --recipe (as in mbrig train)"))
    parser.add_argument("--no-split", action="store_true", help="skip the FLOPs, the time split and the conv limit")


def _load() -> str:
    try:
        return "load average %.1f on %d cores" % (os.getloadavg()[0], os.cpu_count() or 0)
    except OSError:
        return "load average unknown"


def _replicate(session: Path, distinct: int, needed: int) -> None:
    """Hard-link (copy where links fail) the distinct scene folders until ``needed`` exist."""

    rect = RectifiedSet(session).path
    for j in range(distinct, needed):
        dst = rect / f"{j:04d}"
        if dst.exists():
            continue
        src = rect / f"{j % distinct:04d}"
        tmp = rect / f".{j:04d}.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        for f in src.iterdir():
            try:
                os.link(f, tmp / f.name)
            except OSError:
                shutil.copy2(f, tmp / f.name)
        os.replace(tmp, dst)


def _decode_seconds(scenes, height: int, width: int, n: int) -> float:
    """Seconds to read, decode and resize one sample (three views), median of ``n`` in this process."""

    ds = TripletDataset(scenes, height, width, augment=True)
    times = []
    for i in range(n):
        t0 = time.perf_counter()
        ds[i % len(ds)]
        times.append(time.perf_counter() - t0)
    times.sort()
    return times[len(times) // 2]


def run(args: argparse.Namespace) -> int:
    models = [m.strip() for m in args.models.split(",") if m.strip()]
    if not models or any(m not in ("multi", "single") for m in models):
        raise UsageError(f"--models {args.models!r}: a comma list of multi, single")
    sizes = [_hw(s) for s in args.sizes.split(",") if s.strip()]
    if args.steps < 1 or args.scenes < 1:
        raise UsageError("--steps and --scenes must be >= 1")
    if args.threads:
        torch.set_num_threads(args.threads)
    device = pick_device(args.device)
    batch = args.batch or (8 if device.type == "cuda" else 2)
    switches = given_switches(args)
    recipe = recipe_with_switches(args.recipe, switches)
    recipe_text = " ".join(filter(None, (args.recipe, switches_text(switches))))
    src_h, src_w = _hw(args.source_size)
    with tempfile.TemporaryDirectory(prefix="mbrig-bench-train-") as tmp:
        root = Path(args.keep) if args.keep else Path(tmp)
        root.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        if args.source == "virtual":
            session = write_virtual_set(root / "set", args.scenes, size=(src_w, src_h), seed=0)
        else:
            session = write_layered_set(root / "set", args.scenes, size=(src_w, src_h), seed=0)
        needed = (args.steps + 1) * batch  # one epoch covers every step: no worker restart is timed
        _replicate(session, args.scenes, needed)
        scenes = discover_scenes(session)
        print(f"set: {args.scenes} {args.source} scenes stored at {src_w}x{src_h} in {session} "
              f"({time.perf_counter() - t0:.1f} s to make), hard-linked to {len(scenes)} samples")
        print(f"device: {device}, torch threads {torch.get_num_threads()}, batch {batch}, workers {args.workers}, "
              f"encoder {args.encoder}, recipe {recipe_text}, {args.steps} timed steps after 1 warm-up; {_load()}")
        results = []
        for h, w in sizes:
            decode_s = _decode_seconds(scenes, h, w, 5)
            for kind in models:
                cfg = TrainConfig(model=ModelConfig(kind=kind, encoder=args.encoder),
                                  data=DataConfig(height=h, width=w, workers=args.workers, val_fraction=0.0,
                                                  test_fraction=0.0),
                                  optim=OptimConfig(epochs=1000, batch_size=batch), device=str(device),
                                  amp=args.amp, channels_last=args.channels_last, log_every_steps=1000,
                                  recipe=recipe)
                out = root / f"run_{kind}_{h}x{w}"
                if out.exists():
                    shutil.rmtree(out)
                s = train(cfg, [session], out, TrainOptions(max_steps=args.steps + 1, progress=False))
                step_s = batch / s.images_per_s if s.images_per_s > 0 else float("nan")
                serial_share = batch * decode_s / step_s if step_s > 0 else float("nan")
                results.append((kind, h, w, s.images_per_s, s.data_share))
                print(f"  {kind:6s} {h}x{w}: {s.images_per_s:7.2f} images/s, step {step_s:6.2f} s, "
                      f"data wait {100 * s.data_share:5.1f} % of step time (target <= "
                      f"{100 * DATA_SHARE_TARGET:.0f} %), decode+resize alone {1000 * decode_s:.0f} ms/image = "
                      f"{100 * serial_share:.1f} % of a step without workers")
                if not args.keep:
                    shutil.rmtree(out, ignore_errors=True)
                if not args.no_split:
                    case = StepCase(kind, args.encoder, (h, w), batch, args.amp, args.channels_last, recipe)
                    analyse_step(case, device, args.steps)
    if len(models) == 2:
        for h, w in sizes:
            r = {k: ips for k, hh, ww, ips, _ in results if (hh, ww) == (h, w)}
            print(f"  single / multi throughput at {h}x{w}: {r['single'] / r['multi']:.2f}x")
    print(f"  {_load()} (other processes on this machine slow every case)")
    worst = max(r[4] for r in results)
    figures = ", ".join(f"{k} {h}x{w} {ips:.2f} img/s" for k, h, w, ips, _ in results)
    verdict = "meets" if worst <= DATA_SHARE_TARGET else "misses"
    print(f"SUMMARY train: {figures} on {device} (batch {batch}); data wait at most {100 * worst:.1f} % of step time "
          f"({verdict} the <= {100 * DATA_SHARE_TARGET:.0f} % target)")
    return 0
