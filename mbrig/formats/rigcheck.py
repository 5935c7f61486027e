"""The checks of a rig.json's fields, one rule per field (used by :func:`mbrig.formats.rigfile.rig_from_dict`).

Every field present is checked: shapes (``K``, ``K_rect``, ``R_rect`` and each
``view_rotations`` entry 3x3, ``dist`` 4, 5, 8, 12 or 14 coefficients, ``size`` and
``rect_size`` two positive integers, ``stage_axis`` a unit 3-vector, each camera centre a
3-vector), finiteness of every number, positive focal lengths, sizes and baselines, rotations
orthonormal with determinant +1 (within 1e-6), and one baseline per view after L. A failure is
one line naming the file and the field (:class:`~mbrig.formats.errors.RigFileError`).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from typing import Any

import numpy as np

from mbrig.formats.errors import RigFileError

__all__ = ["check_rig_fields", "DIST_LENGTHS", "ROTATION_TOL"]

#: the distortion vector lengths OpenCV accepts
DIST_LENGTHS: tuple[int, ...] = (4, 5, 8, 12, 14)
#: how far R R^T may be from the identity, and det R from 1
ROTATION_TOL = 1e-6


class _Bad(ValueError):
    """One field's problem (the caller adds the file's name)."""


def _array(v: Any, shape: tuple[int, ...] | None, name: str) -> np.ndarray:
    if isinstance(v, (str, bytes, bool)) or v is None:
        raise _Bad(f"{name}: expected numbers, got {type(v).__name__}")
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
    except _Bad as exc:
        raise RigFileError(f"{path}: {exc}; recalibrate to rewrite it") from None
