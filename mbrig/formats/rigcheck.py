"""The checks of a rig.json's fields, one rule per field (used by :func:`mbrig.formats.rigfile.rig_from_dict`).

Every field present is checked: shapes (``K``, ``K_rect``, ``R_rect`` and each
``view_rotations`` entry 3x3, ``dist`` 4, 5, 8, 12 or 14 coefficients, ``size`` and
``rect_size`` two positive integers, ``stage_axis`` a unit 3-vector, each camera centre a
3-vector), numbers that are numbers (not strings such as ``"738"``), finiteness of every number,
positive focal lengths, sizes and baselines, rotations orthonormal with determinant +1 (within
1e-6), and one baseline per view after L; then the fields against each other, before anything
allocates for them: focal lengths 0.05..50 times the image width and a principal point near the
image (``K`` for ``size``, ``K_rect`` for ``rect_size``), and ``rect_size`` at most 4 times ``size``. A failure is
one line naming the file and the field (:class:`~mbrig.formats.errors.RigFileError`).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from typing import Any

import numpy as np

from mbrig.formats.errors import RigFileError

__all__ = ["check_rig_fields", "DIST_LENGTHS", "ROTATION_TOL", "FOCAL_RANGE", "PRINCIPAL_MARGIN", "MAX_RECT_SCALE",
           "MAX_SIDE_PX", "MAX_FOCAL_PX"]

#: the distortion vector lengths OpenCV accepts
DIST_LENGTHS: tuple[int, ...] = (4, 5, 8, 12, 14)
#: how far R R^T may be from the identity, and det R from 1
ROTATION_TOL = 1e-6
#: a focal length (px) in this range times the image width is plausible (a fisheye's 0.15 to a
#: long telephoto's 20, with room on both sides)
FOCAL_RANGE: tuple[float, float] = (0.05, 50.0)
#: the principal point may lie this far (a fraction of the side) outside the image
PRINCIPAL_MARGIN = 0.5
#: the rectified size may be at most this many times the image size, per side
MAX_RECT_SCALE = 4
#: no image side beyond this (px)
MAX_SIDE_PX = 65536
#: no focal length beyond this (px) when the image size is not known
MAX_FOCAL_PX = 1e6


class _Bad(ValueError):
    """One field's problem (the caller adds the file's name)."""


def _only_numbers(v: Any) -> Any:
    """The first entry of ``v`` (nested lists) that is not a number (a string, a bool, null), or
    None when every entry is one."""
    if isinstance(v, (list, tuple)):
        for x in v:
            bad = _only_numbers(x)
            if bad is not None:
                return bad
        return None
    if isinstance(v, np.ndarray):
        return None if v.dtype.kind in "iuf" else v
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        return v if v is not None else "null"
    return None


def _array(v: Any, shape: tuple[int, ...] | None, name: str) -> np.ndarray:
    if isinstance(v, (str, bytes, bool)) or v is None:
        raise _Bad(f"{name}: expected numbers, got {type(v).__name__}")
    bad = _only_numbers(v)
    if bad is not None:  # numpy would read "738" as 738.0
        raise _Bad(f"{name}: expected numbers, got {bad!r} ({type(bad).__name__})")
    try:
        arr = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise _Bad(f"{name}: expected numbers of shape {_shape_text(shape)}") from None
    if shape is not None and arr.shape != shape:
        raise _Bad(f"{name}: shape {_shape_text(arr.shape)}, expected {_shape_text(shape)}")
    if not np.isfinite(arr).all():
        raise _Bad(f"{name}: not finite (NaN or infinity)")
    return arr


def _shape_text(shape: tuple[int, ...] | None) -> str:
    return "any" if shape is None else "x".join(str(n) for n in shape) or "scalar"


def _size(v: Any, name: str) -> None:
    if (not isinstance(v, (list, tuple)) or len(v) != 2
            or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in v)):
        raise _Bad(f"{name}: expected [width, height] in pixels, got {v!r}")
    if any(not math.isfinite(x) or x != int(x) or x <= 0 for x in v):
        raise _Bad(f"{name}: width and height must be positive integers, got {v!r}")


def _intrinsics(v: Any, name: str) -> None:
    K = _array(v, (3, 3), name)
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise _Bad(f"{name}: focal lengths must be positive, got fx {K[0, 0]:g}, fy {K[1, 1]:g}")
    if not np.allclose(K[2], [0.0, 0.0, 1.0]):
        raise _Bad(f"{name}: last row must be [0, 0, 1], got {K[2].tolist()}")


def _rotation(v: Any, name: str) -> None:
    R = _array(v, (3, 3), name)
    if np.abs(R @ R.T - np.eye(3)).max() > ROTATION_TOL or abs(np.linalg.det(R) - 1.0) > ROTATION_TOL:
        raise _Bad(f"{name}: not a rotation (orthonormal with determinant +1)")


def _list(v: Any, name: str) -> list[Any]:
    if not isinstance(v, (list, tuple)):
        raise _Bad(f"{name}: expected a list, got {type(v).__name__}")
    return list(v)


def _positive_number(v: Any, name: str, allow_zero: bool = False) -> None:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        raise _Bad(f"{name}: expected a finite {'non-negative' if allow_zero else 'positive'} number, got {v!r}")


def _check_stage(d: Mapping[str, Any]) -> None:
    if d.get("stage_axis") is not None:
        axis = _array(d["stage_axis"], None, "stage_axis").reshape(-1)
        if axis.shape != (3,) or abs(float(np.linalg.norm(axis)) - 1.0) > 1e-3:
            raise _Bad("stage_axis: expected a unit vector [x, y, z]")
    for key in ("stage_scale",):
        if d.get(key) is not None:
            _positive_number(d[key], key)
    if d.get("stage_scale_sigma") is not None:
        _positive_number(d["stage_scale_sigma"], "stage_scale_sigma", allow_zero=True)
    if d.get("positions_mm") is not None:
        _array(_list(d["positions_mm"], "positions_mm"), None, "positions_mm")
    for n, c in enumerate(_list(d["camera_centres_mm"], "camera_centres_mm") if d.get("camera_centres_mm") is not None else []):
        _array(c, (3,), f"camera_centres_mm[{n}]")
    for n, R in enumerate(_list(d["view_rotations"], "view_rotations") if d.get("view_rotations") is not None else []):
        _rotation(R, f"view_rotations[{n}]")
    baselines = d.get("baselines_mm")
    if baselines is not None:
        for n, b in enumerate(_list(baselines, "baselines_mm")):
            _positive_number(b, f"baselines_mm[{n}]")
        if d.get("baselines_sigma_mm") is not None:
            sig = _list(d["baselines_sigma_mm"], "baselines_sigma_mm")
            for n, s in enumerate(sig):
                _positive_number(s, f"baselines_sigma_mm[{n}]", allow_zero=True)
            if len(sig) != len(baselines):
                raise _Bad(f"baselines_sigma_mm: {len(sig)} values for {len(baselines)} baselines")
        for key in ("view_rotations", "camera_centres_mm", "positions_mm"):
            views = d.get(key)
            if views is not None and len(views) != len(baselines) + 1:
                raise _Bad(f"baselines_mm: {len(baselines)} baselines but {len(views)} {key} "
                           f"(one baseline per view after L)")


def _plausible_camera(K: Any, size: Any, name: str, size_name: str) -> None:
    """Focal lengths and principal point plausible for the image size (see :data:`FOCAL_RANGE`)."""
    K = np.asarray(K, dtype=np.float64)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if size is None:
        if max(fx, fy) > MAX_FOCAL_PX:
            raise _Bad(f"{name}: fx {fx:g}, fy {fy:g} px: not a plausible focal length (at most {MAX_FOCAL_PX:g} px)")
        return
    w, h = float(size[0]), float(size[1])
    lo, hi = FOCAL_RANGE[0] * w, FOCAL_RANGE[1] * w
    for label, f in (("fx", fx), ("fy", fy)):
        if not lo <= f <= hi:
            raise _Bad(f"{name}: {label} {f:g} px is not plausible for the {size_name} {int(w)}x{int(h)} "
                       f"(expected {lo:g}..{hi:g} px)")
    m = PRINCIPAL_MARGIN
    if not (-m * w <= cx <= (1 + m) * w and -m * h <= cy <= (1 + m) * h):
        raise _Bad(f"{name}: principal point ({cx:g}, {cy:g}) px lies far outside the {size_name} {int(w)}x{int(h)}")


def _check_plausible(d: Mapping[str, Any]) -> None:
    """The fields against each other: K for ``size``, K_rect for ``rect_size`` (else ``size``),
    ``rect_size`` at most :data:`MAX_RECT_SCALE` times ``size`` and at most :data:`MAX_SIDE_PX`."""
    for key in ("size", "rect_size"):
        if d.get(key) is not None and max(d[key]) > MAX_SIDE_PX:
            raise _Bad(f"{key}: {d[key][0]}x{d[key][1]} px; at most {MAX_SIDE_PX} px a side")
    size, rect_size = d.get("size"), d.get("rect_size")
    if size is not None and rect_size is not None and any(r > MAX_RECT_SCALE * s for r, s in zip(rect_size, size)):
        raise _Bad(f"rect_size: {rect_size[0]}x{rect_size[1]} px for {size[0]}x{size[1]} px images; at most "
                   f"{MAX_RECT_SCALE} times the image size")
    if d.get("K") is not None:
        _plausible_camera(d["K"], size, "K", "image size")
    if d.get("K_rect") is not None:
        _plausible_camera(d["K_rect"], rect_size if rect_size is not None else size, "K_rect",
                          "rectified size" if rect_size is not None else "image size")
    if d.get("focal_px") is not None and d["focal_px"] > MAX_FOCAL_PX:
        raise _Bad(f"focal_px: {d['focal_px']:g} px is not a plausible focal length (at most {MAX_FOCAL_PX:g} px)")


def check_rig_fields(d: Mapping[str, Any], path: str | os.PathLike[str]) -> None:
    """Raise :class:`RigFileError` (one line: the file, the field, what is wrong) for the first
    field of ``d`` (a rig dict in the current format) that breaks its rule."""
    try:
        for key in ("size", "rect_size"):
            if d.get(key) is not None:
                _size(d[key], key)
        for key in ("K", "K_rect"):
            if d.get(key) is not None:
                _intrinsics(d[key], key)
        if d.get("dist") is not None:
            dist = _array(d["dist"], None, "dist").reshape(-1)
            if dist.size not in DIST_LENGTHS:
                raise _Bad(f"dist: {dist.size} coefficients, expected {', '.join(map(str, DIST_LENGTHS))} (OpenCV order)")
        if d.get("R_rect") is not None:
            _rotation(d["R_rect"], "R_rect")
        if "mirrored" in d and not isinstance(d["mirrored"], bool):
            raise _Bad(f"mirrored: expected true or false, got {d['mirrored']!r}")
        if d.get("alpha") is not None:
            _positive_number(d["alpha"], "alpha", allow_zero=True)
        if d.get("focal_px") is not None:
            _positive_number(d["focal_px"], "focal_px")
        if d.get("quality") is not None and not isinstance(d["quality"], Mapping):
            raise _Bad("quality: expected an object")
        _check_stage(d)
        _check_plausible(d)
    except _Bad as exc:
        raise RigFileError(f"{path}: {exc}; recalibrate to rewrite it") from None
