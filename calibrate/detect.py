"""ChArUco detection with the OpenCV >= 4.7 / 5.x API.

``cv2.aruco.CharucoDetector.detectBoard`` finds the markers and interpolates the chessboard
corners; ``CharucoBoard.matchImagePoints`` pairs them with board coordinates. The removed
``interpolateCornersCharuco`` / ``calibrateCameraCharuco`` are not used.

A :class:`Detection` holds one image's corners (pixels, float64) with their ids and board
coordinates (metres); a :class:`DetectionFailure` says why an image gave nothing usable, in
words a user can act on (blurry, no board, the legacy-pattern flag probably wrong, ...).
"""

from __future__ import annotations

import glob
import logging
import os
from collections.abc import Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from mbrig.calibrate.errors import CalibrationError
from mbrig.formats.board import BoardSpec

__all__ = [
    "split_results",
    "Detection",
    "DetectionFailure",
    "ImageReadError",
    "read_gray",
    "detect_board",
    "detect_images",
    "expand_images",
    "is_non_collinear",
    "MIN_CORNERS",
    "PX_PER_MARKER_CELL",
    "min_marker_px",
    "min_board_span_px",
    "board_size_hint",
]

log = logging.getLogger(__name__)

MIN_CORNERS = 6

#: Pixels per marker cell (bits plus the one-cell black border on each side) below which the
#: ChArUco detection fails. Measured on the virtual rig's webcam renders (MJPG, DICT_5X5: markers
#: of 12-16 px decode only a few at a time and give almost no ChArUco corners; from about 17 px on
#: most boards are found): 2.6 px per cell, 18 px for a 5x5 marker.
PX_PER_MARKER_CELL = 2.6
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


class ImageReadError(CalibrationError):
    """An image file is missing, empty or cannot be decoded."""


@dataclass(frozen=True)
class Detection:
    """The ChArUco corners found in one image.

    ``corners_px`` (N, 2) float64 pixel coordinates; ``ids`` (N,) int32 chessboard-corner ids;
    ``object_m`` (N, 3) float64 board coordinates in metres (z = 0); ``image_size`` (w, h).
    """

    source: str
    image_size: tuple[int, int]
    ids: np.ndarray
    corners_px: np.ndarray
    object_m: np.ndarray
    n_markers: int = 0

    @property
    def n_corners(self) -> int:
        return int(len(self.ids))

    def subset(self, keep: np.ndarray) -> "Detection":
        """A copy with only the corners where boolean ``keep`` is true."""
        keep = np.asarray(keep, dtype=bool)
        return Detection(self.source, self.image_size, self.ids[keep], self.corners_px[keep], self.object_m[keep], self.n_markers)


@dataclass(frozen=True)
class DetectionFailure:
    """An image that gave no usable view, and why (one line).

    ``marker_px``: the median side (px) of the markers that were found, None when none was.
    """

    source: str
    reason: str
    image_size: tuple[int, int] | None = None
    marker_px: float | None = None


def min_marker_px(board: BoardSpec) -> float:
    """The smallest marker side (px) at which the board's markers are reliably detected: the
    dictionary's bits plus the one-cell black border on each side, times :data:`PX_PER_MARKER_CELL`."""
    return PX_PER_MARKER_CELL * (int(board.cv_dictionary().markerSize) + 2)


def min_board_span_px(board: BoardSpec) -> float:
    """Width (px) the board's chessboard must span in the image for its markers to be detected."""
    return board.squares_x * board.square_mm / board.marker_mm * min_marker_px(board)


def board_size_hint(board: BoardSpec, image_size: tuple[int, int], max_fraction: float = 0.6) -> str | None:
    """One sentence saying what works when ``board`` is too small for ``image_size`` frames, else None.

    Its markers must be about :func:`min_marker_px` across, so the chessboard must span
    ``squares_x * square / marker * min_marker_px`` px; when that is more than ``max_fraction``
    of the frame width, there is no room left to move the board over the image.
    """
    w, h = (int(v) for v in image_size)
    marker = min_marker_px(board)
    need = min_board_span_px(board)
    if need <= max_fraction * w:
        return None
    target = 0.5  # the board at half the frame width leaves room to move it
    modes = ((640, 480), (800, 600), (1280, 720), (1920, 1080), (2560, 1440), (3840, 2160))
    mode = next((m for m in modes if need <= target * m[0]), modes[-1])
    sx = max(3, int(target * w * board.marker_mm / (board.square_mm * marker)))
    sy = max(3, int(round(sx * board.squares_y / board.squares_x)))
    square = board.square_mm * board.squares_x / sx
    return (
        f"the {board.squares_x}x{board.squares_y} board's markers must be about >= {marker:.0f} px across to be detected, "
        f"so the board must span >= {need:.0f} px, {100 * need / w:.0f} % of the {w}x{h} frame's width, in every view; "
        f"capture at {mode[0]}x{mode[1]} or more (--width {mode[0]} --height {mode[1]}), or print a board of the same "
        f"size with fewer, larger squares ({sx}x{sy} squares of {square:.0f} mm)"
    )


def read_gray(path: str | os.PathLike[str]) -> np.ndarray:
    """Read an image as 8-bit grey; a missing or corrupt file raises :class:`ImageReadError`."""

    path = Path(path)
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as exc:
        raise ImageReadError(f"{path}: cannot read the image ({exc.strerror or exc}); check the path") from exc
    if data.size == 0:
        raise ImageReadError(f"{path}: the file is empty; capture it again or remove it")
    image = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise ImageReadError(f"{path}: not a readable image (corrupt or truncated?); capture it again or remove it")
    return image


def is_non_collinear(object_m: np.ndarray, min_spread_m: float = 1e-9) -> bool:
    """True when the board points span a plane (not all on one line)."""
    pts = np.asarray(object_m, dtype=np.float64)[:, :2]
    if len(pts) < 3:
        return False
    centred = pts - pts.mean(axis=0)
    s = np.linalg.svd(centred, compute_uv=False)
    return bool(s[-1] > max(min_spread_m, 1e-3 * s[0]))


def _sharpness(gray: np.ndarray) -> float:
    return float(cv2.Laplacian(gray, cv2.CV_64F).var())


def _make_detector(board: BoardSpec):
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE  # ChArUco corners are refined on the chessboard
    charuco_params = cv2.aruco.CharucoParameters()
    charuco_params.minMarkers = 2
    return cv2.aruco.CharucoDetector(board.cv_board(), charuco_params, params)


def detect_board(
    gray: np.ndarray,
    board: BoardSpec,
    source: str = "<image>",
    min_corners: int = MIN_CORNERS,
    detector=None,
) -> Detection | DetectionFailure:
    """Detect the board in one grey (or BGR) image.

    Returns a :class:`Detection` with at least ``min_corners`` non-collinear corners, else a
    :class:`DetectionFailure` that says why.
    """

    if gray.ndim == 3:
        gray = cv2.cvtColor(gray, cv2.COLOR_BGR2GRAY)
    h, w = gray.shape[:2]
    det = detector if detector is not None else _make_detector(board)
    corners, ids, marker_corners, marker_ids = det.detectBoard(gray)
    n_markers = 0 if marker_ids is None else int(len(marker_ids))
    n_corners = 0 if ids is None else int(len(ids))
    marker_px = _median_marker_px(marker_corners) if n_markers else None
    small = marker_px is not None and marker_px < min_marker_px(board)
    too_small = (
        f"the {n_markers} marker(s) found are only {marker_px:.0f} px across (need about >= {min_marker_px(board):.0f} px): "
        "bring the board closer or capture at a higher resolution"
        if small else ""
    )
    if n_corners == 0:
        if small:
            reason = too_small
        elif n_markers >= 4:
            size = f"squares_x/squares_y ({board.squares_x}x{board.squares_y}) may not match the printed board"
            if board.squares_y % 2 == 0:
                flag = "true" if not board.legacy else "false"
                reason = (
                    f"{n_markers} markers but no ChArUco corners: the legacy-pattern flag is probably wrong "
                    f"(boards with an even number of rows changed in OpenCV 4.6); try legacy = {flag} in the board "
                    f"spec, or {size}"
                )
            else:  # the legacy flag only changes boards with an even number of rows
                reason = f"{n_markers} markers but no ChArUco corners: {size}"
        elif n_markers > 0:
            reason = f"only {n_markers} marker(s) found: board mostly out of view, too small or blurry"
        else:
            sharp = _sharpness(gray)
            need = min_board_span_px(board)
            if sharp < 20.0:
                reason = f"no board found and the image is blurry (Laplacian variance {sharp:.1f}); refocus or hold the board still"
            elif need > 0.6 * w:
                reason = (f"no board markers found; in a {w}x{h} frame this {board.squares_x}x{board.squares_y} board is "
                          f"probably too small to detect (it must span >= {need:.0f} px, {100 * need / w:.0f} % of the width)")
            else:
                reason = f"no board markers found: board not in view, or the spec's dictionary ({board.dictionary}) is wrong"
        return DetectionFailure(source, reason, (w, h), marker_px)
    obj, img = board.cv_board().matchImagePoints(corners, ids)
    obj = np.asarray(obj, dtype=np.float64).reshape(-1, 3)
    img = np.asarray(img, dtype=np.float64).reshape(-1, 2)
    ids = np.asarray(ids, dtype=np.int32).reshape(-1)
    if n_corners < min_corners:
        why = f"; {too_small}" if small else ""
        return DetectionFailure(source, f"only {n_corners} ChArUco corners (need >= {min_corners}){why}", (w, h), marker_px)
    if not is_non_collinear(obj):
        return DetectionFailure(source, f"the {n_corners} corners lie on one line (need a 2-D spread)", (w, h), marker_px)
    return Detection(source, (w, h), ids, img, obj, n_markers)


def _median_marker_px(marker_corners) -> float:
    """Median side length (px) of the detected markers (each (1, 4, 2) corners)."""
    sides = []
    for m in marker_corners:
        q = np.asarray(m, np.float64).reshape(4, 2)
        sides.append(float(np.mean(np.linalg.norm(q - np.roll(q, 1, axis=0), axis=1))))
    return float(np.median(sides))


def _detect_file(path: str, board: BoardSpec, min_corners: int) -> Detection | DetectionFailure:
    try:
        gray = read_gray(path)
    except ImageReadError as exc:
        return DetectionFailure(path, str(exc).split(": ", 1)[-1])
    return detect_board(gray, board, source=path, min_corners=min_corners)


def detect_images(
    paths: Sequence[str | os.PathLike[str]],
    board: BoardSpec,
    min_corners: int = MIN_CORNERS,
    workers: int | None = None,
    progress: bool = False,
    desc: str = "detect",
) -> list[Detection | DetectionFailure]:
    """Detect the board in each file, in parallel threads (OpenCV releases the GIL).

    The result keeps the order of ``paths``; unreadable files become failures, not exceptions.
    """
    paths = [os.fspath(p) for p in paths]
    workers = max(1, min(workers or (os.cpu_count() or 1), len(paths) or 1))
    bar = None
    if progress:

        bar = tqdm(total=len(paths), desc=desc, unit="img", leave=False)
    results: list[Detection | DetectionFailure] = []
    try:
        if workers == 1:
            for p in paths:
                results.append(_detect_file(p, board, min_corners))
                if bar:
                    bar.update(1)
        else:
            with ThreadPoolExecutor(max_workers=workers) as pool:
                for r in pool.map(lambda p: _detect_file(p, board, min_corners), paths):
                    results.append(r)
                    if bar:
                        bar.update(1)
    finally:
        if bar:
            bar.close()
    return results


def expand_images(session_or_glob: str | os.PathLike[str], subdir: str = "calib/intrinsics") -> list[Path]:
    """The images a ``SESSION_OR_GLOB`` argument names, sorted.

    A session folder gives ``SESSION/<subdir>/*.png|jpg``; a folder of images gives its images;
    anything else is a glob pattern. Nothing found is an error naming what was searched.
    """
    p = Path(session_or_glob)
    if p.is_dir():
        folder = p / subdir if (p / subdir).is_dir() else p
        files = sorted(f for f in folder.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES and f.is_file())
        if not files:
            if folder != p:  # a session folder
                raise CalibrationError(f"{folder}: no images (.png/.jpg) found; capture calibration views first (`mbrig capture intrinsics --out {p}`)")
            raise CalibrationError(f"{folder}: no images (.png/.jpg) found; name a folder or a glob of board photos, or a session folder with calib/intrinsics/")
        return files
    if p.is_file():
        return [p]
    files = sorted(Path(f) for f in glob.glob(os.fspath(session_or_glob)) if Path(f).suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise CalibrationError(f"{session_or_glob}: no such session folder and the pattern matches no images")
    return files


def split_results(results: Iterable[Detection | DetectionFailure]) -> tuple[list[Detection], list[DetectionFailure]]:
    """Detections and failures, each in input order."""
    good: list[Detection] = []
    bad: list[DetectionFailure] = []
    for r in results:
        (good if isinstance(r, Detection) else bad).append(r)  # type: ignore[arg-type]
    return good, bad
