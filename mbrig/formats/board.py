"""ChArUco board specs: a small TOML or JSON file that says what was printed.

Example ``board.toml``::

    squares_x = 11          # squares along the board's x (columns)
    squares_y = 8           # squares along y (rows)
    square_mm = 20.0        # measured on the print, not the nominal size
    marker_mm = 15.0
    dictionary = "DICT_5X5_1000"
    legacy = false          # OpenCV < 4.6 layout for boards with an even number of rows

Board coordinates are in metres in the board frame (x along the columns, y along the rows,
z into the board), origin at the outer chessboard corner, as OpenCV's ``getObjPoints``.

Every spec is checked when it is made (:func:`check_board_fields`): whole square counts of at
least 3, finite sizes with squares of 1..1000 mm and the marker (at least 0.5 mm) smaller than the square, a predefined ArUco
dictionary (``cv2.aruco.DICT_*``) with a marker for each white square, ``legacy`` true or false.
A failure is one line naming the field (and the file, from :func:`load_board_spec`).
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from mbrig.fileio import atomic_write_json, atomic_write_text, parse_toml_or_json
from mbrig.formats.errors import BoardSpecError

__all__ = ["BoardSpec", "load_board_spec", "save_board_spec", "DEFAULT_BOARD", "MIN_SQUARES", "SQUARE_MM_RANGE", "MIN_MARKER_MM",
           "check_board_fields", "predefined_dictionaries"]

#: the fewest squares along either side of a board
MIN_SQUARES = 3
#: a square's side (mm): about 1 mm to 1 m
SQUARE_MM_RANGE: tuple[float, float] = (1.0, 1000.0)
#: the smallest marker side (mm)
MIN_MARKER_MM = 0.5


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board. Lengths in mm as printed (measured)."""

    squares_x: int = 11
    squares_y: int = 8
    square_mm: float = 20.0
    marker_mm: float = 15.0
    dictionary: str = "DICT_5X5_1000"
    legacy: bool = False

    def __post_init__(self) -> None:
        check_board_fields(self.squares_x, self.squares_y, self.square_mm, self.marker_mm, self.dictionary, self.legacy)

    @property
    def square_m(self) -> float:
        return self.square_mm / 1000.0

    @property
    def marker_m(self) -> float:
        return self.marker_mm / 1000.0

    @property
    def size_m(self) -> tuple[float, float]:
        """Width and height of the chessboard area, metres."""
        return self.squares_x * self.square_m, self.squares_y * self.square_m

    def cv_dictionary(self):
        return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))

    def cv_board(self):
        """The OpenCV ``CharucoBoard`` (lengths in metres)."""

        board = cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_m, self.marker_m, self.cv_dictionary())
        board.setLegacyPattern(self.legacy)
        return board

    def chessboard_corners_m(self) -> np.ndarray:
        """Inner corners (ids 0..N-1), (N, 3) float64, metres, board frame."""
        return np.asarray(self.cv_board().getChessboardCorners(), dtype=np.float64).reshape(-1, 3)

    def image(self, px_per_square: int = 100, margin_px: int = 0) -> np.ndarray:
        """The board pattern as a uint8 grey image, ``px_per_square`` pixels per square."""
        w = self.squares_x * px_per_square + 2 * margin_px
        h = self.squares_y * px_per_square + 2 * margin_px
        return self.cv_board().generateImage((w, h), marginSize=margin_px, borderBits=1)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def predefined_dictionaries() -> dict[str, int]:
    """The predefined ArUco dictionaries of this OpenCV: name -> number of markers."""

    out: dict[str, int] = {}
    for name in dir(cv2.aruco):
        if name.startswith("DICT_") and isinstance(getattr(cv2.aruco, name), int):
            try:
                out[name] = int(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name)).bytesList.shape[0])
            except cv2.error:
                continue
    return out


def _check_count(name: str, v: Any) -> None:
    if isinstance(v, bool) or not isinstance(v, int):
        raise BoardSpecError(f"{name}: expected a whole number of squares, got {v!r}")
    if v < MIN_SQUARES:
        raise BoardSpecError(f"{name}: a board needs at least {MIN_SQUARES} squares along each side, got {v}")


def _check_length(name: str, v: Any, lo: float = 0.0) -> None:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
        raise BoardSpecError(f"{name}: expected a finite positive length in mm, got {v!r}")
    if not lo <= v <= SQUARE_MM_RANGE[1]:
        raise BoardSpecError(f"{name}: {v:g} mm is not a printable board's size; give {lo:g}..{SQUARE_MM_RANGE[1]:g} mm "
                             "(lengths are in millimetres)")


def check_board_fields(squares_x: Any, squares_y: Any, square_mm: Any, marker_mm: Any, dictionary: Any, legacy: Any) -> None:
    """The board spec's rules (one :class:`BoardSpecError` line naming the field): whole square
    counts >= :data:`MIN_SQUARES`, finite positive sizes with the marker smaller than the square,
    a predefined ArUco dictionary with a marker for every white square, and a bool ``legacy``."""
    _check_count("squares_x", squares_x)
    _check_count("squares_y", squares_y)
    _check_length("square_mm", square_mm, SQUARE_MM_RANGE[0])
    _check_length("marker_mm", marker_mm, MIN_MARKER_MM)
    if not marker_mm < square_mm:
        raise BoardSpecError(f"marker_mm: {marker_mm} must be smaller than square_mm ({square_mm})")
    if not isinstance(legacy, bool):
        raise BoardSpecError(f"legacy: expected true or false, got {legacy!r}")
    known = predefined_dictionaries()
    if not isinstance(dictionary, str) or dictionary not in known:
        raise BoardSpecError(f"dictionary: {dictionary!r} is not a predefined ArUco dictionary "
                             "(e.g. DICT_5X5_1000, DICT_4X4_1000, DICT_ARUCO_ORIGINAL)")
    n_markers = (squares_x * squares_y) // 2
    if n_markers > known[dictionary]:
        raise BoardSpecError(f"dictionary: a {squares_x}x{squares_y} board needs {n_markers} markers; "
                             f"{dictionary} has {known[dictionary]}: use fewer squares or a larger dictionary")


DEFAULT_BOARD = BoardSpec()


def load_board_spec(path: str | os.PathLike[str]) -> BoardSpec:
    """Read a board spec (``.toml`` or ``.json``); errors name the file and the field."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise BoardSpecError(f"{path}: cannot read the board spec ({exc.strerror}); write one with `mbrig board spec --out {path}`") from exc
    try:
        data = parse_toml_or_json(text, path)
    except Exception as exc:  # tomllib.TOMLDecodeError, json.JSONDecodeError
        raise BoardSpecError(f"{path}: not valid {path.suffix.lstrip('.').upper() or 'TOML'}: {exc}") from exc
    if isinstance(data, dict) and "board" in data and isinstance(data["board"], dict):
        data = data["board"]
    if not isinstance(data, dict):
        raise BoardSpecError(f"{path}: expected a table of board fields, got {type(data).__name__}")
    known = set(BoardSpec.__dataclass_fields__)
    unknown = sorted(set(data) - known)
    if unknown:
        raise BoardSpecError(f"{path}: unknown field(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    try:
        return BoardSpec(**data)
    except BoardSpecError as exc:
        raise BoardSpecError(f"{path}: {exc}") from exc
    except TypeError as exc:
        raise BoardSpecError(f"{path}: {exc}") from exc


def save_board_spec(spec: BoardSpec, path: str | os.PathLike[str]) -> Path:
    """Write a spec as TOML (or JSON by extension), atomically."""

    path = Path(path)
    if path.suffix.lower() == ".json":
        return atomic_write_json(path, spec.to_dict())
    lines = [
        f"squares_x = {spec.squares_x}",
        f"squares_y = {spec.squares_y}",
        f"square_mm = {spec.square_mm!r}   # measure a printed square and put the measured size here",
        f"marker_mm = {spec.marker_mm!r}",
        f'dictionary = "{spec.dictionary}"',
        f"legacy = {'true' if spec.legacy else 'false'}",
    ]
    return atomic_write_text(path, "\n".join(lines) + "\n")
