"""``mbrig calibrate``: camera intrinsics with a quality report; the stage axis and baselines."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from mbrig.calibrate.detect import expand_images
from mbrig.calibrate.pipeline import find_board, run_intrinsics, run_stage, session_is_virtual
from mbrig.errors import UsageError
from mbrig.formats.rigfile import RIG_FILE
from mbrig.formats.session import SessionFolder
from mbrig.tools import args as args_mod

DESCRIPTION = (
    "`calibrate intrinsics` detects the ChArUco board in SESSION/calib/intrinsics (or the images a "
    "glob names), calibrates with cv2.calibrateCameraExtended, drops outlier corners (> 4 sigma) and "
    "views (> 3x the median error), recalibrates, and writes rig.json, camera.yaml (OpenCV "
    "FileStorage), camera_info.yaml (ROS), report.json and report.png. `calibrate stage` fits the "
    "stage axis, the stage scale and the true baselines from SESSION/calib/stage, computes the "
    "three-view rectification and adds both to rig.json."
)
EPILOG = """\
examples:
  mbrig calibrate intrinsics SESSION --board board.toml
  mbrig calibrate intrinsics 'photos/*.jpg' --board board.toml --out calib/ --model rational
  mbrig calibrate stage SESSION --board board.toml
"""

log = logging.getLogger(__name__)

BOARD_HELP = "board spec (.toml/.json); default SESSION/board.toml, else the board the session's captures recorded"


def register(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="calib_cmd", metavar="STEP")
    p = sub.add_parser("intrinsics", help="camera matrix and distortion from board views", epilog="example:\n  mbrig calibrate intrinsics SESSION --board board.toml\n", formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("source", metavar="SESSION_OR_GLOB", help="a session folder (uses calib/intrinsics/), a folder of images, or a glob in quotes")
    args_mod.add_board(p, help=BOARD_HELP)
    p.add_argument("--model", choices=("standard", "rational", "simple"), default="standard", help="distortion model: standard = k1 k2 p1 p2 k3 (default), rational = + k4 k5 k6, simple = k3 fixed at 0")
    p.add_argument("--out", help="output folder (default: the session folder, or the images' folder)")
    args_mod.add_workers(p, help="detection threads (default: all cores)")
    args_mod.add_progress(p)
    p.add_argument("--no-png", action="store_true", help="skip report.png")
    p = sub.add_parser("stage", help="stage axis, scale and true baselines; the rectification", epilog="example:\n  mbrig calibrate stage SESSION --board board.toml\n", formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("session", metavar="SESSION")
    args_mod.add_board(p, help=BOARD_HELP)
    p.add_argument("--rig", help="rig.json with the intrinsics (default SESSION/rig.json); updated in place")
    p.add_argument("--positions", help="the scenes' capture plan in mm, e.g. 0,2,10 (default: session.json; needed before any scene is captured)")
    p.add_argument("--alpha", type=float, default=0.0, help="rectification crop: 0 = only valid pixels (default), 1 = keep all")
    p.add_argument("--rotations", choices=("after", "joint", "none"), default="after", help="stage rotations: fitted after the translation (default), jointly (board captures at several distances), or not at all")
    args_mod.add_workers(p, help="detection threads (default: all cores)")
    args_mod.add_progress(p)


def _span(lo: float, hi: float, plan: list[float]) -> str:
    """A --positions START:STOP:STEP covering the stage captures and the plan in about ten steps."""
    a, b = min(lo, *plan), max(hi, *plan)
    step = max(1.0, round((b - a) / 10.0))
    return f"{a:g}:{b:g}:{step:g}"


def run(args: argparse.Namespace) -> int:
    cmd = getattr(args, "calib_cmd", None)
    if getattr(args, "workers", None) is not None and args.workers < 1:
        raise UsageError(f"--workers {args.workers}: give 1 or more detection threads (default: all cores)")
    if cmd == "intrinsics":
        src = Path(args.source)
        if not src.exists() and not any(ch in args.source for ch in "*?["):
            raise UsageError(f"{src}: no such folder or image; name the session folder, a folder of photos or a glob")
        session = src if src.is_dir() else None
        board = find_board(args.board, session)
        images = expand_images(args.source)
        if session is not None and SessionFolder(session).is_journaled():
            journaled = SessionFolder(session).intrinsics_images()
            if journaled:
                images = journaled
        out = Path(args.out) if args.out else (session if session is not None else images[0].parent)
        print(f"calibrating from {len(images)} images, board {board.squares_x}x{board.squares_y} {board.dictionary}")
        result, rig, verdicts = run_intrinsics(images, board, out, model=args.model, workers=args.workers,
                                               progress=args_mod.show_progress(args), report_png=not args.no_png,
                                               virtual=session_is_virtual(session))
        K = result.K
        print(f"fx {K[0, 0]:.2f}  fy {K[1, 1]:.2f}  cx {K[0, 2]:.2f}  cy {K[1, 2]:.2f}  dist {', '.join(f'{d:.5f}' for d in result.dist)}")
        for d in result.dropped:
            print(f"dropped {d.source}: {d.reason}")
        for v in verdicts:
            print(v.line())
        print(f"wrote {out / RIG_FILE}, camera.yaml, camera_info.yaml, report.json" + ("" if args.no_png else ", report.png"))
        return 0
    if cmd == "stage":
        if not 0.0 <= args.alpha <= 1.0:
            raise UsageError(f"--alpha {args.alpha:g}: give 0 (only valid pixels) .. 1 (every source pixel)")
        plan_mm = args_mod.parse_positions_list(args.positions)
        if plan_mm is not None and (len(plan_mm) < 2 or len(set(plan_mm)) < len(plan_mm)):
            raise UsageError(f"--positions {args.positions}: give the scene plan's distinct positions, the reference "
                             "view's first, e.g. 0,2,10")
        board = find_board(args.board, args.session)
        stage, rig = run_stage(args.session, board, rig_path=args.rig, plan_mm=plan_mm, alpha=args.alpha,
                               workers=args.workers, progress=args_mod.show_progress(args), rotations=args.rotations)
        sig = rig.quality["stage"]["axis_sigma_mrad"]
        print(f"stage axis (camera frame) {', '.join(f'{a:+.6f}' for a in stage.axis_cam)}  (sigma x/y/z {sig[0]:.2f}/{sig[1]:.2f}/{sig[2]:.2f} mrad)")
        print(f"stage scale {stage.scale:.5f} +/- {stage.scale_sigma:.5f} mm per commanded mm; RMS {stage.rms_px:.3f} px over {stage.n_views} views in {stage.n_captures} captures")
        for p, b, s in zip(rig.positions_mm[1:], rig.baselines_mm, rig.baselines_sigma_mm):
            print(f"baseline to {p:g} mm: {b:.4f} +/- {s:.4f} mm")
        for p, dev, sd in zip(stage.positions_mm, stage.rotation_dev_urad, stage.rotation_sigma_urad):
            print(f"rotation at {p:g} mm: pitch {dev[0]:+.0f} yaw {dev[1]:+.0f} roll {dev[2]:+.0f} urad (sigma {sd[0]:.0f}/{sd[1]:.0f}/{sd[2]:.0f})")
        for path, why in stage.dropped:
            print(f"dropped {path}: {why}")
        lo, hi = float(min(stage.positions_mm)), float(max(stage.positions_mm))
        outside = [p for p in rig.positions_mm if not lo - 1e-6 <= p <= hi + 1e-6]
        if outside:  # rotations are interpolated between measured positions and held constant beyond them
            print(f"mbrig: warning: plan position(s) {', '.join(f'{p:g}' for p in outside)} mm lie outside the stage "
                  f"captures ({lo:g}..{hi:g} mm): the camera rotation there was not measured; capture the stage views "
                  f"over the whole plan (`mbrig capture stage --out {args.session} --resume --positions "
                  f"{_span(lo, hi, rig.positions_mm)}`), then rerun `mbrig calibrate stage {args.session}`", file=sys.stderr)
        print(f"rectified size {rig.rect_size[0]}x{rig.rect_size[1]}, mirrored {'yes' if rig.mirrored else 'no'}; wrote {args.rig or SessionFolder(args.session).rig_path}")
        return 0
    raise UsageError("name a step: intrinsics or stage (see `mbrig calibrate --help`)")
