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
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mbrig.formats.errors import BoardSpecError
from mbrig.fileio import parse_toml_or_json

__all__ = ["BoardSpec", "load_board_spec", "save_board_spec", "DEFAULT_BOARD"]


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
        if self.squares_x < 3 or self.squares_y < 3:
            raise BoardSpecError(f"board needs at least 3x3 squares, got {self.squares_x}x{self.squares_y}")
        if not (0 < self.marker_mm < self.square_mm):
            raise BoardSpecError(
                f"marker_mm ({self.marker_mm}) must be positive and smaller than square_mm ({self.square_mm})"
            )
        import cv2

        if not hasattr(cv2.aruco, self.dictionary):
            raise BoardSpecError(f"unknown ArUco dictionary {self.dictionary!r} (e.g. DICT_5X5_1000, DICT_4X4_1000)")
        n_markers = (self.squares_x * self.squares_y) // 2
        size = int(self.dictionary.rsplit("_", 1)[-1]) if self.dictionary.rsplit("_", 1)[-1].isdigit() else None
        if size is not None and n_markers > size:
            raise BoardSpecError(f"a {self.squares_x}x{self.squares_y} board needs {n_markers} markers; {self.dictionary} has {size}")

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
        import cv2

        return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))

    def cv_board(self):
        """The OpenCV ``CharucoBoard`` (lengths in metres)."""
        import cv2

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
    if "board" in data and isinstance(data["board"], dict):
        data = data["board"]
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
    from mbrig.fileio import atomic_write_json, atomic_write_text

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
