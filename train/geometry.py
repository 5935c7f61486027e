"""The one reader of rig files for training, evaluation and prediction, and the geometry that
turns a disparity into metric depth.

:func:`parse_rig` is the only code on the training side that knows the rig.json format. It reads

* a ``rig.json`` written by ``mbrig calibrate`` (:mod:`mbrig.formats.rigfile`, format
  ``mbrig-rig``): ``baselines_mm`` (one entry per view after L: R1, R2, ...), ``K_rect`` (3x3, of
  the rectified images) and ``rect_size`` ``[w, h]``;
* the ``rig`` entry a checkpoint stores (:meth:`RigInfo.to_dict`: ``baselines_mm`` [small, wide],
  ``K_rect``, ``rect_size``, ``focal_px``);
* optionally the session's ``session.json`` capture plan ``positions_mm`` (L first) for the
  baselines when the rig has none (commanded, not measured: a warning says so).

Everything else reads through it: :func:`mbrig.train.data.read_rig_info` (a session folder: the
files, then this), :func:`geometry_from_rig_dict` (prediction's ``--calib rig.json`` and a
checkpoint's stored rig), :func:`mbrig.train.evaluate.session_geometry`. So one rig.json gives the
same baselines and focal length in training, evaluation, prediction and export.

Baselines are those of the views the rectification writes as R1 and R2 (the first two after L),
in that order; mbrig's data contract is R1 small, R2 wide, and a rig that says otherwise is an
error rather than a silent swap. The baseline that converts a model's output is the one its
disparity belongs to: the wide one for the multi model (decoder 3 predicts the wide pair's
disparity, as the paper converts it) and for ``single`` with pair wide; the small one for
``single`` with pair small.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from mbrig.train.errors import DatasetError

__all__ = [
    "RigInfo",
    "RigGeometry",
    "parse_rig",
    "geometry_from_rig_dict",
    "baseline_mm_for_model",
]

log = logging.getLogger(__name__)

#: Accepted spellings, first found wins: the rectified intrinsics and the rectified image size.
_K_KEYS = ("K_rect", "K_new", "P_rect")
_SIZE_KEYS = ("rect_size", "size_rect", "size")
#: Names of the two views in a dict of baselines, in (R1, R2) order.
_PAIR_KEYS = (("R1", "R2"), ("small", "wide"), ("1", "2"))

_PLAN_WARNED: set[str] = set()  # sources already warned about baselines taken from the capture plan


@dataclass(frozen=True)
class RigGeometry:
    """Focal length ``fx_px`` at image width ``width_px`` and the (small, wide) baselines in mm.

    ``source`` says where the figures came from (for reports).
    """

    fx_px: float
    width_px: int
    baselines_mm: tuple[float, float]
    source: str = ""

    def __post_init__(self) -> None:
        if not (self.fx_px > 0 and self.width_px > 0):
            raise DatasetError(f"rig geometry ({self.source or 'given'}): focal length {self.fx_px} px and width {self.width_px} px must be > 0")
        if len(self.baselines_mm) != 2 or not all(b > 0 and math.isfinite(b) for b in self.baselines_mm):
            raise DatasetError(f"rig geometry ({self.source or 'given'}): baselines {self.baselines_mm} mm must be two numbers > 0 (small, wide)")

    @property
    def small_mm(self) -> float:
        return float(self.baselines_mm[0])

    @property
    def wide_mm(self) -> float:
        return float(self.baselines_mm[1])

    def fx_at(self, width_px: int) -> float:
        """The focal length in px at another image width (resizing scales f with the width)."""
        return self.fx_px * width_px / self.width_px

    def to_dict(self) -> dict[str, Any]:
        return {"fx_px": self.fx_px, "width_px": self.width_px, "baselines_mm": list(self.baselines_mm), "source": self.source}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> RigGeometry:
        try:
            return cls(float(d["fx_px"]), int(d["width_px"]), (float(d["baselines_mm"][0]), float(d["baselines_mm"][1])), str(d.get("source", "")))
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise DatasetError(f"rig geometry dict {dict(d)!r} lacks fx_px, width_px or baselines_mm ({exc})") from None

    def with_overrides(self, fx_px: float | None = None, width_px: int | None = None, baselines_mm: Sequence[float] | None = None) -> RigGeometry:
        kw: dict[str, Any] = {}
        if fx_px is not None:
            kw["fx_px"] = float(fx_px)
        if width_px is not None:
            kw["width_px"] = int(width_px)
        if baselines_mm is not None:
            kw["baselines_mm"] = (float(baselines_mm[0]), float(baselines_mm[1]))
        return replace(self, **kw, source=(self.source + " + overrides") if kw else self.source)


@dataclass(frozen=True)
class RigInfo:
    """What the rig tells training, evaluation and prediction (from :func:`parse_rig`).

    baselines_mm: (small, wide) = (R1, R2) baselines in mm, or None when unknown;
    K_rect: 3x3 rectified intrinsics (px, at ``rect_size``) or None; rect_size: (w, h) px or None;
    source: where the baselines came from ("rig.json", "session.json plan", "none");
    fx_px: the focal length (px, at ``rect_size``) when only that is known (a checkpoint's
    ``focal_px`` without ``K_rect``); ignored when ``K_rect`` is given.
    """

    baselines_mm: tuple[float, float] | None
    K_rect: tuple[tuple[float, float, float], ...] | None
    rect_size: tuple[int, int] | None
    source: str
    fx_px: float | None = None

    @property
    def baseline_ratio(self) -> float | None:
        """wide / small, or None."""
        if self.baselines_mm is None:
            return None
        return self.baselines_mm[1] / self.baselines_mm[0]

    @property
    def focal_px(self) -> float | None:
        """fx of K_rect at ``rect_size`` (else ``fx_px``), or None."""
        return float(self.K_rect[0][0]) if self.K_rect is not None else self.fx_px

    def geometry(self, source: str = "rig.json", width_hint: int | None = None) -> RigGeometry | None:
        """The :class:`RigGeometry` (focal length at ``rect_size``'s width, else at ``width_hint``),
        or None when the focal length, the width or the baselines are unknown."""
        width = self.rect_size[0] if self.rect_size is not None else width_hint
        if self.focal_px is None or width is None or self.baselines_mm is None:
            return None
        src = source if self.source == "rig.json" else f"{source} (baselines from {self.source})"
        return RigGeometry(float(self.focal_px), int(width), self.baselines_mm, src)

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (checkpoint-safe); :func:`parse_rig` reads it back to the same figures."""
        return {
            "baselines_mm": None if self.baselines_mm is None else list(self.baselines_mm),
            "K_rect": None if self.K_rect is None else [list(r) for r in self.K_rect],
            "rect_size": None if self.rect_size is None else list(self.rect_size),
            "focal_px": self.focal_px,
            "source": self.source,
        }


# ----------------------------------------------------------------------------------- the reader

def _number(v: Any) -> float | None:
    """A finite number, or the "value" (also "mm", "mean", "baseline_mm") of a dict; else None."""
    if isinstance(v, Mapping):
        for key in ("value", "mm", "mean", "baseline_mm", "value_mm"):
            if key in v:
                return _number(v[key])
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    f = float(v)
    return f if math.isfinite(f) else None


def _check_order(small: float, wide: float, what: str, source: str) -> tuple[float, float]:
    if small > wide:
        raise DatasetError(
            f"{source}: {what} gives R1 a {small:g} mm baseline, wider than R2's {wide:g} mm; mbrig's views are "
            "R1 small and R2 wide: capture with the positions in that order (e.g. --positions 0,2,10)")
    return small, wide


def _baselines(v: Any, source: str) -> tuple[float, float] | None:
    """(R1, R2) baselines in mm from ``baselines_mm``, or None when absent or unusable.

    Accepts [b1, b2, ...] (R1, R2 are the first two; a leading 0 for L is dropped), entries as
    numbers or {"value": mm, "sigma": ...}, {"values": [...]}, or a dict with R1/R2, small/wide
    or "1"/"2". Signs are dropped (a stage moving towards negative positions).
    """
    if v is None:
        return None
    if isinstance(v, Mapping):
        pair = next(((v[a], v[b]) for a, b in _PAIR_KEYS if a in v and b in v), None)
        if pair is None:
            inner = v.get("values", v.get("value"))
            return _baselines(inner, source) if isinstance(inner, (list, tuple)) else None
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
    if len(nums) > 2:
        log.debug("%s: %d baselines; R1 and R2 are the first two", source, len(nums))
    return _check_order(abs(float(nums[0])), abs(float(nums[1])), "baselines_mm", source)  # type: ignore[arg-type]


def _plan_baselines(session: Mapping[str, Any], source: str) -> tuple[float, float] | None:
    """(R1, R2) baselines from a session.json capture plan ``positions_mm`` (L first), or None."""
    positions = session.get("positions_mm")
    plan = session.get("plan")
    if positions is None and isinstance(plan, Mapping):
        positions = plan.get("positions_mm")
    if not isinstance(positions, (list, tuple)) or len(positions) < 3:
        return None
    p = [_number(x) for x in positions[:3]]
    if any(x is None for x in p):
        return None
    b1, b2 = abs(p[1] - p[0]), abs(p[2] - p[0])  # type: ignore[operator]
    if b1 == 0.0 or b2 == 0.0:
        return None
    return _check_order(b1, b2, f"the capture plan {list(positions)} mm of session.json", source)


def _k_rect(d: Mapping[str, Any]) -> tuple[tuple[float, float, float], ...] | None:
    raw = next((d[k] for k in _K_KEYS if d.get(k) is not None), None)
    if raw is None:
        return None
    try:
        arr = np.asarray(raw, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    if arr.shape in ((9,), (12,)):
        arr = arr.reshape(3, -1)
    if arr.shape not in ((3, 3), (3, 4)):
        return None
    arr = arr[:, :3]  # P_rect: [K | t]
    if not (np.isfinite(arr).all() and arr[0, 0] > 0):
        return None
    return tuple(tuple(float(x) for x in row) for row in arr)


def _size(d: Mapping[str, Any]) -> tuple[int, int] | None:
    for key in _SIZE_KEYS:
        s = d.get(key)
        if s is None:
            continue
        if (isinstance(s, (list, tuple)) and len(s) == 2
                and all(isinstance(x, (int, float)) and not isinstance(x, bool) and x > 0 for x in s)):
            return int(s[0]), int(s[1])
        return None  # the first spelling present decides
    return None


def parse_rig(rig: Mapping[str, Any] | None, session: Mapping[str, Any] | None = None,
              source: str = "rig.json") -> RigInfo:
    """Baselines and rectified intrinsics from a rig dict (rig.json, or a checkpoint's ``rig``).

    Baselines: ``baselines_mm`` (see :func:`_baselines`); else the capture plan ``positions_mm``
    of ``session`` (a session.json dict), with a warning. Focal length: ``K_rect`` (3x3, flat 9,
    or 3x4 ``P_rect``; also spelled ``K_new``), else ``focal_px``; a nested ``rectified`` dict is
    looked into when the top level has neither. Width: ``rect_size`` [w, h] (else ``size``).
    Unknown parts are None; only a rig that contradicts the R1-small, R2-wide contract raises
    :class:`DatasetError`. ``source`` names the file in messages.
    """
    rig = rig if isinstance(rig, Mapping) else {}
    intr: Mapping[str, Any] = rig
    nested = rig.get("rectified")
    if _k_rect(rig) is None and rig.get("focal_px") is None and isinstance(nested, Mapping):
        intr = nested
    K = _k_rect(intr)
    fx = None
    if K is None:
        fx = _number(intr.get("focal_px"))
        fx = fx if fx is not None and fx > 0 else None
    size = _size(intr)
    baselines = _baselines(rig.get("baselines_mm"), source)
    origin = "rig.json" if baselines is not None else "none"
    if baselines is None and isinstance(session, Mapping):
        baselines = _plan_baselines(session, source)
        if baselines is not None:
            origin = "session.json plan"
            if source not in _PLAN_WARNED:
                _PLAN_WARNED.add(source)
                log.warning("%s has no measured baselines_mm: using the commanded positions of session.json, "
                            "%g and %g mm (run `mbrig calibrate stage` for measured ones)", source, *baselines)
    return RigInfo(baselines, K, size, origin, fx)


def geometry_from_rig_dict(d: Mapping[str, Any], source: str = "rig.json", session: Mapping[str, Any] | None = None) -> RigGeometry | None:
    """The :class:`RigGeometry` of a rig dict (and optionally session.json for the baselines), or
    None when the focal length, width or baselines are missing: :func:`parse_rig`, then
    :meth:`RigInfo.geometry`."""
    return parse_rig(d, session, source).geometry(source)


def baseline_mm_for_model(geometry: RigGeometry, kind: str, pair: str = "wide") -> float:
    """The baseline (mm) a model's inference disparity belongs to: wide for multi, else its pair's."""
    if kind == "single" and pair == "small":
        return geometry.small_mm
    return geometry.wide_mm
