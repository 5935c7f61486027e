"""The calibration workflow as a few calls (what the CLI and the demo run).

* :func:`run_intrinsics` - detect, calibrate, write ``rig.json``, ``camera.yaml`` (OpenCV
  FileStorage), ``camera_info.yaml`` (ROS), ``report.json`` and ``report.png``;
* :func:`run_stage` - fit the stage axis and baselines, compute the rectification, update
  ``rig.json`` (and the YAML files);
* :func:`run_rectify` - rectify the session's scenes;
* :func:`run_check` - dy of board corners (stage captures) and of features (rectified scenes),
  and an epipolar check picture.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from mbrig.calibrate.errors import CalibrationError
from mbrig.calibrate.intrinsics import IntrinsicsResult, calibrate_intrinsics
from mbrig.calibrate.rectify import compute_rectification, require_rectification
from mbrig.calibrate.rectify_session import (
    check_scene_features,
    check_stage_captures,
    epipolar_picture,
    rectify_session,
)
from mbrig.calibrate.report import write_report
from mbrig.calibrate.stage_axis import StageResult, calibrate_stage
from mbrig.fileio import atomic_write_image, atomic_write_json, refuse_links_out
from mbrig.formats.board import BoardSpec, load_board_spec
from mbrig.formats.errors import BoardSpecError
from mbrig.formats.rectified import VIEW_NAMES, RectifiedSet
from mbrig.formats.rigfile import RIG_FILE, Rig, load_rig, save_rig, write_opencv_yaml, write_ros_camera_info
from mbrig.formats.session import POSITIONS_KEY, SessionFolder

__all__ = ["find_board", "session_board", "session_folder", "session_is_virtual", "rig_from_intrinsics", "rig_with_stage", "run_intrinsics", "run_stage", "run_rectify", "run_check", "plan_positions"]

log = logging.getLogger(__name__)


def find_board(board: str | os.PathLike[str] | None, session: str | os.PathLike[str] | None = None) -> BoardSpec:
    """The board spec given, else SESSION/board.toml or board.json, else the board the session's
    captures recorded in session.json (``board``); an error says what to pass."""
    if board is not None:
        return load_board_spec(board)
    if session is not None:
        session_folder(session)  # a file given for the session: say so
        for name in ("board.toml", "board.json"):
            p = Path(session) / name
            if p.is_file():
                return load_board_spec(p)
        recorded = session_board(session)
        if recorded is not None:
            return recorded
    where = ""
    if session is not None:
        recorded = " and its session.json records no board" if SessionFolder(session).exists() else ""
        where = f"{session} holds no board.toml or board.json{recorded}; "
    raise CalibrationError(f"no board spec: {where}pass --board FILE (write one with `mbrig board spec --out board.toml`)")


def session_board(session: str | os.PathLike[str]) -> BoardSpec | None:
    """The board a session's calibration captures recorded (session.json ``board``), or None; a
    recorded board that breaks the spec's rules is a BoardSpecError naming session.json."""
    folder = SessionFolder(session)
    if not folder.path.is_dir() or not folder.exists():
        return None
    entry = folder.session_info.get("board")
    if not isinstance(entry, dict):
        return None
    try:
        return BoardSpec(**entry)
    except (BoardSpecError, TypeError) as exc:
        raise BoardSpecError(f"{folder.session_json}: board: {exc}; pass --board FILE") from None


def session_folder(session: str | os.PathLike[str]) -> SessionFolder:
    """The session folder at ``session``; a file there is a CalibrationError (one line)."""
    folder = SessionFolder(session)
    if folder.path.exists() and not folder.path.is_dir():
        raise CalibrationError(f"{folder.path}: a file, not a session folder; give the folder the capture wrote")
    return folder


def session_is_virtual(session: str | os.PathLike[str] | None) -> bool:
    """Whether a session folder was captured on the virtual rig (session.json ``rig.kind`` sim)."""
    if session is None:
        return False
    folder = SessionFolder(session)
    if not folder.path.is_dir() or not folder.exists():
        return False
    rig = folder.session_info.get("rig")
    return isinstance(rig, dict) and rig.get("kind") == "sim"


def rig_from_intrinsics(result: IntrinsicsResult, figures: dict | None = None) -> Rig:
    """A rig.json holding the intrinsics (and their quality figures)."""
    intrinsics = {k: v for k, v in (figures or {}).items() if k != "per_view_rms_px"}
    intrinsics.update(rms_px=result.rms_px, n_views=result.n_views)
    return result.camera.with_(quality={"intrinsics": intrinsics})


def run_intrinsics(
    images: Sequence[str | os.PathLike[str]],
    board: BoardSpec,
    out_dir: str | os.PathLike[str],
    model: str = "standard",
    workers: int | None = None,
    progress: bool = False,
    report_png: bool = True,
    virtual: bool = False,
) -> tuple[IntrinsicsResult, Rig, list]:
    """Calibrate and write rig.json, camera.yaml, camera_info.yaml, report.json/.png into ``out_dir``.

    An existing rig.json's stage calibration is dropped (it depended on the old intrinsics).
    ``virtual``: the views come from the virtual rig, so the advice names what its user can
    change (the count of views, the seed) instead of where to hold the board.
    """

    out_dir = Path(out_dir)
    refuse_links_out(out_dir, [out_dir / n for n in (RIG_FILE, "camera.yaml", "camera_info.yaml", "report.json",
                                                    "report.png")])
    result = calibrate_intrinsics(images, board, model=model, workers=workers, progress=progress)
    figures, verdicts = write_report(result, out_dir, png=report_png, virtual=virtual)
    rig = rig_from_intrinsics(result, figures)
    save_rig(rig, out_dir / RIG_FILE)
    write_opencv_yaml(rig, out_dir / "camera.yaml")
    write_ros_camera_info(rig, out_dir / "camera_info.yaml")
    return result, rig, verdicts


def plan_positions(session: str | os.PathLike[str], default: Sequence[float] | None = None) -> list[float]:
    """The scene plan's positions_mm from session.json (L first), else ``default``."""
    folder = SessionFolder(session)
    if folder.exists():
        pos = folder.plan_positions(folder.session_info)
        if pos:
            return list(pos)
    if default is not None:
        return [float(v) for v in default]
    raise CalibrationError(f"{session}: {folder.session_json.name} has no {POSITIONS_KEY}; pass --positions 0,2,10")


def rig_with_stage(rig: Rig, stage: StageResult, plan_mm: Sequence[float], alpha: float = 0.0) -> Rig:
    """The rig with the stage fit and the rectification of the plan's views."""
    plan = [float(p) for p in plan_mm]
    if len(plan) < 2:
        raise CalibrationError(f"the capture plan {plan} has fewer than two positions")
    centres = stage.camera_centres_mm(plan)
    rots = stage.view_rotations(plan)
    rect = compute_rectification(rig, centres, rots, alpha=alpha)
    base, sig = stage.baselines_mm(plan)
    quality = dict(rig.quality)
    quality["stage"] = {
        "rms_px": stage.rms_px,
        "n_views": stage.n_views,
        "n_captures": stage.n_captures,
        "axis_sigma_mrad": (np.sqrt(np.maximum(np.diag(stage.v_cov), 0)) / np.linalg.norm(stage.v_m_per_mm) * 1e3).tolist(),
        "rotations": {
            "positions_mm": stage.positions_mm.tolist(),
            "dev_urad": stage.rotation_dev_urad.tolist(),
            "sigma_urad": stage.rotation_sigma_urad.tolist(),
        },
        "dropped": [list(d) for d in stage.dropped],
    }
    return rig.with_(
        stage_axis=stage.axis_cam.tolist(),
        stage_scale=stage.scale,
        stage_scale_sigma=stage.scale_sigma,
        positions_mm=plan,
        camera_centres_mm=centres.tolist(),
        baselines_mm=[float(b) for b in base[1:]],
        baselines_sigma_mm=[float(s) for s in sig[1:]],
        view_rotations=[R.tolist() for R in rots],
        rotation_dev_urad=stage.rotation_dev_urad.tolist(),
        R_rect=rect.R_rect,
        K_rect=rect.K_rect,
        rect_size=rect.rect_size,
        mirrored=rect.mirrored,
        alpha=rect.alpha,
        quality=quality,
    )


def run_stage(
    session: str | os.PathLike[str],
    board: BoardSpec,
    rig_path: str | os.PathLike[str] | None = None,
    plan_mm: Sequence[float] | None = None,
    alpha: float = 0.0,
    workers: int | None = None,
    progress: bool = False,
    rotations: str = "after",
) -> tuple[StageResult, Rig]:
    """Fit the stage from SESSION/calib/stage and update the rig file (default SESSION/rig.json)."""
    session = Path(session)
    rig_path = Path(rig_path) if rig_path else session_folder(session).rig_path
    refuse_links_out(rig_path.parent, [rig_path.with_name(n) for n in (rig_path.name, "camera.yaml", "camera_info.yaml")])
    rig = load_rig(rig_path)
    plan = list(plan_mm) if plan_mm else plan_positions(session)
    stage = calibrate_stage(session, rig.K_array, rig.dist_array, board, size=tuple(rig.size), workers=workers, progress=progress, rotations=rotations)
    rig = rig_with_stage(rig, stage, plan, alpha)
    save_rig(rig, rig_path)
    write_opencv_yaml(rig, rig_path.with_name("camera.yaml"))
    write_ros_camera_info(rig, rig_path.with_name("camera_info.yaml"))
    return stage, rig


def run_rectify(session: str | os.PathLike[str], rig_path: str | os.PathLike[str] | None = None, workers: int | None = None, progress: bool = False, force: bool = False) -> dict:
    """Rectify every completed scene of SESSION with the rig (default SESSION/rig.json)."""

    folder = session_folder(session)
    folder.require_ok("rectify it")  # a journal that `session check` calls NOT OK is not used
    rig_path = Path(rig_path) if rig_path else folder.rig_path
    rig = load_rig(rig_path)
    require_rectification(rig, rig_path=rig_path, session=session)
    if rig.positions_mm:  # a rig calibrated for another plan would rectify with the wrong baselines and rotations
        plan = plan_positions(session, default=rig.positions_mm)
        if len(plan) != len(rig.positions_mm) or not np.allclose(plan, rig.positions_mm, atol=1e-6):
            def fmt(v: Sequence[float]) -> str:
                return ",".join(f"{float(x):g}" for x in v)

            raise CalibrationError(
                f"{rig_path} is calibrated for the positions {fmt(rig.positions_mm)} mm but {session}'s scenes were "
                f"captured at {fmt(plan)} mm; run `mbrig calibrate stage {session} --positions {fmt(plan)}` first")
    return rectify_session(session, rig, rig_path=rig_path, workers=workers, progress=progress, force=force)


def run_check(
    session: str | os.PathLike[str],
    rig_path: str | os.PathLike[str] | None = None,
    board: BoardSpec | None = None,
    picture: str | os.PathLike[str] | None = None,
    max_scenes: int = 5,
) -> dict:
    """dy after rectification; writes the report to SESSION/rectified/check.json and a picture.

    The rectified scenes are checked on their own (a set imported or made without raw views, or
    without a calibrated rig.json, is checked too); the calibration views need the rig's stage
    calibration and ``board``."""
    session = Path(session)
    rig_path = Path(rig_path) if rig_path else session_folder(session).rig_path
    report: dict = {"rig": str(rig_path) if rig_path.is_file() else None}
    if board is not None and (session / "calib" / "stage").is_dir():
        rig = load_rig(rig_path)
        require_rectification(rig, rig_path=rig_path, session=session)
        report["calibration_views"] = check_stage_captures(session, rig, board)
    rectified = RectifiedSet(session)
    rect_root = rectified.path
    refuse_links_out(session, [rect_root, rect_root / "check.json", session / "rectify_check.json",
                               *([] if picture else [rect_root / "epipolar_check.png"])], "session")
    scenes = [sc for sc in rectified.scenes() if sc.views[VIEW_NAMES[0]].is_file()]
    if scenes:
        per = {}
        first = None
        for d in scenes[:max_scenes]:
            ims = [cv2.imread(os.fspath(d.views[n]), cv2.IMREAD_COLOR) for n in VIEW_NAMES]
            if any(im is None for im in ims):
                continue
            first = first or ims
            per[d.name] = check_scene_features(ims)
        report["scene_views"] = {"scenes": per}
        if first is not None and picture is not False:
            pic_path = Path(picture) if picture else rect_root / "epipolar_check.png"
            atomic_write_image(pic_path, epipolar_picture(first))
            report["picture"] = str(pic_path)
    if "calibration_views" not in report and "scene_views" not in report:
        if rig_path.is_file():  # a rig not yet calibrated for the stage: say what to run first
            require_rectification(load_rig(rig_path, require_camera=False), rig_path=rig_path, session=session)
        raise CalibrationError(f"{session}: nothing to check: no stage captures (with --board) and no rectified scenes")
    out = rect_root / "check.json" if rect_root.is_dir() else session / "rectify_check.json"
    atomic_write_json(out, report)
    report["written"] = str(out)
    return report
