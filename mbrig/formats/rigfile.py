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

Every field is checked on reading (:mod:`mbrig.formats.rigcheck`: shapes, finiteness, positive
sizes, orthonormal rotations, one baseline per view after L, the version); a failure is one line
naming the file and the field. This module is the one reader (:func:`load_rig`, :func:`rig_from_dict`) and the one writer
(:func:`save_rig`) of ``rig.json``. A file without ``"format"`` (what the previous mbrig wrote for
virtual-rig and layered training sets, a hand-written rig dict, a checkpoint's ``rig`` entry) is
version 0: :func:`migrate_rig_dict` turns it into the current fields, once, with its documented
tolerance of other key spellings; the :class:`Rig` it gives has ``version`` 0.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from mbrig.fileio import atomic_write_json, atomic_write_text
from mbrig.formats.errors import RigFileError
from mbrig.formats.rectified import RECTIFIED_DIR
from mbrig.formats.rigcheck import check_rig_fields

__all__ = ["RIG_FILE", "RIG_FORMAT", "RIG_VERSION", "Rig", "load_rig", "rig_from_dict", "migrate_rig_dict", "save_rig", "write_opencv_yaml", "write_ros_camera_info", "read_opencv_yaml"]

RIG_FILE = "rig.json"
"""The rig file's name in a session folder (and in ``mbrig calibrate intrinsics --out``)."""
RIG_FORMAT = "mbrig-rig"
RIG_VERSION = 1


@dataclass(frozen=True)
class Rig:
    """Everything a session's calibration produced (see the module docstring for units).

    ``size``, ``K`` and ``dist`` are None only in a rig read with ``require_camera=False`` (a
    training set's rig.json, rectified by construction). ``focal_px``: the rectified focal length
    (px at ``rect_size``) of a migrated dict that has no ``K_rect`` (a checkpoint's ``rig``);
    ``version``: the version of the file read (0: migrated from a file without ``"format"``).
    """

    size: tuple[int, int] | None = None
    K: list | None = None
    dist: list | None = None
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
    focal_px: float | None = None
    version: int = RIG_VERSION

    @classmethod
    def from_camera(cls, K: Any, dist: Any, size: tuple[int, int], model: str = "standard") -> Rig:
        """A rig of a camera alone: ``K`` (3, 3) px, ``dist`` (OpenCV order), ``size`` (w, h) px; no stage, no
        rectification yet (:func:`mbrig.calibrate.rectify.compute_rectification` adds one)."""
        return cls(size=(int(size[0]), int(size[1])), K=np.asarray(K, dtype=np.float64).reshape(3, 3).tolist(),
                   dist=np.asarray(dist, dtype=np.float64).reshape(-1).tolist(), model=model)

    @property
    def K_array(self) -> np.ndarray:
        return np.asarray(self.K, dtype=np.float64).reshape(3, 3)

    @property
    def dist_array(self) -> np.ndarray:
        return np.asarray(self.dist, dtype=np.float64).reshape(-1)

    @property
    def R_rect_array(self) -> np.ndarray:
        """``R_rect`` (3, 3) float64: camera frame of L to the rectified frame."""
        return np.asarray(self.R_rect, dtype=np.float64).reshape(3, 3)

    @property
    def K_rect_array(self) -> np.ndarray:
        """``K_rect`` (3, 3) float64, px at ``rect_size``, of the written (possibly mirrored) images."""
        return np.asarray(self.K_rect, dtype=np.float64).reshape(3, 3)

    @property
    def K_rect_unmirrored(self) -> np.ndarray:
        """``K_rect`` (3, 3) before the left-right flip (what OpenCV's maps take): the same unless ``mirrored``."""
        K = self.K_rect_array
        if self.mirrored:
            K[0, 2] = self.rect_size[0] - 1 - K[0, 2]
        return K

    @property
    def n_views(self) -> int:
        """The views of the capture plan (L first): one per ``view_rotations``, else per camera centre, else per
        baseline plus L."""
        for views in (self.view_rotations, self.camera_centres_mm):
            if views:
                return len(views)
        return len(self.baselines_mm) + 1 if self.baselines_mm else 0

    def view_rotation(self, i: int) -> np.ndarray:
        """R_i (3, 3) float64: camera i relative to L (X_i = R_i (X_L - C_i)); the identity where the rig has none."""
        if not self.view_rotations:
            return np.eye(3)
        return np.asarray(self.view_rotations[i], dtype=np.float64).reshape(3, 3)

    def view_rotation_rect(self, i: int) -> np.ndarray:
        """The rotation OpenCV's rectification maps take for view i: ``R_rect @ R_i.T`` (3, 3)."""
        return self.R_rect_array @ self.view_rotation(i).T

    @property
    def has_stage(self) -> bool:
        return self.stage_axis is not None and self.baselines_mm is not None

    @property
    def has_rectification(self) -> bool:
        return self.R_rect is not None and self.K_rect is not None and self.rect_size is not None

    def with_(self, **changes: Any) -> Rig:
        return replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """The current format's dict (what :func:`save_rig` writes; always version RIG_VERSION)."""
        d = asdict(self)
        d = {"format": RIG_FORMAT, **d}
        d["version"] = RIG_VERSION
        if self.focal_px is None:
            del d["focal_px"]
        if self.size is not None:
            d["size"] = list(self.size)
        if self.rect_size is not None:
            d["rect_size"] = list(self.rect_size)
        return _jsonable(d)

    def check_size(self, size: tuple[int, int], source: str, rig_path: str = RIG_FILE) -> None:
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
    if path.name == RIG_FILE:
        s = path.parent
        return (f"{path}: no rig file; run `mbrig calibrate intrinsics {s}` (it writes {path}), "
                f"then `mbrig calibrate stage {s}`")
    return f"{path}: no rig file; pass the rig.json that `mbrig calibrate intrinsics` wrote (into the session folder, or into its --out folder)"


def save_rig(rig: Rig, path: str | os.PathLike[str]) -> Path:
    """Write ``rig.json`` atomically."""
    return atomic_write_json(path, rig.to_dict())


def load_rig(path: str | os.PathLike[str], require_camera: bool = True) -> Rig:
    """Read and check a ``rig.json`` (:func:`rig_from_dict`); errors name the file."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise RigFileError(_no_rig_message(path)) from exc
    except (OSError, ValueError) as exc:
        raise RigFileError(f"{path}: not a readable rig.json ({exc}); recalibrate to rewrite it") from exc
    return rig_from_dict(data, path, require_camera=require_camera)


def rig_from_dict(data: Any, path: str | os.PathLike[str] = RIG_FILE, require_camera: bool = True) -> Rig:
    """Check the parsed contents of a rig.json and build its :class:`Rig`; errors name ``path``.

    A dict with ``"format": "mbrig-rig"`` is read strictly (version up to RIG_VERSION, K with
    positive focal lengths, K_rect 3x3 when present). A dict without ``"format"`` is migrated
    first (:func:`migrate_rig_dict`). ``require_camera``: the raw camera (``size``, ``K``,
    ``dist``) must be present (calibration, rectification); training reads rectified-only rigs
    with False.
    """
    if isinstance(data, Mapping) and "format" not in data:
        data = migrate_rig_dict(data)
    if not isinstance(data, Mapping) or data.get("format") != RIG_FORMAT:
        raise RigFileError(f"{path}: not an mbrig rig file (no \"format\": \"{RIG_FORMAT}\")")
    version = data.get("version")
    if isinstance(version, bool) or not isinstance(version, int) or version < 0:
        raise RigFileError(f"{path}: version: {version!r} is not a rig file version (a non-negative integer); recalibrate to rewrite it")
    if version > RIG_VERSION:
        raise RigFileError(f"{path}: rig file version {version!r}; this mbrig reads up to version {RIG_VERSION}: upgrade mbrig")
    known = set(Rig.__dataclass_fields__)  # "format" and unknown keys dropped
    data = {k: v for k, v in data.items() if k in known}
    missing = [k for k in ("size", "K", "dist") if data.get(k) is None]
    if require_camera and missing:
        if version == 0:
            raise RigFileError(f"{path}: not an mbrig rig file (no \"format\": \"{RIG_FORMAT}\", and no {', '.join(missing)})")
        raise RigFileError(f"{path}: malformed rig file (no {', '.join(missing)}); recalibrate to rewrite it")
    check_rig_fields(data, path)
    try:
        rig = Rig(**data)
        K = rig.K_array if rig.K is not None else None
        if rig.dist is not None:
            rig.dist_array
        K_rect = np.asarray(rig.K_rect, dtype=np.float64).reshape(3, 3) if rig.K_rect is not None else None
        size = tuple(int(v) for v in rig.size) if rig.size is not None else None
        rect_size = tuple(int(v) for v in rig.rect_size) if rig.rect_size is not None else None
        if rig.baselines_mm is not None:
            [float(b) for b in rig.baselines_mm]
    except (TypeError, ValueError) as exc:
        raise RigFileError(f"{path}: malformed rig file ({exc}); recalibrate to rewrite it") from exc
    if K is not None and not (K[0, 0] > 0 and K[1, 1] > 0):
        raise RigFileError(f"{path}: K has non-positive focal lengths; recalibrate")
    if K_rect is not None and not (np.isfinite(K_rect).all() and K_rect[0, 0] > 0):
        raise RigFileError(f"{path}: K_rect is not finite with a positive focal length; recalibrate")
    return replace(rig, size=size, rect_size=rect_size)


# ------------------------------------------------------------------ migration (files without "format")

#: Spellings accepted in version-0 dicts, first found wins: the rectified intrinsics, the
#: rectified image size, the per-view rotations.
_K_KEYS = ("K_rect", "K_new", "P_rect")
_SIZE_KEYS = ("rect_size", "size_rect", "size")
_ROTATION_KEYS = ("view_rotations", "R_views", "rotations")
#: The key of a nested dict of rectified intrinsics in a version-0 dict (spelled like the
#: rectified folder, whose constant it borrows so the name is written once).
_NESTED_KEY = RECTIFIED_DIR
#: Names of the two views in a dict of baselines, in (R1, R2) order.
_PAIR_KEYS = (("R1", "R2"), ("small", "wide"), ("1", "2"))


def _number(v: Any) -> float | None:
    """A finite number, or the "value" (also "mm", "mean", "baseline_mm", "value_mm") of a dict; else None."""
    if isinstance(v, Mapping):
        for key in ("value", "mm", "mean", "baseline_mm", "value_mm"):
            if key in v:
                return _number(v[key])
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    f = float(v)
    return f if math.isfinite(f) else None


def _migrate_baselines(v: Any) -> list[float] | None:
    """Per-view baselines (mm, R1, R2, ... from L, > 0) from a version-0 ``baselines_mm``, or None.

    Accepts [b1, b2, ...] (a leading 0 for L is dropped), entries as numbers or
    {"value": mm, "sigma": ...}, {"values": [...]}, or a dict with R1/R2, small/wide or "1"/"2".
    Signs are dropped (a stage moving towards negative positions). None when R1 or R2 is missing,
    zero or not a number.
    """
    if isinstance(v, Mapping):
        pair = next(((v[a], v[b]) for a, b in _PAIR_KEYS if a in v and b in v), None)
        if pair is None:
            inner = v.get("values", v.get("value"))
            return _migrate_baselines(inner) if isinstance(inner, (list, tuple)) else None
        items: list[Any] = list(pair)
    elif isinstance(v, (list, tuple)):
        items = list(v)
    else:
        return None
    nums = [_number(x) for x in items]
    if nums and nums[0] == 0.0:
        nums = nums[1:]  # the reference view L
    if len(nums) < 2 or any(n is None or n == 0.0 for n in nums[:2]):
        return None
    return [abs(n) for n in nums if n is not None]


def _migrate_k(raw: Any) -> list[list[float]] | None:
    """A 3x3 K_rect from 3x3, flat 9, 3x4 (``P_rect`` = [K | t]) or flat 12; None when unusable."""
    try:
        arr = np.asarray(raw, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    if arr.shape in ((9,), (12,)):
        arr = arr.reshape(3, -1)
    if arr.shape not in ((3, 3), (3, 4)):
        return None
    arr = arr[:, :3]
    if not (np.isfinite(arr).all() and arr[0, 0] > 0):
        return None
    return arr.tolist()


def _migrate_size(d: Mapping[str, Any], keys: tuple[str, ...]) -> list[int] | None:
    """[w, h] px from the first of ``keys`` present (it alone decides), or None when unusable."""
    for key in keys:
        s = d.get(key)
        if s is None:
            continue
        if (isinstance(s, (list, tuple)) and len(s) == 2
                and all(isinstance(x, (int, float)) and not isinstance(x, bool) and x > 0 for x in s)):
            return [int(s[0]), int(s[1])]
        return None
    return None


def migrate_rig_dict(data: Mapping[str, Any]) -> dict[str, Any]:
    """A version-0 rig dict (no ``"format"``) as a current-format dict with ``"version": 0``.

    The one place that knows the older and foreign spellings:

    * rectified intrinsics ``K_rect`` (also ``K_new``, ``P_rect`` 3x4; 3x3 or flat), looked for in a
      nested ``"rectified"`` dict when the top level has neither it nor ``focal_px``; unusable
      (not finite, fx <= 0) is dropped; ``focal_px`` (px at the rectified width) kept only
      without a K_rect;
    * rectified size ``rect_size`` [w, h] (also ``size_rect``, else ``size``; the first present decides);
    * ``baselines_mm`` in any of the forms of :func:`_migrate_baselines`; unusable is dropped;
    * per-view rotations ``view_rotations`` (also ``R_views``, ``rotations``);
    * ``size``, ``K``, ``dist``, ``R_rect``, ``mirrored`` and the other current keys as they are.

    Unknown keys (``note``, ``synthetic``, a checkpoint's ``train_size``) are dropped.
    """
    out: dict[str, Any] = {k: v for k, v in data.items() if k in Rig.__dataclass_fields__}
    intr: Mapping[str, Any] = data
    nested = data.get(_NESTED_KEY)
    if (next((data[k] for k in _K_KEYS if data.get(k) is not None), None) is None
            and data.get("focal_px") is None and isinstance(nested, Mapping)):
        intr = nested
    raw_k = next((intr[k] for k in _K_KEYS if intr.get(k) is not None), None)
    out["K_rect"] = _migrate_k(raw_k) if raw_k is not None else None
    fx = _number(intr.get("focal_px")) if out["K_rect"] is None else None
    out["focal_px"] = fx if fx is not None and fx > 0 else None
    out["rect_size"] = _migrate_size(intr, _SIZE_KEYS)
    out["size"] = _migrate_size(data, ("size",))
    out["baselines_mm"] = _migrate_baselines(data.get("baselines_mm"))
    out["view_rotations"] = next((data[k] for k in _ROTATION_KEYS if data.get(k)), None)
    for key in ("K", "dist"):
        try:
            ok = out.get(key) is not None and np.isfinite(np.asarray(out[key], dtype=np.float64)).all()
        except (TypeError, ValueError):
            ok = False
        out[key] = out.get(key) if ok else None
    out["mirrored"] = bool(out.get("mirrored", False))
    out.setdefault("quality", {})
    out["format"], out["version"] = RIG_FORMAT, 0
    return out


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
