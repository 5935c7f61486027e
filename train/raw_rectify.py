"""Rectification of raw camera images for prediction, as the training views were rectified.

:class:`RawImageRectifier` takes a rig (read by :mod:`mbrig.formats.rigfile`, the one reader):
for a current-format rig.json the calibration package's own maps of view L (mirroring included);
for a migrated rig dict (no ``"format"``) it builds them with OpenCV. Its ``geometry`` (focal
length, baselines) converts disparity to depth.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from mbrig.calibrate.errors import CalibrationError
from mbrig.calibrate.rectify import require_rectification, view_maps
from mbrig.formats.errors import RigFileError
from mbrig.formats.rigfile import RIG_FILE, Rig, load_rig, rig_from_dict
from mbrig.formats.session import SessionFolder
from mbrig.train.errors import DatasetError
from mbrig.train.geometry import RigGeometry, rig_info_from_rig

__all__ = ["RawImageRectifier"]


class RawImageRectifier:
    """Undistorts and rectifies the reference view (L, stage position 0) with a rig.

    ``rig``: a :class:`~mbrig.formats.rigfile.Rig` or the dict of a rig.json. For a
    current-format rig (``version`` >= 1) the calibration's own maps of view 0
    (``mbrig.calibrate.rectify.view_maps``); for a migrated one (version 0), builds them with
    ``cv2.initUndistortRectifyMap(K, dist, R_rect @ R_0^T, K_rect, rect_size)`` and mirrors when
    the rig says ``mirrored``. Calling it maps an (H, W, C) image at the calibrated ``size`` to
    the rectified (h, w, C) one.
    """

    def __init__(self, rig: Rig | Mapping[str, Any], source: str = RIG_FILE) -> None:
        self.source = source
        if not isinstance(rig, Rig):
            try:
                rig = rig_from_dict(dict(rig), source, require_camera=False)
            except RigFileError as exc:
                raise DatasetError(str(exc)) from None
        self.rig: Rig = rig
        self.geometry: RigGeometry | None = rig_info_from_rig(rig, None, source).geometry(source)
        maps = self._calibrate_maps(rig) if rig.version >= 1 else None
        if maps is None:
            maps = self._own_maps(rig)
        self.map1, self.map2, self.mirrored = maps
        self.size: tuple[int, int] = (self.map1.shape[1], self.map1.shape[0])  # rectified (w, h)

    @classmethod
    def from_file(cls, path: str | os.PathLike[str]) -> RawImageRectifier:
        """Read ``path`` (a rig.json) with :func:`mbrig.formats.rigfile.load_rig`."""
        try:
            rig = load_rig(path, require_camera=False)
        except RigFileError as exc:
            raise DatasetError(str(exc)) from None
        return cls(rig, str(path))

    def _calibrate_maps(self, rig: Rig) -> tuple[np.ndarray, np.ndarray, bool]:
        """The calibration package's own maps of view 0 (mirroring included)."""

        if rig.K is None or rig.size is None or rig.dist is None:
            raise DatasetError(f"{self.source}: needs K, dist and size to rectify the input; re-run `mbrig calibrate`")
        src = Path(self.source)
        session = src.parent if src.name == RIG_FILE and SessionFolder(src.parent).exists() else None
        try:
            require_rectification(rig, rig_path=src if src.is_file() else None, session=session)
        except CalibrationError as exc:
            raise DatasetError(str(exc)) from None
        m1, m2 = view_maps(rig, 0, fixed_point=True)
        return m1, m2, False  # view_maps mirrors already

    def _own_maps(self, rig: Rig) -> tuple[np.ndarray, np.ndarray, bool]:
        size = rig.rect_size or rig.size
        if rig.K is None or rig.K_rect is None or size is None:
            raise DatasetError(f"{self.source}: needs K, K_rect and rect_size to rectify the input; re-run `mbrig calibrate` (for images that are rectified already, omit --calib)")
        K = np.asarray(rig.K, dtype=np.float64).reshape(3, 3)
        K_rect = np.asarray(rig.K_rect, dtype=np.float64).reshape(3, 3)
        dist = np.zeros(5) if rig.dist is None else np.asarray(rig.dist, dtype=np.float64).ravel()
        R_rect = np.eye(3) if rig.R_rect is None else np.asarray(rig.R_rect, dtype=np.float64).reshape(3, 3)
        R0 = np.asarray(rig.view_rotations[0], dtype=np.float64).reshape(3, 3) if rig.view_rotations else None
        R = R_rect @ R0.T if R0 is not None else R_rect
        w, h = int(size[0]), int(size[1])
        m1, m2 = cv2.initUndistortRectifyMap(K, dist, R, K_rect, (w, h), cv2.CV_32FC1)
        return m1, m2, bool(rig.mirrored)

    def __call__(self, image: np.ndarray) -> np.ndarray:
        """The rectified (h, w[, C]) image of ``image`` (H, W[, C]) at the calibrated size."""
        expect = self.rig.size
        if expect is not None and tuple(int(v) for v in expect[:2]) != (image.shape[1], image.shape[0]):
            raise DatasetError(
                f"{self.source} was calibrated for {expect[0]}x{expect[1]} images, this one is "
                f"{image.shape[1]}x{image.shape[0]}; capture at the calibrated resolution or recalibrate"
            )
        out = cv2.remap(image, self.map1, self.map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        if self.mirrored:
            out = np.ascontiguousarray(out[:, ::-1])
        return out
