"""The rectified set: ``SESSION/rectified/``, written by ``mbrig rectify`` (or made directly by
:mod:`mbrig.train.virtual_sets`) and read by training, evaluation and the benchmarks.

Layout::

    SESSION/rectified/
      rectify.json                 the stamp of the last ``mbrig rectify``: ``rig_sha256`` (of the
                                   rig file used), ``rect_size`` [w, h], ``mirrored``
      NNNN/L.png R1.png R2.png     8-bit colour, rectified; R1 small baseline, R2 wide, both to
                                   the right of L (x_R = x_L - disp_px)
      NNNN/depth.png               optional: z-depth of L as uint16 millimetres, 0 = invalid
                                   (:func:`encode_depth_mm` / :func:`decode_depth_mm`)
      .NNNN.tmp/                   a scene being written whole (renamed to NNNN when complete)

A scene is complete when its three views are there. ``mbrig rectify`` writes a scene's files in
place, L last (a reader that sees L.png sees a scene whose views are all there); the makers of
synthetic sets write a scene whole under a temporary name and rename it.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mbrig.fileio import atomic_write_image, atomic_write_json, fsync_dir

__all__ = [
    "RECTIFIED_DIR",
    "STAMP_FILE",
    "DEPTH_FILE",
    "VIEW_NAMES",
    "DEPTH_MM_MAX",
    "encode_depth_mm",
    "decode_depth_mm",
    "RectifiedScene",
    "RectifiedSet",
]

log = logging.getLogger(__name__)

#: the rectified set's folder inside a session folder
RECTIFIED_DIR = "rectified"
#: the stamp ``mbrig rectify`` leaves in the rectified set
STAMP_FILE = "rectify.json"
#: a scene's ground-truth depth of L
DEPTH_FILE = "depth.png"
#: the views of a scene, in plan order (L, then the right views by growing baseline)
VIEW_NAMES: tuple[str, ...] = ("L", "R1", "R2")
#: the largest depth a depth PNG can hold, mm (65.535 m)
DEPTH_MM_MAX = 65535

_ID_WIDTH = 4


# ----------------------------------------------------------------------------------- depth codec

def encode_depth_mm(depth_m: np.ndarray, *, saturate: bool = False) -> np.ndarray:
    """Depth in metres (float) to the depth PNG's uint16 millimetres, 0 = invalid.

    Not finite or <= 0 is invalid (0). A depth outside what the format holds (rounding to less
    than 1 mm, or more than :data:`DEPTH_MM_MAX` mm) is invalid (0) too, unless ``saturate``: then
    every finite positive depth stays valid, clipped into [1, 65535] mm (65535 then means "this
    far or farther", which the evaluation does not take for ground truth).
    """
    d = np.asarray(depth_m, dtype=np.float64)
    ok = np.isfinite(d) & (d > 0)
    with np.errstate(invalid="ignore", over="ignore"):
        mm = np.round(np.where(ok, d, 0.0) * 1000.0)
    if saturate:
        mm = np.where(ok, np.clip(mm, 1, DEPTH_MM_MAX), 0)
    else:
        mm = np.where(ok & (mm >= 1) & (mm <= DEPTH_MM_MAX), mm, 0)
    return mm.astype(np.uint16)


def decode_depth_mm(mm: np.ndarray) -> np.ndarray:
    """The depth PNG's uint16 millimetres to float32 metres; 0 stays 0 (invalid)."""
    return np.asarray(mm).astype(np.float32) / 1000.0


# ----------------------------------------------------------------------------------- the set

@dataclass(frozen=True)
class RectifiedScene:
    """One scene folder of a rectified set: its name (NNNN), view files and depth file or None."""

    name: str
    path: Path
    views: dict[str, Path]
    depth: Path | None

    @property
    def missing(self) -> list[str]:
        """The view names whose file is not there (empty for a complete scene)."""
        return [v for v, p in self.views.items() if not p.is_file()]


class RectifiedSet:
    """``SESSION/rectified/`` on disk; creates nothing until a writer is called."""

    def __init__(self, session: str | os.PathLike[str]) -> None:
        self.session = Path(session)
        self.path = self.session / RECTIFIED_DIR

    def exists(self) -> bool:
        return self.path.is_dir()

    # -- paths -----------------------------------------------------------------------------
    @staticmethod
    def id_name(scene: int | str) -> str:
        """``NNNN`` for an int id; a name is kept as it is."""
        return f"{scene:0{_ID_WIDTH}d}" if isinstance(scene, int) else str(scene)

    def scene_dir(self, scene: int | str) -> Path:
        return self.path / self.id_name(scene)

    def view_path(self, scene: int | str, view: str) -> Path:
        return self.scene_dir(scene) / f"{view}.png"

    def depth_path(self, scene: int | str) -> Path:
        return self.scene_dir(scene) / DEPTH_FILE

    def scene_files(self, scene: int | str, names: tuple[str, ...] = VIEW_NAMES, depth: bool = False) -> list[Path]:
        """The files a complete scene has: its views (and depth.png with ``depth``)."""
        files = [self.view_path(scene, n) for n in names]
        return files + [self.depth_path(scene)] if depth else files

    @property
    def stamp_path(self) -> Path:
        return self.path / STAMP_FILE

    # -- readers ---------------------------------------------------------------------------
    def scene_names(self, digits_only: bool = False) -> list[str]:
        """The scene folders' names, sorted (hidden ones, e.g. a scene being written, left out)."""
        if not self.exists():
            return []
        return sorted(p.name for p in self.path.iterdir()
                      if p.is_dir() and not p.name.startswith(".") and (p.name.isdigit() or not digits_only))

    def scene(self, scene: int | str) -> RectifiedScene:
        depth = self.depth_path(scene)
        return RectifiedScene(self.id_name(scene), self.scene_dir(scene),
                              {v: self.view_path(scene, v) for v in VIEW_NAMES}, depth if depth.is_file() else None)

    def scenes(self) -> list[RectifiedScene]:
        """Every scene folder (complete or not: see :attr:`RectifiedScene.missing`), sorted."""
        return [self.scene(n) for n in self.scene_names()]

    def read_stamp(self) -> dict[str, Any] | None:
        """The stamp of the last rectification; None when missing or not readable JSON."""
        try:
            data = json.loads(self.stamp_path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, ValueError):
            return None
        return data if isinstance(data, dict) else None

    # -- writers ---------------------------------------------------------------------------
    def write_stamp(self, stamp: Mapping[str, Any]) -> Path:
        return atomic_write_json(self.stamp_path, dict(stamp))

    def write_scene(self, scene: int | str, views: Mapping[str, np.ndarray], depth_mm: np.ndarray | None = None) -> Path:
        """Write a scene's files in place, each atomically: depth.png first, the right views, L
        last (a reader that sees L.png sees a scene whose views are all there)."""
        out = self.scene_dir(scene)
        out.mkdir(parents=True, exist_ok=True)
        if depth_mm is not None:
            atomic_write_image(out / DEPTH_FILE, depth_mm)
        for name in [n for n in views if n != VIEW_NAMES[0]] + [n for n in views if n == VIEW_NAMES[0]]:
            atomic_write_image(out / f"{name}.png", views[name])
        return out

    def write_scene_whole(self, scene: int | str, views: Mapping[str, np.ndarray], depth_mm: np.ndarray | None = None) -> Path:
        """Write a scene folder whole: into ``.NNNN.tmp``, then rename it to ``NNNN``."""
        name = self.id_name(scene)
        final = self.path / name
        tmp = self.path / f".{name}.tmp"
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir(parents=True)
        for view, img in views.items():
            atomic_write_image(tmp / f"{view}.png", img)
        if depth_mm is not None:
            atomic_write_image(tmp / DEPTH_FILE, depth_mm)
        os.replace(tmp, final)
        fsync_dir(self.path)
        return final
