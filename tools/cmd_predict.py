"""``mbrig predict CKPT IMAGE|FOLDER|--camera N``: disparity, metric depth and a colour picture."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from mbrig.errors import UsageError
from mbrig.tools import args as args_mod
from mbrig.tools.args import parse_size
from mbrig.tools.cmd_eval import add_model_options, parse_baselines, pick_device
from mbrig.train.predict import PredictSetup, RawImageRectifier, list_images, load_model, predict_camera, predict_images

__all__ = ["DESCRIPTION", "EPILOG", "register", "run"]

log = logging.getLogger(__name__)

DESCRIPTION = (
    "Runs only the inference graph of a checkpoint (encoder + decoder 3 of the multi model, or\n"
    "the single model's decoder) on each image and writes, per image STEM, into --out:\n"
    "  STEM_disp.npy   float32 disparity as a fraction of the image width\n"
    "  STEM_depth.npy  float32 depth in metres          (when the focal length and baselines are known)\n"
    "  STEM_depth.png  uint16 depth in millimetres, 0 = invalid\n"
    "  STEM_color.png  the disparity colour-mapped\n"
    "With --calib rig.json the input is undistorted and rectified as the training views were\n"
    "(give raw camera images then), and the rig's focal length and baselines convert disparity to\n"
    "depth; without it, the geometry stored in the checkpoint is used (the images must then be\n"
    "rectified already, at the rectified size: an image far from the training size is warned about).\n"
    "On a folder, an unreadable image is skipped with a warning; the run ends with the count of\n"
    "failures and exits 1 if there were any."
)
EPILOG = """\
example:
  mbrig predict runs/multi sessions/lab1/rectified/0007/L.png --out pred
  mbrig predict runs/multi photos/ --calib sessions/lab1/rig.json --out pred --pp
  mbrig predict runs/multi/model.pt --camera 0 --frames 5 --calib sessions/lab1/rig.json

--camera takes a camera index (0), a device path (/dev/video2) or a video file.
"""


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", metavar="CKPT", help="a run folder or checkpoint file")
    parser.add_argument("input", nargs="?", metavar="IMAGE|FOLDER", help="an image file or a folder of images")
    parser.add_argument("--camera", metavar="N", help="grab from a camera index, device path or video file instead")
    parser.add_argument("--frames", type=int, default=1, help="frames to grab from --camera (default 1)")
    parser.add_argument("--calib", metavar="RIG_JSON", help="rig.json: rectify the input and take f and baselines from it")
    parser.add_argument("--out", default="predictions", metavar="DIR", help="output folder (default ./predictions)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace the outputs of an earlier prediction in --out (without it they are refused)")
    args_mod.add_progress(parser)
    parser.add_argument("--pp", action="store_true", help="Monodepth's flip-and-blend post-processing")
    parser.add_argument("--graph", choices=("fast", "plain"), default="fast",
                        help="fast (default): the inference graph rewritten to do less work, same output to "
                             "float rounding; plain: the graph exactly as trained")
    add_model_options(parser)


def run(args: argparse.Namespace) -> int:
    if (args.input is None) == (args.camera is None):
        raise UsageError("give an IMAGE or FOLDER, or --camera N (one of them)")
    if args.frames < 1:
        raise UsageError("--frames must be >= 1")
    size = parse_size(args.size)
    baselines = parse_baselines(args.baselines_mm)
    loaded = load_model(args.checkpoint, device=pick_device(args.device), graph=args.graph)
    rectifier = RawImageRectifier.from_file(args.calib) if args.calib else None
    geometry = rectifier.geometry if rectifier is not None and rectifier.geometry is not None else loaded.geometry
    if geometry is not None and (args.focal_px is not None or baselines is not None):
        geometry = geometry.with_overrides(fx_px=args.focal_px, baselines_mm=baselines)
    elif geometry is None and args.focal_px is not None and baselines is not None:
        raise UsageError("--focal-px without a rig geometry needs the image width: pass --calib rig.json instead")
    if geometry is None:
        print("note: no focal length/baselines known (no --calib, none in the checkpoint): writing disparity only")
    out = Path(args.out)
    setup = PredictSetup(rectifier=rectifier, geometry=geometry, pp=args.pp, size=size, overwrite=args.overwrite)
    if args.camera is not None:
        results = predict_camera(loaded, args.camera, out, setup, frames=args.frames)
    else:
        images = list_images(args.input)
        failures: list[str] | None = [] if Path(args.input).is_dir() else None  # a folder goes on past a bad image
        results = predict_images(loaded, images, out, setup,
                                 progress=(lambda it: args_mod.progress_bar(args, it, total=len(images), desc="predict",
                                                                            unit="img"))
                                 if len(images) > 1 else None, failures=failures)
    print(f"{loaded.label} ({loaded.description}): {len(results)} image(s) -> {out}/"
          + (f"  [depth with f = {geometry.fx_px:.1f} px at width {geometry.width_px}, "
             f"baseline {loaded.baseline_mm(geometry):g} mm]" if geometry is not None else ""))
    if args.camera is None and failures:
        print(f"mbrig: error: {len(failures)} of {len(images)} image(s) could not be read or were too small, the others were "
              f"predicted; the first: {failures[0]}", file=sys.stderr)
        return 1
    return 0
