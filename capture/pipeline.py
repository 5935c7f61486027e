"""The capture workflow as a few calls (what ``mbrig capture`` and ``mbrig demo`` run).

Each call takes an opened rig (:class:`~mbrig.capture.opened_rig.OpenedRig`: the caller opens the
real rig with :func:`~mbrig.capture.opened_rig.open_real_rig` or the virtual one with
``mbrig.sim.virtual_rig.open_sim_rig``), a session folder (locked by the caller) and a plan, records
the capture in session.json and captures what is left of the session's total. A
:class:`~mbrig.capture.engine.CaptureRun` says whether the run resumes the session, the command
line to record, and what an interruption's message ends with:

* :func:`capture_scenes` - scenes at every position of the plan (or, without a total, the
  caller's interactive loop over an open engine);
* :func:`capture_intrinsics` - frames of a ChArUco board moved between frames;
* :func:`capture_stage` - a fixed board at every position of the plan, for one or more poses.

What the caller prints (progress, prompts) comes in as callbacks; the outcome says what was
there before and what was captured.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from mbrig.capture.calib_capture import IntrinsicsCapture, KeepRule, capture_stage_calibration, open_calib_session
from mbrig.capture.engine import CaptureEngine, CaptureRun, SceneResult
from mbrig.capture.errors import CaptureError
from mbrig.capture.opened_rig import OpenedRig
from mbrig.capture.plan import CapturePlan
from mbrig.capture.session_run import check_reachable, open_scene_session, run_scenes
from mbrig.formats.board import BoardSpec
from mbrig.formats.session import SessionFolder

__all__ = [
    "ScenesOutcome",
    "IntrinsicsOutcome",
    "StageOutcome",
    "capture_scenes",
    "capture_intrinsics",
    "capture_stage",
    "INTRINSICS_POSITIONS_MM",
]

log = logging.getLogger(__name__)

#: The one stage position of an intrinsics capture (the board moves, the stage does not).
INTRINSICS_POSITIONS_MM: tuple[float, ...] = (0.0,)

#: ``interactive(engine, first)``: the caller's own loop over scenes (the lab mode).
Interactive = Callable[[CaptureEngine, int], "list[SceneResult]"]


@dataclass
class ScenesOutcome:
    """``first``: scenes the session held before; ``results``: this run's; ``seconds``: capture time."""

    first: int
    results: list[SceneResult] = field(default_factory=list)
    seconds: float = 0.0


@dataclass
class IntrinsicsOutcome:
    """``have``/``total``: frames held before and the session's total; ``kept``: this run's
    frames, of ``tried`` looked at; ``coverage``: the board's coverage of the frame (None: nothing
    left to capture)."""

    have: int
    total: int
    kept: list[Any] = field(default_factory=list)
    tried: int = 0
    coverage: Any = None

    @property
    def nothing_left(self) -> bool:
        return self.total - self.have <= 0


@dataclass
class StageOutcome:
    """``have``/``total``: poses held before and the session's total; ``results``: this run's."""

    have: int
    total: int
    results: list[SceneResult] = field(default_factory=list)

    @property
    def nothing_left(self) -> bool:
        return self.total - self.have <= 0


def _engine(rig: OpenedRig, folder: SessionFolder, plan: CapturePlan, run: CaptureRun, *,
            depth: bool = False) -> CaptureEngine:
    return CaptureEngine(rig.stage, rig.camera, folder, plan, depth_source=rig.depth_source if depth else None,
                         camera_meta=rig.camera_meta, frame_size=rig.frame_size, run=run)


def capture_scenes(rig: OpenedRig, folder: SessionFolder, plan: CapturePlan, *, total: int | None,
                   run: CaptureRun = CaptureRun(), on_start: Callable[[int, int], None] | None = None,
                   after_scene: Callable[[SceneResult], None] | None = None,
                   interactive: Interactive | None = None) -> ScenesOutcome:
    """Open (or, with ``run.resume``, continue) the scene session and capture until it holds
    ``total`` scenes, pausing ``plan.pause_s`` between them; ``on_start(first, left)`` is called
    once before the first scene. ``total`` None: ``interactive(engine, first)`` captures."""
    first = open_scene_session(folder, plan, rig=rig.info, camera=rig.camera_record, stage=rig.stage_record,
                               resume=run.resume, command=run.command,
                               limits=rig.stage.limits if rig.stage is not None else None)
    t0 = time.perf_counter()
    with _engine(rig, folder, plan, run, depth=True) as engine:
        if total is None:
            if interactive is None:
                raise CaptureError("count: give the scenes the session should hold (or an interactive loop)", field="count")
            results = interactive(engine, first)
        else:
            left = max(0, total - first)  # the session's total: a resumed run captures what is left
            if on_start is not None:
                on_start(first, left)
            results = run_scenes(engine, first, left, before_scene=rig.before_scene, after_scene=after_scene,
                                 pause_s=plan.pause_s)
    return ScenesOutcome(first=first, results=results, seconds=time.perf_counter() - t0)


def capture_intrinsics(rig: OpenedRig, folder: SessionFolder, board: BoardSpec, plan: CapturePlan, *, total: int,
                       min_corners: int = 12, run: CaptureRun = CaptureRun(),
                       on_frame: Callable[[str, IntrinsicsCapture], None] | None = None) -> IntrinsicsOutcome:
    """Open (or continue) the intrinsics session and keep frames with ``min_corners`` corners
    until it holds ``total``; ``plan`` gives the flush and averaging. On the virtual rig the
    randomiser shows the board a new pose per frame (a resumed run: poses not seen before)."""
    open_calib_session(folder, kind="intrinsics", devices=rig.devices, board=board, resume=run.resume,
                       command=run.command, positions_mm=INTRINSICS_POSITIONS_MM)
    have = len(folder.completed("intrinsics"))
    outcome = IntrinsicsOutcome(have=have, total=total)
    if outcome.nothing_left:
        return outcome
    pose_base = 1000 * folder.next_id("intrinsics")  # a resumed run shows the board new poses

    def before(i: int) -> None:
        if rig.before_calib is not None:
            rig.before_calib(pose_base + i)

    cap = IntrinsicsCapture(rig.camera, folder, board, KeepRule(count=total - have, min_corners=min_corners),
                            plan=plan, run=run, before_frame=before, on_frame=on_frame)
    outcome.kept = cap.run()
    outcome.tried, outcome.coverage = cap.tried, cap.coverage
    return outcome


def capture_stage(rig: OpenedRig, folder: SessionFolder, board: BoardSpec, plan: CapturePlan, *, total: int,
                  run: CaptureRun = CaptureRun(), between_poses: Callable[[int], None] | None = None,
                  after_pose: Callable[[SceneResult], None] | None = None) -> StageOutcome:
    """Open (or continue) the stage-calibration session and capture board poses, each at every
    position of ``plan``, until it holds ``total``. The virtual rig places the board itself
    (``rig.before_calib``); on the real rig ``between_poses(i)`` waits for the user to move it."""
    check_reachable(plan.positions_mm, rig.stage.limits if rig.stage is not None else None)  # before anything is written
    open_calib_session(folder, kind="stage", devices=rig.devices, board=board, resume=run.resume,
                       command=run.command, positions_mm=plan.positions_mm)
    outcome = StageOutcome(have=len(folder.completed("stage")), total=total)
    if outcome.nothing_left:
        return outcome
    with _engine(rig, folder, plan, run) as engine:
        outcome.results = capture_stage_calibration(
            engine, plan.positions_mm, poses=total - outcome.have, before_pose=rig.before_calib,
            between_poses=between_poses, after_pose=after_pose)
    return outcome
