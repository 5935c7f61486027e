"""The capture plan: a frozen description of what one capture session does, and the events
(one per view) the engine executes.

A scene is the set of views at ``positions_mm`` (default 0, 2, 10 mm). View ``k`` is always the
view at ``positions_mm[k]`` and is stored as ``pos{k}.png``, whatever order the stage visits
the positions in: with ``serpentine`` the stage starts each scene from the end of the plan it
is nearer to (0, 2, 10 then 10, 2, 0), which saves a return move per scene.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from mbrig.capture.errors import CaptureError

__all__ = ["CapturePlan", "ViewEvent", "parse_positions", "format_positions", "DEFAULT_POSITIONS_MM"]

DEFAULT_POSITIONS_MM: tuple[float, ...] = (0.0, 2.0, 10.0)


@dataclass(frozen=True)
class ViewEvent:
    """One view of one scene: move to ``position_mm``, wait IDLE, settle, flush, grab.

    ``view`` is the role index k (file ``pos{k}.png``); ``step`` the order within the scene.
    """

    scene: int
    view: int
    step: int
    position_mm: float

    @property
    def image_name(self) -> str:
        return f"pos{self.view}.png"

    @property
    def depth_name(self) -> str:
        return f"depth{self.view}.npy"


@dataclass(frozen=True)
class CapturePlan:
    """What a capture session does for every scene.

    ``settle_s``: wait after the stage reports IDLE (vibration dies down). ``flush_frames``:
    frames discarded after each move; ``None`` means the camera's buffer size + 2.
    ``average_frames``: frames averaged (in float) into each view. ``count``: scenes to
    capture (``None``: until the user quits). ``pause_s``: pause between scenes in fixed-count
    mode (time to re-arrange the objects).
    """

    positions_mm: tuple[float, ...] = DEFAULT_POSITIONS_MM
    serpentine: bool = False
    settle_s: float = 0.3
    flush_frames: int | None = None
    average_frames: int = 1
    count: int | None = None
    pause_s: float = 0.0

    def __post_init__(self) -> None:
        if len(self.positions_mm) < 1:
            raise CaptureError("positions_mm: the plan needs at least one stage position, e.g. 0,2,10", field="positions_mm")
        if len(set(self.positions_mm)) != len(self.positions_mm):
            raise CaptureError(f"positions_mm {format_positions(self.positions_mm)}: a position is repeated", field="positions_mm")
        if self.settle_s < 0:
            raise CaptureError(f"settle_ms must be >= 0, got {self.settle_s * 1000:g}", field="settle_ms")
        if self.flush_frames is not None and self.flush_frames < 0:
            raise CaptureError(f"flush_frames must be >= 0, got {self.flush_frames}", field="flush_frames")
        if self.average_frames < 1:
            raise CaptureError(f"average_frames must be >= 1, got {self.average_frames}", field="average_frames")
        if self.count is not None and self.count < 1:
            raise CaptureError(f"count must be >= 1, got {self.count}", field="count")
        if self.pause_s < 0:
            raise CaptureError(f"pause_s must be >= 0, got {self.pause_s}", field="pause_s")

    def flush_count(self, buffer_size: int) -> int:
        """Frames to discard after a move for a camera holding ``buffer_size`` frames."""
        return self.flush_frames if self.flush_frames is not None else max(0, buffer_size) + 2

    def views(self, scene: int, from_position_mm: float | None = None) -> tuple[ViewEvent, ...]:
        """The events of ``scene`` in the order the stage visits them.

        With ``serpentine`` and a known current position, the scene starts from the end of
        the plan nearer to it; otherwise it runs in plan order.
        """
        order = list(range(len(self.positions_mm)))
        if self.serpentine and from_position_mm is not None and len(order) > 1:
            first, last = self.positions_mm[0], self.positions_mm[-1]
            if abs(from_position_mm - last) < abs(from_position_mm - first):
                order.reverse()
        return tuple(ViewEvent(scene, k, step, float(self.positions_mm[k])) for step, k in enumerate(order))

    def to_json(self) -> dict:
        return {
            "positions_mm": list(self.positions_mm),
            "serpentine": self.serpentine,
            "settle_s": self.settle_s,
            "flush_frames": self.flush_frames,
            "average_frames": self.average_frames,
            "count": self.count,
            "pause_s": self.pause_s,
        }


def parse_positions(text: str | Sequence[float]) -> tuple[float, ...]:
    """``"0,2,10"`` -> (0.0, 2.0, 10.0); a range ``"0:10:1"`` (start:stop:step, stop included)."""
    if not isinstance(text, str):
        return tuple(float(v) for v in text)
    text = text.strip()
    try:
        if ":" in text:
            parts = [float(p) for p in text.split(":")]
            if len(parts) != 3 or parts[2] <= 0 or parts[1] < parts[0]:
                raise ValueError
            start, stop, step = parts
            n = int(round((stop - start) / step))
            return tuple(round(start + i * step, 6) for i in range(n + 1))
        values = tuple(float(p) for p in text.split(",") if p.strip() != "")
    except ValueError:
        raise CaptureError(
            f"positions {text!r}: give mm as a list (0,2,10) or a range start:stop:step (0:10:1)", field="positions"
        ) from None
    if not values:
        raise CaptureError("positions is empty: give mm as a list, e.g. 0,2,10", field="positions")
    return values


def format_positions(positions_mm: Sequence[float]) -> str:
    return ",".join(f"{p:g}" for p in positions_mm)

