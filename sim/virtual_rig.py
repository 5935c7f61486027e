"""Opening the virtual rig: the Zaber simulator on a real pty, driven by the real driver, and
the virtual camera riding it, with a scene randomiser playing the person who re-arranges the
objects. It opens into the same :class:`~mbrig.capture.opened_rig.OpenedRig` as the real rig."""

from __future__ import annotations

import contextlib
import dataclasses
import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mbrig.capture.camera import CameraSettings
from mbrig.capture.errors import CameraError, CaptureError
from mbrig.capture.opened_rig import OpenedRig, closing_camera
from mbrig.capture.zaber import ZaberStage
from mbrig.capture.zaber_config import ZaberConfig
from mbrig.sim.scene.model import CameraModel
from mbrig.sim.scene.presets import make_scene
from mbrig.sim.scene.scene_json import scene_from_dict, scene_to_dict
from mbrig.sim.virtual_camera import VirtualCamera
from mbrig.sim.zaber.simulator import FaultConfig, ZaberSimulator

__all__ = ["SimRigConfig", "open_sim_rig", "rebuild_sim_scene", "scene_seed"]

log = logging.getLogger(__name__)


def scene_seed(seed: int, index: int) -> int:
    """The seed of scene ``index`` in a session seeded ``seed`` (resume renders the same scene)."""
    return (int(seed) * 1_000_003 + int(index) * 7919 + 1) % (2**31 - 1)


@dataclass(frozen=True)
class SimRigConfig:
    """The virtual rig: preset and seed of the scenes, render size, simulator speed-up and faults,
    and how the driver opens its stage (``stage``)."""

    preset: str = "small-objects"
    seed: int = 0
    width: int = 640
    height: int = 480
    time_scale: float = 1.0
    faults: str = ""
    buffer_size: int = 2
    board: Any = None  # BoardSpec for the charuco preset (calibration captures)
    realism: Any = None  # a sim Realism (None: the preset's webcam-like default)
    #: how the real driver opens the simulated stage: soft limits, the one-sided approach, a profile used
    #: whatever the device ID says (None: from the ID)
    stage: ZaberConfig = field(default_factory=ZaberConfig)


@contextlib.contextmanager
def open_sim_rig(cfg: SimRigConfig, settings: CameraSettings | None = None, *, home: bool = True,
                 calib_preset: str = "charuco", strict: bool = False) -> Iterator[OpenedRig]:
    """Start the simulator on a pty, open it with the real driver, home it, and put the
    virtual camera on it (``strict``: a setting it does not take is an error). Everything is
    closed on exit."""

    try:
        faults = FaultConfig.parse(cfg.faults)
    except ValueError as exc:
        raise CaptureError(f"faults: {exc}", field="faults") from None
    base = _sim_scene(make_scene, cfg.preset, cfg.seed, cfg)
    with contextlib.ExitStack() as stack:
        sim = stack.enter_context(ZaberSimulator(time_scale=cfg.time_scale, faults=faults))
        port = sim.start_pty()
        stage = stack.enter_context(ZaberStage(port, cfg.stage, time_scale=cfg.time_scale))
        if home:
            stage.home()
        camera = VirtualCamera(base, stage=sim, buffer_size=cfg.buffer_size, seed=cfg.seed, time_scale=cfg.time_scale)
        stack.enter_context(closing_camera(camera))
        settings = settings or CameraSettings(width=cfg.width, height=cfg.height, fourcc="MJPG")
        raw = dict(camera.configure(dataclasses.replace(settings, buffer_size=cfg.buffer_size)))
        record = {"kind": "virtual", "warnings": raw.pop("warnings", []), "notes": [], "readback": raw}
        if strict and record["warnings"]:
            raise CameraError(f"virtual camera: {record['warnings'][0]} (strict mode; drop --strict to record it as a warning)")
        camera.flush(camera.buffer_size + 2)  # frames exposed before the configuration
        seen = camera.scene  # the model at the configured frame size: the truth calibration should find

        def before_scene(i: int) -> dict[str, Any]:
            s = scene_seed(cfg.seed, i)
            # objects arranged in the delivered (e.g. 4:3-cropped) view, as a user arranges them
            arranged = _sim_scene(make_scene, cfg.preset, s, cfg, place_for=seen.camera)
            camera.set_scene(base.with_objects(arranged.objects))
            return {"sim": {"preset": cfg.preset, "scene_seed": s, "placed_for": "frame"}}

        def before_calib(i: int) -> dict[str, Any]:
            s = scene_seed(cfg.seed + 7, i)
            # the board placed in the delivered (e.g. 4:3-cropped) view, as a user holds it, not in
            # the native 16:9 one, where half its corners would fall outside the frame
            board_scene = _sim_scene(make_scene, calib_preset, s, cfg, place_for=seen.camera)
            camera.set_scene(dataclasses.replace(board_scene, camera=base.camera, mount=base.mount))
            sim_meta: dict[str, Any] = {"preset": calib_preset, "scene_seed": s, "placed_for": "frame"}
            if calib_preset == "charuco" and cfg.board is not None:
                sim_meta["board"] = cfg.board.to_dict()  # rebuild_sim_scene draws the same board
            return {"sim": sim_meta}

        info = {
            "kind": "sim",
            "preset": cfg.preset,
            "seed": cfg.seed,
            "port": port,
            "time_scale": cfg.time_scale,
            "faults": cfg.faults,
            "true_camera": dataclasses.asdict(seen.camera),
            "true_mount": dataclasses.asdict(seen.mount),
            "true_stage_axis_in_camera": [float(v) for v in seen.stage_axis_in_camera()],
            "true_microstep_mm": sim.profile.microstep_mm,
            "scene0": scene_to_dict(base),
        }
        yield OpenedRig(
            stage=stage,
            camera=camera,
            info=info,
            camera_record=record,
            before_scene=before_scene,
            before_calib=before_calib,
            depth_source=_depth_source(camera),
            camera_meta=lambda: _sim_camera_meta(camera),
            simulator=sim,
        )


def _sim_scene(make_scene: Callable[..., Any], preset: str, seed: int, cfg: SimRigConfig,
               place_for: Any = None) -> Any:
    # The scene keeps the preset's native lens; the virtual camera delivers the configured
    # frame size as a webcam does (scaled by height, centre-cropped), so pixels stay square.
    # ``place_for``: the camera model of the delivered frame, to place the objects for what the
    # user sees (the caller renders with the native lens).
    kwargs: dict[str, Any] = {"seed": seed}
    if place_for is not None:
        kwargs["camera"] = place_for
    if preset == "charuco" and cfg.board is not None:
        kwargs["board"] = cfg.board
    if cfg.realism is not None:
        kwargs["realism"] = cfg.realism
    try:
        return make_scene(preset, **kwargs)
    except (KeyError, ValueError) as exc:
        raise CaptureError(f"preset {preset}: {exc}", field="preset") from None


def _depth_source(camera: Any) -> Callable[[], np.ndarray | None]:
    """The exact depth (float32 m) of the frame the virtual camera delivered last."""

    def depth() -> np.ndarray | None:
        result = getattr(camera, "last_render", None)
        return None if result is None else result.depth

    return depth


def _sim_camera_meta(camera: Any) -> dict[str, Any]:
    """Per view: the exposure as read back, and what the virtual sensor says of the frame."""
    exp = getattr(camera, "last_exposure", {}) or {}
    return {"exposure": camera.read_settings().get("exposure"), "frame_seq": exp.get("seq"),
            "exposed_while_moving": bool(exp.get("moving", False))}


def rebuild_sim_scene(session_info: dict[str, Any], scene_meta: dict[str, Any]) -> Any:
    """The exact scene a virtual-rig capture saw, from session.json and the capture's meta.json
    (render it at a view's ``readback_mm`` to get what a perfect loop would have grabbed)."""

    rig = session_info.get("rig", {})
    if rig.get("kind") != "sim" or "scene0" not in rig:
        raise CaptureError("not a virtual-rig session: its scenes cannot be rebuilt")
    sim = scene_meta.get("sim")
    if not sim:
        raise CaptureError("the capture's meta.json has no 'sim' entry (preset, scene_seed)")
    base = scene_from_dict(rig["scene0"])
    true_camera = CameraModel(**rig["true_camera"])
    # "placed_for": "frame": arranged for the delivered frame (sessions before it: the native lens)
    overrides: dict[str, Any] = {"camera": true_camera} if sim.get("placed_for") == "frame" else {}
    if sim["preset"] == "charuco" and sim.get("board"):
        overrides["board"] = sim["board"]  # a session's own board (--board); else the preset's default
    arranged = make_scene(sim["preset"], seed=int(sim["scene_seed"]), **overrides)
    if sim["preset"] == rig.get("preset"):
        scene = base.with_objects(arranged.objects)
    else:
        scene = dataclasses.replace(arranged, mount=base.mount, realism=base.realism)
    return dataclasses.replace(scene, camera=true_camera)

