"""Opening the real rig for capture (Zaber stage + OpenCV webcam): :class:`OpenedRig` holds the
devices and what session.json records about them. The virtual rig opens into the same
:class:`OpenedRig` (:func:`mbrig.sim.virtual_rig.open_sim_rig`).

The capture session only sees the ``Stage`` and ``Camera`` interfaces; this module is where a
command line turns into devices, and where the facts about the rig that go into
session.json are collected.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mbrig.capture.camera import Camera, CameraSettings
from mbrig.capture.errors import StageNotHomed
from mbrig.capture.opencv_camera import LIFECAM_EXPOSURES, OpenCVCamera
from mbrig.capture.stage import Stage
from mbrig.capture.zaber import ZaberStage
from mbrig.capture.zaber_config import ZaberConfig

__all__ = ["OpenedRig", "RealRigConfig", "closing_camera", "open_real_rig", "stage_record"]

log = logging.getLogger(__name__)


@dataclass
class OpenedRig:
    """Devices plus what session.json records about them.

    ``before_scene(i)`` re-arranges scene ``i`` on the virtual rig (returns facts for its
    meta.json); ``depth_source()`` gives the exact depth of the last grab; both are None on the
    real rig. ``camera_record`` is the camera's read-back after configure:
    ``{"readback": {...}, "warnings": [...], "notes": [...], ...}``.
    """

    stage: Stage | None  # None: a camera-only capture (intrinsics on the real rig without --port)
    camera: Camera
    info: dict[str, Any]
    camera_record: dict[str, Any]
    before_scene: Callable[[int], dict[str, Any]] | None = None
    before_calib: Callable[[int], dict[str, Any]] | None = None
    depth_source: Callable[[], np.ndarray | None] | None = None
    camera_meta: Callable[[], dict[str, Any]] | None = None
    simulator: Any = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def stage_record(self) -> dict[str, Any] | None:
        return None if self.stage is None else stage_record(self.stage)

    @property
    def devices(self) -> dict[str, Any]:
        """What session.json records of the rig, the camera and the stage."""
        return {"rig": self.info, "camera": self.camera_record, "stage": self.stage_record}

    @property
    def frame_size(self) -> tuple[int, int] | None:
        """(width, height) the camera reads back, or None if it does not say."""
        rb = self.camera_record.get("readback", {})
        w, h = int(rb.get("width") or 0), int(rb.get("height") or 0)
        return (w, h) if w > 0 and h > 0 else None


def stage_record(stage: Stage) -> dict[str, Any]:
    """The stage identity and limits as session.json records them."""
    ident = dataclasses.asdict(stage.identity) if dataclasses.is_dataclass(stage.identity) else dict(vars(stage.identity))
    lim = stage.limits
    return {"identity": ident, "limits_mm": [lim.min_mm, lim.max_mm]}


@contextlib.contextmanager
def closing_camera(camera: Camera) -> Iterator[Camera]:
    """Open ``camera`` for the ``with`` block and close it after."""
    camera.open()
    try:
        yield camera
    finally:
        camera.close()


@dataclass(frozen=True)
class RealRigConfig:
    """The real rig: the Zaber stage on ``port`` (None: no stage, a camera-only capture) opened
    with ``stage``, and the webcam ``camera_source`` (index, /dev/videoN, video file or image
    pattern) on the OpenCV ``backend``; ``loop``: a file or sequence starts again at its end;
    ``exposure_steps``: the exposures the camera honours (None: a LifeCam's; ``()``: any)."""

    port: str | None = None
    camera_source: int | str = 0
    backend: str = "auto"
    loop: bool = False
    exposure_steps: tuple[float, ...] | None = None
    stage: ZaberConfig = field(default_factory=ZaberConfig)


@contextlib.contextmanager
def open_real_rig(cfg: RealRigConfig, settings: CameraSettings, *, strict: bool = False, home: bool = False,
                  require_homed: bool = False) -> Iterator[OpenedRig]:
    """Open the stage and the webcam of ``cfg`` and apply ``settings`` (``strict``: a setting
    that does not read back as asked is an error). ``home``: home the stage first; else with
    ``require_homed`` a stage without a reference position (flag WR) is a :class:`StageNotHomed`
    at once, before the camera opens and before any capture is set up (a capture that moves the
    stage would otherwise fail at its first move). The stage's profile (``cfg.stage.profile``) is
    used whatever the device ID says (None: picked from the device ID, an unknown device refused);
    its one-sided approach is recorded in each capture's meta.json."""

    port = cfg.port
    with contextlib.ExitStack() as stack:
        stage = stack.enter_context(ZaberStage(port, cfg.stage)) if port else None
        if stage is not None:
            if home:
                stage.home()
            elif require_homed and not stage.check_homed():
                raise StageNotHomed(
                    f"the stage on {port} is not homed (flag WR: no reference position); nothing was captured: "
                    f"home it with `mbrig stage home --port {port}`, or add --home to this command")
        steps = LIFECAM_EXPOSURES if cfg.exposure_steps is None else cfg.exposure_steps
        camera = OpenCVCamera(cfg.camera_source, cfg.backend, strict=strict, loop=cfg.loop, exposure_steps=steps)
        stack.enter_context(closing_camera(camera))
        record = camera.configure(settings)
        camera.flush(camera.buffer_size + 2)  # frames exposed before the configuration
        info = {"kind": "real", "port": port, "camera_source": str(cfg.camera_source), "backend": cfg.backend,
                "camera_backend": record.get("backend", "")}
        yield OpenedRig(stage=stage, camera=camera, info=info, camera_record=record,
                        camera_meta=lambda: {"exposure": camera.read_settings().get("exposure")})
