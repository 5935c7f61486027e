"""Rectification of raw camera images for prediction, as the training views were rectified.

:class:`Rectifier` reads a rig.json: for an mbrig rig.json the calibration package's own maps of
view L (mirroring included); for another rig dict it builds them with OpenCV. Its ``geometry``
(focal length, baselines) converts disparity to depth.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from mbrig.train.errors import DatasetError
from mbrig.train.geometry import geometry_from_rig_dict

__all__ = ["Rectifier"]

log = logging.getLogger(__name__)


class Rectifier:
    """Undistorts and rectifies the reference view (L, stage position 0) with a rig.json.

    For an mbrig rig.json (``"format": "mbrig-rig"``) the calibration's own maps of view 0
    (``mbrig.calibrate.rectify.view_maps``); for another rig dict, builds them with
    ``cv2.initUndistortRectifyMap(K, dist, R_rect @ R_0^T, K_rect, rect_size)`` and mirrors when
    rig.json says ``mirrored``.
    """

    def __init__(self, rig: Mapping[str, Any], source: str = "rig.json") -> None:
        self.source = source
        self.rig = dict(rig)
        self.geometry = geometry_from_rig_dict(rig, source=source)
        maps = self._calibrate_maps(rig)
        if maps is None:
            maps = self._own_maps(rig)
        self.map1, self.map2, self.mirrored = maps
        self.size: tuple[int, int] = (self.map1.shape[1], self.map1.shape[0])  # rectified (w, h)

    @classmethod
    def from_file(cls, path: str | Path) -> Rectifier:
        path = Path(path)
        try:
            rig = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise DatasetError(f"{path}: no such rig file; pass the rig.json written by `mbrig calibrate`") from None
        except (OSError, json.JSONDecodeError) as exc:
            raise DatasetError(f"{path}: cannot read the rig file ({exc})") from None
        if not isinstance(rig, dict):
            raise DatasetError(f"{path}: not a rig.json object")
        return cls(rig, str(path))

    def _calibrate_maps(self, rig: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray, bool] | None:
        """The calibration package's own maps of view 0 (mirroring included) for an mbrig rig.json."""
        if rig.get("format") != "mbrig-rig":
            return None
        from mbrig.calibrate.errors import CalibrationError
        from mbrig.calibrate.rectify import rectification_from_rig, view_maps
        from mbrig.formats.rigfile import rig_from_dict

        try:
            r = rig_from_dict(dict(rig), self.source)
        except CalibrationError as exc:
            raise DatasetError(str(exc)) from None
        src = Path(self.source)
        session = src.parent if src.name == "rig.json" and src.parent.joinpath("session.json").is_file() else None
        m1, m2 = view_maps(rectification_from_rig(r, rig_path=src if src.is_file() else None, session=session),
                           0, fixed_point=True)
        return m1, m2, False  # view_maps mirrors already

    def _own_maps(self, rig: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray, bool]:
        def arr(key: str, shape: tuple[int, ...] | None = None) -> np.ndarray | None:
            v = rig.get(key)
            if v is None:
                return None
            a = np.asarray(v, dtype=np.float64)
            return a.reshape(shape) if shape else a

        K = arr("K", (3, 3))
        K_rect = arr("K_rect", (3, 3))
        size = rig.get("rect_size") or rig.get("size")
        if K is None or K_rect is None or size is None:
            raise DatasetError(f"{self.source}: needs K, K_rect and rect_size to rectify the input; re-run `mbrig calibrate` (for images that are rectified already, omit --calib)")
        dist = arr("dist")
        dist = np.zeros(5) if dist is None else dist.ravel()
        R_rect = arr("R_rect", (3, 3))
        R_rect = np.eye(3) if R_rect is None else R_rect
        R0 = None
        views = rig.get("R_views") or rig.get("rotations")
        if isinstance(views, Sequence) and views:
            R0 = np.asarray(views[0], dtype=np.float64).reshape(3, 3)
        R = R_rect @ R0.T if R0 is not None else R_rect
        w, h = int(size[0]), int(size[1])
        m1, m2 = cv2.initUndistortRectifyMap(K, dist, R, K_rect, (w, h), cv2.CV_32FC1)
        return m1, m2, bool(rig.get("mirrored", False))

    def __call__(self, image: np.ndarray) -> np.ndarray:
        expect = self.rig.get("size")
        if expect is not None and tuple(int(v) for v in expect[:2]) != (image.shape[1], image.shape[0]):
            raise DatasetError(
                f"{self.source} was calibrated for {expect[0]}x{expect[1]} images, this one is "
                f"{image.shape[1]}x{image.shape[0]}; capture at the calibrated resolution or recalibrate"
            )
        out = cv2.remap(image, self.map1, self.map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        if self.mirrored:
            out = np.ascontiguousarray(out[:, ::-1])
        return out
