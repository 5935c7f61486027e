"""Sessions of scene capture: opening (or resuming) a session folder for a plan, and running a
fixed number of scenes through a :class:`~mbrig.capture.engine.CaptureEngine`."""

from __future__ import annotations

import logging
import platform
from collections.abc import Callable, Sequence
from typing import Any

import cv2
import numpy as np

from mbrig import __version__
from mbrig.capture.engine import CaptureEngine, CaptureInterrupted, SceneResult
from mbrig.capture.errors import CaptureError
from mbrig.capture.plan import CapturePlan, format_positions
from mbrig.capture.stage import StageLimits
from mbrig.formats.session import SessionFolder

__all__ = ["open_scene_session", "run_scenes", "software_versions", "check_same_camera", "check_reachable"]

log = logging.getLogger(__name__)


def software_versions() -> dict[str, str]:
    """Versions recorded in session.json."""

    return {"mbrig": __version__, "python": platform.python_version(), "opencv": cv2.__version__, "numpy": np.__version__}


def check_same_camera(folder: SessionFolder, info: dict[str, Any], camera: dict[str, Any]) -> None:
    """Refuse to add captures of another frame size to a session (calibration and scenes must
    share one camera mode)."""
    old = (info.get("camera") or {}).get("readback") or {}
    new = camera.get("readback") or {}
    a = (old.get("width"), old.get("height"))
    b = (new.get("width"), new.get("height"))
    if None not in a and None not in b and a != b:
        raise CaptureError(
            f"{folder.path} was captured at {a[0]}x{a[1]}, the camera now gives {b[0]}x{b[1]}: "
            f"use --width {a[0]} --height {a[1]} (calibration and scenes must share one camera mode) or a new --out"
        )


def check_reachable(positions_mm: Sequence[float], limits: StageLimits | None) -> None:
    """Refuse a plan with a position outside the stage's travel (device limits intersected with
    the soft limits) before anything is written or moved (a refused start leaves nothing)."""
    if limits is None:
        return
    bad = [float(p) for p in positions_mm if not limits.min_mm - 1e-9 <= float(p) <= limits.max_mm + 1e-9]
    if bad:
        raise CaptureError(
            f"positions_mm {format_positions(bad)} mm: outside the stage's travel {limits.min_mm:g}..{limits.max_mm:g} mm "
            "(device and soft limits); nothing was moved or written: choose positions inside it",
            field="positions_mm",
        )


def open_scene_session(
    folder: SessionFolder,
    plan: CapturePlan,
    *,
    rig: dict[str, Any],
    camera: dict[str, Any],
    stage: dict[str, Any],
    resume: bool,
    command: str = "",
    limits: StageLimits | None = None,
) -> int:
    """Create or continue a session for scene capture and return the first scene id to capture.

    Without ``resume`` a folder that already holds scenes is refused; with it the plan's
    positions must match session.json, unfinished captures are moved aside and capture goes on
    after the last journaled scene. A folder holding only calibration captures gets the plan.
    ``limits``: the stage's travel; a plan outside it is refused before anything is written.
    """
    check_reachable(plan.positions_mm, limits)
    existing = folder.session_info if folder.exists() else None  # read once: recover() leaves it as it is
    done = folder.completed_scenes() if existing is not None else []
    if resume:
        if existing is None:
            raise CaptureError(f"{folder.path}: nothing to resume (no {folder.session_json.name}); drop --resume to start a session there")
        planned = folder.plan_positions(existing)
        if planned is not None and planned != tuple(plan.positions_mm):
            raise CaptureError(
                f"positions_mm {','.join(f'{p:g}' for p in plan.positions_mm)} differ from the session's "
                f"{','.join(f'{p:g}' for p in planned)}: resume with the same plan or use a new --out",
                field="positions_mm",
            )
        old_rig = existing.get("rig") or {}
        for key in ("kind", "preset", "seed"):
            if key in old_rig and old_rig.get(key) != rig.get(key):
                raise CaptureError(
                    f"{folder.path} was captured with rig {key} {old_rig.get(key)!r}, this run has {rig.get(key)!r}: "
                    "resume with the same --rig, --preset and --seed, or use a new --out"
                )
    elif done:
        raise CaptureError(
            f"{folder.path} already holds {len(done)} scenes: add --resume to continue it, or choose a new --out"
        )
    if existing is not None:
        check_same_camera(folder, existing, camera)
    moved = folder.recover() if existing is not None else []
    if moved:
        log.warning("%d unfinished capture(s) moved aside into %s", len(moved), folder.aside_dir)
    first = folder.next_id("scene")
    folder.record_capture(existing, kind="scene", devices={"rig": rig, "camera": camera, "stage": stage},
                          software=software_versions(), command=command, moved_aside=moved,
                          run={"first_scene": first}, **folder.positions_entry(plan.positions_mm),
                          plan=plan.to_json())
    return first


def run_scenes(
    engine: CaptureEngine,
    first: int,
    count: int,
    *,
    before_scene: Callable[[int], dict[str, Any] | None] | None = None,
    after_scene: Callable[[SceneResult], None] | None = None,
    pause_s: float = 0.0,
) -> list[SceneResult]:
    """Capture ``count`` scenes from id ``first``, pausing ``pause_s`` between them.

    ``before_scene(id)`` re-arranges the scene (the randomiser on the virtual rig, nothing on
    the real one) and may return facts for its meta.json.
    """
    results: list[SceneResult] = []
    try:
        for scene in range(first, first + count):
            if results and pause_s > 0:
                engine.cancel.wait(pause_s)
            engine._check_cancel()
            extra = before_scene(scene) if before_scene is not None else None
            result = engine.capture_scene(scene, extra or {})
            results.append(result)
            if after_scene is not None:
                after_scene(result)
    except KeyboardInterrupt:  # between scenes: nothing unfinished on disk
        engine.stop_stage()
        raise CaptureInterrupted(
            f"interrupted between scenes: {len(results)} completed in this run; to continue, {engine.resume_hint}"
        ) from None
    return results

