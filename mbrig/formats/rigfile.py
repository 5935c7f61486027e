"""``rig.json``: the calibrated rig, versioned; plus OpenCV FileStorage and ROS camera_info YAML.

``rig.json`` (format ``mbrig-rig``, version 1) holds, in JSON lists:

* ``size`` [w, h] px, ``K`` 3x3, ``dist`` (OpenCV order), ``model``;
* after ``mbrig calibrate stage``: ``stage_axis`` (unit vector, camera frame of L),
  ``stage_scale`` (measured mm per commanded mm) and ``stage_scale_sigma``,
  ``positions_mm`` (the capture plan, L first), ``camera_centres_mm`` (one [x, y, z] per view,
  camera frame of L), ``baselines_mm`` and ``baselines_sigma_mm`` (R1, R2, ... from L),
  ``view_rotations`` (3x3 per view, camera i relative to L: X_i = R_i (X_L - C_i));
* the rectification: ``R_rect`` (3x3, camera frame of L to the rectified frame), ``K_rect``
  (3x3, of the images written; with ``mirrored`` the images are flipped left-right and
  ``K_rect`` is that of the flipped images), ``rect_size`` [w, h], ``mirrored``;
* ``quality``: the figures of the intrinsics and stage calibrations.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from mbrig.formats.errors import RigFileError
from mbrig.fileio import atomic_write_json, atomic_write_text

__all__ = ["RIG_FORMAT", "RIG_VERSION", "Rig", "load_rig", "rig_from_dict", "save_rig", "write_opencv_yaml", "write_ros_camera_info", "read_opencv_yaml"]

RIG_FORMAT = "mbrig-rig"
RIG_VERSION = 1


@dataclass(frozen=True)
class Rig:
    """Everything a session's calibration produced (see the module docstring for units)."""

    size: tuple[int, int]
    K: list
    dist: list
    model: str = "standard"
    stage_axis: list | None = None
    stage_scale: float | None = None
    stage_scale_sigma: float | None = None
    positions_mm: list | None = None
    camera_centres_mm: list | None = None
    baselines_mm: list | None = None
    baselines_sigma_mm: list | None = None
    view_rotations: list | None = None
    rotation_dev_urad: list | None = None
    R_rect: list | None = None
    K_rect: list | None = None
    rect_size: tuple[int, int] | None = None
    mirrored: bool = False
    alpha: float | None = None
    quality: dict = field(default_factory=dict)
    version: int = RIG_VERSION

    @property
    def K_array(self) -> np.ndarray:
        return np.asarray(self.K, dtype=np.float64).reshape(3, 3)

    @property
    def dist_array(self) -> np.ndarray:
        return np.asarray(self.dist, dtype=np.float64).reshape(-1)

    @property
    def has_stage(self) -> bool:
        return self.stage_axis is not None and self.baselines_mm is not None

    @property
    def has_rectification(self) -> bool:
        return self.R_rect is not None and self.K_rect is not None and self.rect_size is not None

    def with_(self, **changes: Any) -> "Rig":
        return replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d = {"format": RIG_FORMAT, **d}
        d["size"] = list(self.size)
        if self.rect_size is not None:
            d["rect_size"] = list(self.rect_size)
        return _jsonable(d)

    def check_size(self, size: tuple[int, int], source: str, rig_path: str = "rig.json") -> None:
        """Raise when an image of ``size`` (w, h) does not match the calibrated resolution."""
        if tuple(size) != tuple(self.size):
            raise RigFileError(
                f"{source} is {size[0]}x{size[1]} but {rig_path} was calibrated at {self.size[0]}x{self.size[1]}; "
                "calibrate at this resolution or capture at the calibrated one"
            )


def _jsonable(o: Any) -> Any:
    if isinstance(o, dict):
        return {k: _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return _jsonable(o.tolist())
    if isinstance(o, np.generic):
        return o.item()
    return o


def _no_rig_message(path: Path) -> str:
    """What to run when a rig file is missing, naming the real folder."""
    if path.name == "rig.json":
        s = path.parent
        return (f"{path}: no rig file; run `mbrig calibrate intrinsics {s}` (it writes {path}), "
                f"then `mbrig calibrate stage {s}`")
    return f"{path}: no rig file; pass the rig.json that `mbrig calibrate intrinsics` wrote (into the session folder, or into its --out folder)"


def save_rig(rig: Rig, path: str | os.PathLike[str]) -> Path:
    """Write ``rig.json`` atomically."""
    return atomic_write_json(path, rig.to_dict())


def load_rig(path: str | os.PathLike[str]) -> Rig:
    """Read and check a ``rig.json``; errors name the file."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise RigFileError(_no_rig_message(path)) from exc
    except (OSError, ValueError) as exc:
        raise RigFileError(f"{path}: not a readable rig.json ({exc}); recalibrate to rewrite it") from exc
    return rig_from_dict(data, path)


def rig_from_dict(data: Any, path: str | os.PathLike[str] = "rig.json") -> Rig:
    """Check the parsed contents of a rig.json and build its :class:`Rig`; errors name ``path``."""
    if not isinstance(data, dict) or data.get("format") != RIG_FORMAT:
        raise RigFileError(f"{path}: not an mbrig rig file (no \"format\": \"{RIG_FORMAT}\")")
    version = data.get("version")
    if not isinstance(version, int) or version > RIG_VERSION:
        raise RigFileError(f"{path}: rig file version {version!r}; this mbrig reads up to version {RIG_VERSION}: upgrade mbrig")
    known = set(Rig.__dataclass_fields__)  # "format" and unknown keys dropped
    data = {k: v for k, v in data.items() if k in known}
    try:
        rig = Rig(**data)
        K = rig.K_array
        rig.dist_array
    except (TypeError, ValueError) as exc:
        raise RigFileError(f"{path}: malformed rig file ({exc}); recalibrate to rewrite it") from exc
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise RigFileError(f"{path}: K has non-positive focal lengths; recalibrate")
    size = tuple(int(v) for v in rig.size)
    rect_size = tuple(int(v) for v in rig.rect_size) if rig.rect_size is not None else None
    return replace(rig, size=size, rect_size=rect_size)


def _mat_yaml(name: str, m: np.ndarray) -> str:
    m = np.atleast_2d(np.asarray(m, dtype=np.float64))
    data = ", ".join(repr(float(v)) for v in m.ravel())
    return f"{name}: !!opencv-matrix\n   rows: {m.shape[0]}\n   cols: {m.shape[1]}\n   dt: d\n   data: [ {data} ]\n"


def write_opencv_yaml(rig: Rig, path: str | os.PathLike[str]) -> Path:
    """An OpenCV FileStorage YAML (``cv2.FileStorage(path, READ)`` reads it)."""
    text = "%YAML:1.0\n---\n"
    text += f"image_width: {rig.size[0]}\nimage_height: {rig.size[1]}\n"
    text += _mat_yaml("camera_matrix", rig.K_array)
    text += _mat_yaml("distortion_coefficients", rig.dist_array.reshape(1, -1))
    if rig.has_rectification:
        text += _mat_yaml("rectification_matrix", np.asarray(rig.R_rect))
        text += _mat_yaml("new_camera_matrix", np.asarray(rig.K_rect))
        text += f"rectified_width: {rig.rect_size[0]}\nrectified_height: {rig.rect_size[1]}\n"
        text += f"mirrored: {1 if rig.mirrored else 0}\n"
    if rig.has_stage:
        text += _mat_yaml("stage_axis", np.asarray(rig.stage_axis).reshape(3, 1))
        text += _mat_yaml("baselines_mm", np.asarray(rig.baselines_mm).reshape(1, -1))
    return atomic_write_text(path, text)


def read_opencv_yaml(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """(K, dist, (w, h)) from an OpenCV FileStorage YAML."""
    import cv2

    fs = cv2.FileStorage(os.fspath(path), cv2.FILE_STORAGE_READ)
    try:
        if not fs.isOpened():
            raise RigFileError(f"{path}: OpenCV cannot open it as FileStorage")
        K = fs.getNode("camera_matrix").mat()
        dist = fs.getNode("distortion_coefficients").mat()
        w = int(fs.getNode("image_width").real())
        h = int(fs.getNode("image_height").real())
    finally:
        fs.release()
    if K is None or dist is None:
        raise RigFileError(f"{path}: no camera_matrix / distortion_coefficients")
    return K, dist.reshape(-1), (w, h)


def _ros_mat(name: str, rows: int, cols: int, values) -> str:
    data = ", ".join(repr(float(v)) for v in np.asarray(values, dtype=np.float64).ravel())
    return f"{name}:\n  rows: {rows}\n  cols: {cols}\n  data: [{data}]\n"


def write_ros_camera_info(rig: Rig, path: str | os.PathLike[str], camera_name: str = "mbrig_camera") -> Path:
    """A ROS ``camera_info`` YAML (camera_calibration_parsers format).

    ``rectification_matrix`` and ``projection_matrix`` are those of the L view when the rig
    is rectified, else identity and [K | 0].
    """
    dist = rig.dist_array
    model = "rational_polynomial" if len(dist) >= 8 and rig.model == "rational" else "plumb_bob"
    if model == "plumb_bob":
        dist = np.concatenate([dist, np.zeros(5)])[:5]
    else:
        dist = np.concatenate([dist, np.zeros(8)])[:8]
    R = np.asarray(rig.R_rect) if rig.has_rectification and not rig.mirrored else np.eye(3)
    Kp = np.asarray(rig.K_rect) if rig.has_rectification and not rig.mirrored else rig.K_array
    P = np.hstack([Kp, np.zeros((3, 1))])
    text = f"image_width: {rig.size[0]}\nimage_height: {rig.size[1]}\ncamera_name: {camera_name}\n"
    text += _ros_mat("camera_matrix", 3, 3, rig.K_array)
    text += f"distortion_model: {model}\n"
    text += _ros_mat("distortion_coefficients", 1, len(dist), dist)
    text += _ros_mat("rectification_matrix", 3, 3, R)
    text += _ros_mat("projection_matrix", 3, 4, P)
    return atomic_write_text(path, text)
