"""``mbrig rectify``: rectified L / R1 / R2 triplets for training, and the rectification check."""

from __future__ import annotations

import argparse
import json
import logging

from mbrig.calibrate.errors import CalibrationError
from mbrig.calibrate.pipeline import find_board, run_check, run_rectify
from mbrig.formats.errors import BoardSpecError
from mbrig.formats.session import SessionFolder
from mbrig.tools import args as args_mod

DESCRIPTION = (
    "Remaps every completed scene with the rig's common rectification (x-axis along the stage "
    "axis, one K_rect, per-view rotation compensation, mirrored when the stage moves the camera "
    "left) and writes SESSION/rectified/NNNN/L.png, R1.png, R2.png (+ depth.png, uint16 mm, where "
    "ground truth exists), in parallel and resumably. --check measures the vertical disparity "
    "dy (RMS and max, px) of board corners in the stage captures and of matched features in the "
    "rectified scenes, and draws an epipolar check picture."
)
EPILOG = """\
examples:
  mbrig rectify SESSION
  mbrig rectify SESSION --calib other/rig.json --workers 4
  mbrig rectify SESSION --check --board board.toml
"""

log = logging.getLogger(__name__)


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("session", metavar="SESSION")
    parser.add_argument("--calib", help="rig.json (default SESSION/rig.json)")
    args_mod.add_workers(parser)
    parser.add_argument("--force", action="store_true", help="redo every scene even if its outputs exist (every input is "
                        "checked first: a refusal changes nothing)")
    args_mod.add_progress(parser)
    parser.add_argument("--check", action="store_true", help="measure dy after rectification instead of rectifying")
    args_mod.add_board(parser, help="board spec for --check on the stage captures (default SESSION/board.toml, else the "
                                    "board the session's captures recorded)")
    parser.add_argument("--picture", help="where --check draws the epipolar picture (default SESSION/rectified/epipolar_check.png)")


def run(args: argparse.Namespace) -> int:
    args_mod.check_workers(args)
    if args.check:
        try:
            board = find_board(args.board, args.session)
        except BoardSpecError:  # a spec that is there but unreadable or wrong (--board or SESSION/board.toml)
            raise
        except CalibrationError:  # no spec at all: only the rectified scenes are checked
            board = None
        report = run_check(args.session, rig_path=args.calib, board=board, picture=args.picture)
        cv = report.get("calibration_views")
        if cv:
            print(f"board corners (stage captures): dy RMS {cv['dy_rms_px']:.3f} px, max {cv['dy_max_px']:.3f} px over {cv['n']} corners")
        elif not SessionFolder(args.session).stage_dir(0).parent.is_dir():
            print("board corners (stage captures): not checked: the set has no stage captures (calib/stage/)")
        elif board is None:
            print("board corners (stage captures): not checked: no board spec (pass --board board.toml)")
        sv = report.get("scene_views", {}).get("scenes", {})
        if "scene_views" not in report:
            print(f"scene features: not checked: no rectified scenes (run `mbrig rectify {args.session}` first)")
        for name, s in sv.items():
            print(
                f"scene {name} features: dy RMS {s['dy_rms_px']:.3f} px (inliers {s['dy_rms_inliers_px']:.3f} px, "
                f"{s['n_inliers']} of {s['n']}), mean |dy| {s['dy_avg_abs_px']:.3f} px, max {s['dy_max_px']:.3f} px"
            )
        if "picture" in report:
            print(f"epipolar check picture: {report['picture']}")
        print(f"wrote {report['written']}")
        return 0
    summary = run_rectify(args.session, rig_path=args.calib, workers=args.workers, progress=args_mod.show_progress(args),
                          force=args.force)
    print(f"rectified {summary['done']} scene(s), {summary['skipped']} already done, into {summary['out']}")
    log.debug(json.dumps(summary))
    return 0
