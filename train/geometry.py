"""The camera-and-rig geometry of training, evaluation and prediction: :class:`RigGeometry`
(focal length, width, baselines; depth <-> disparity, rescaling, head ranges) and :class:`RigInfo`
(what a session's rig says, parts possibly unknown).

The rig.json format is read by :mod:`mbrig.formats.rigfile` alone (:func:`~mbrig.formats.rigfile.rig_from_dict`,
with :func:`~mbrig.formats.rigfile.migrate_rig_dict` for files without ``"format"``: the older
training sets, hand-written rig dicts and a checkpoint's ``rig`` entry). Here
:func:`rig_info_from_rig` converts its :class:`~mbrig.formats.rigfile.Rig` into a :class:`RigInfo`;
:func:`parse_rig` and :func:`geometry_from_rig_dict` are that conversion of a rig dict, optionally
with a session.json capture plan ``positions_mm`` (L first) for the baselines when the rig has none
(commanded, not measured: a warning says so). :func:`mbrig.train.data.read_rig_info` (a session
folder), prediction's ``--calib rig.json``, a checkpoint's stored rig and
:func:`mbrig.train.evaluate.session_geometry` all go through it, so one rig.json gives the same
baselines and focal length in training, evaluation, prediction and export.

Baselines are those of the views the rectification writes as R1 and R2 (the first two after L),
in that order; mbrig's data contract is R1 small, R2 wide, and a rig that says otherwise is an
error rather than a silent swap. The baseline that converts a model's output is the one its
disparity belongs to: the wide one for the multi model (decoder 3 predicts the wide pair's
disparity, as the paper converts it) and for ``single`` with pair wide; the small one for
``single`` with pair small (:func:`pair_for_model`).

Disparity is a fraction of the image width throughout (what the networks output):
``depth_m = fx_px * B_m / (disp_frac * width_px)``. The one clamping rule
(:func:`depth_from_disparity`): where the disparity is not finite or not > 0, or the depth
exceeds ``max_depth_m``, the depth is ``max_depth_m``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from mbrig.formats.errors import RigFileError
from mbrig.formats.rigfile import RIG_FILE, Rig, rig_from_dict
from mbrig.train.errors import DatasetError

__all__ = [
    "MAX_DEPTH_M",
    "RigInfo",
    "RigGeometry",
    "depth_from_disparity",
    "disparity_from_depth",
    "rig_info_from_rig",
    "parse_rig",
    "geometry_from_rig_dict",
    "pair_for_model",
    "baseline_mm_for_model",
]

log = logging.getLogger(__name__)

#: Depth (m) given to a disparity that is not > 0 and the cap of every converted depth.
MAX_DEPTH_M = 1e4
#: The official code's head ranges (fractions of the width), the cap of :meth:`RigGeometry.head_ranges`.
OFFICIAL_MAX_DISP = (0.08, 0.3)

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

    def at_width(self, width_px: int) -> RigGeometry:
        """This geometry for images resized to ``width_px`` (fx rescaled; itself when the width is the same)."""
        if int(width_px) == self.width_px:
            return self
        return replace(self, fx_px=self.fx_at(int(width_px)), width_px=int(width_px))

    def baseline_mm(self, pair: str) -> float:
        """The baseline (mm) of ``pair``: "small" (L-R1) or "wide" (L-R2)."""
        if pair not in ("small", "wide"):
            raise DatasetError(f"pair {pair!r}: use small or wide")
        return self.small_mm if pair == "small" else self.wide_mm

    def depth(self, disp_frac: Any, pair: str = "wide", max_depth_m: float = MAX_DEPTH_M) -> np.ndarray:
        """Depth (m, float32, the shape of ``disp_frac``) from disparity as a fraction of width of
        images at ``width_px``, for ``pair``'s baseline; clamped as :func:`depth_from_disparity`."""
        return depth_from_disparity(disp_frac, fx_px=self.fx_px, width_px=self.width_px,
                                    baseline_m=self.baseline_mm(pair) / 1000.0, max_depth_m=max_depth_m).astype(np.float32)

    def disparity(self, depth_m: Any, pair: str = "wide") -> np.ndarray:
        """Disparity (fraction of width, float64, the shape of ``depth_m``) of depths in m for
        ``pair``; 0 where the depth is not finite or not > 0 (:func:`disparity_from_depth`)."""
        return disparity_from_depth(depth_m, fx_px=self.fx_px, width_px=self.width_px,
                                    baseline_m=self.baseline_mm(pair) / 1000.0)

    def head_ranges(self, near_m: float, margin: float = 2.0) -> tuple[float, float]:
        """Disparity head ranges (small, wide) as fractions of the width for a nearest depth ``near_m`` (m).

        Each is ``margin`` times the disparity of a point at ``near_m``:
        ``margin * (fx / width) * baseline / near_m``. Where one passes the official 0.08 or 0.3,
        both are scaled down by the same factor, so the wide one stays the baseline ratio r times
        the small one (``r * small == wide``, which the multi model's distillation term assumes).
        """
        f_frac = self.fx_px / self.width_px
        small, wide = (margin * f_frac * b / 1000.0 / near_m for b in self.baselines_mm)
        scale = min(1.0, OFFICIAL_MAX_DISP[0] / small, OFFICIAL_MAX_DISP[1] / wide)
        return small * scale, wide * scale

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
    """Training's view of a :class:`~mbrig.formats.rigfile.Rig` (from :func:`rig_info_from_rig`):
    ``rig``, the parts of the rig that training, evaluation and prediction read, and where its
    baselines came from.

    ``rig`` holds ``baselines_mm`` (R1, R2) in mm (checked: R1 small, R2 wide) or None when
    unknown, ``K_rect`` (3x3 px at ``rect_size``) or None, ``rect_size`` (w, h) px or None, and
    ``focal_px`` (px at ``rect_size``) where only that is known (a checkpoint's ``focal_px``
    without ``K_rect``; ignored when ``K_rect`` is given). ``source``: where the baselines came
    from ("rig.json", "session.json plan", "none", an imported set's steps). ``ratio``: the
    baseline ratio (wide / small) where the baselines in mm are unknown (an imported set's steps,
    :mod:`mbrig.formats.import_record`); ignored when the baselines are known.
    """

    rig: Rig
    source: str = "none"
    ratio: float | None = None

    @classmethod
    def of(cls, baselines_mm: Sequence[float] | None = None, K_rect: Any = None, rect_size: Sequence[int] | None = None,
           source: str = "none", fx_px: float | None = None, ratio: float | None = None) -> RigInfo:
        """The view of a rig holding just these parts (``K_rect`` 3x3 px, ``rect_size`` (w, h) px)."""
        K = None if K_rect is None else np.asarray(K_rect, dtype=np.float64).reshape(3, 3).tolist()
        rig = Rig(baselines_mm=None if baselines_mm is None else [float(b) for b in baselines_mm], K_rect=K,
                  rect_size=None if rect_size is None else (int(rect_size[0]), int(rect_size[1])),
                  focal_px=None if fx_px is None or K is not None else float(fx_px))
        return cls(rig, source, ratio)

    @property
    def baselines_mm(self) -> tuple[float, float] | None:
        """(small, wide) = (R1, R2) baselines in mm, or None."""
        b = self.rig.baselines_mm
        return None if b is None else (float(b[0]), float(b[1]))

    @property
    def K_rect(self) -> tuple[tuple[float, float, float], ...] | None:
        """The rectified intrinsics (3x3 px, at ``rect_size``) as nested tuples, or None."""
        K = self.rig.K_rect
        return None if K is None else tuple(tuple(float(x) for x in row) for row in K)

    @property
    def rect_size(self) -> tuple[int, int] | None:
        return self.rig.rect_size

    @property
    def fx_px(self) -> float | None:
        """The focal length known without ``K_rect`` (a checkpoint's ``focal_px``), or None."""
        return self.rig.focal_px

    @property
    def baseline_ratio(self) -> float | None:
        """wide / small (of ``baselines_mm``, else ``ratio``), or None."""
        if self.baselines_mm is None:
            return self.ratio
        return self.baselines_mm[1] / self.baselines_mm[0]

    @property
    def focal_px(self) -> float | None:
        """fx of K_rect at ``rect_size`` (else ``fx_px``), or None."""
        return float(self.rig.K_rect[0][0]) if self.rig.K_rect is not None else self.fx_px

    def with_overrides(self, fx_px: float | None = None, baselines_mm: Sequence[float] | None = None) -> RigInfo:
        """This view with the focal length (px at ``rect_size``; ``K_rect`` dropped) and/or the (small, wide)
        baselines in mm given in place of the rig's (``--focal-px``, ``--baselines-mm``)."""
        rig = self.rig
        if fx_px is not None:
            rig = replace(rig, K_rect=None, focal_px=float(fx_px))
        if baselines_mm is not None:
            rig = replace(rig, baselines_mm=[float(baselines_mm[0]), float(baselines_mm[1])])
        return replace(self, rig=rig)

    def geometry(self, source: str = RIG_FILE, width_hint: int | None = None) -> RigGeometry | None:
        """The :class:`RigGeometry` (focal length at ``rect_size``'s width, else at ``width_hint``),
        or None when the focal length, the width or the baselines are unknown."""
        width = self.rect_size[0] if self.rect_size is not None else width_hint
        if self.focal_px is None or width is None or self.baselines_mm is None:
            return None
        src = source if self.source == RIG_FILE else f"{source} (baselines from {self.source})"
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


# ------------------------------------------------------------------------------ conversions

def _check_camera(fx_px: float, width_px: int, baseline_m: float) -> None:
    if not (fx_px > 0 and width_px > 0 and baseline_m > 0):
        raise DatasetError(f"disparity <-> depth needs fx_px > 0, width_px > 0 and baseline_m > 0 (got {fx_px}, "
                           f"{width_px}, {baseline_m})")


def depth_from_disparity(disp_frac: Any, *, fx_px: float, width_px: int, baseline_m: float,
                         max_depth_m: float = MAX_DEPTH_M) -> np.ndarray:
    """Depth (m, float64, the shape of ``disp_frac``) from disparity as a fraction of width: the one
    conversion (keyword arguments, so that the focal length, width and baseline cannot be swapped).

    ``fx_px``: focal length in px at image width ``width_px``; ``baseline_m``: the baseline the
    disparity belongs to. ``depth = fx_px * baseline_m / (disp_frac * width_px)``; the one clamping
    rule: where the disparity is not finite or not > 0, or the depth exceeds ``max_depth_m``, the
    depth is ``max_depth_m``.
    """
    _check_camera(fx_px, width_px, baseline_m)
    d = np.asarray(disp_frac.detach().cpu().numpy() if hasattr(disp_frac, "detach") else disp_frac, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = fx_px * baseline_m / (d * width_px)
    z[~np.isfinite(z) | ~np.isfinite(d) | (d <= 0)] = max_depth_m
    return np.minimum(z, max_depth_m)


def disparity_from_depth(depth_m: Any, *, fx_px: float, width_px: int, baseline_m: float) -> np.ndarray:
    """Inverse of :func:`depth_from_disparity`: disparity (fraction of width, float64) of depths in
    m; 0 where the depth is not finite or not > 0."""
    _check_camera(fx_px, width_px, baseline_m)
    z = np.asarray(depth_m.detach().cpu().numpy() if hasattr(depth_m, "detach") else depth_m, dtype=np.float64)
    out = np.zeros_like(z)
    ok = np.isfinite(z) & (z > 0)
    out[ok] = fx_px * baseline_m / (z[ok] * width_px)
    return out


def _check_order(small: float, wide: float, what: str, source: str) -> tuple[float, float]:
    if small > wide:
        raise DatasetError(
            f"{source}: {what} gives R1 a {small:g} mm baseline, wider than R2's {wide:g} mm; mbrig's views are "
            "R1 small and R2 wide: capture with the positions in that order (e.g. --positions 0,2,10)")
    return small, wide


def _finite(v: Any) -> float | None:
    """A finite int or float as float, else None (bool and other types too)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    f = float(v)
    return f if math.isfinite(f) else None


def _rig_baselines(rig: Rig, source: str) -> tuple[float, float] | None:
    """(R1, R2) baselines in mm: the first two of the rig's per-view ``baselines_mm``, or None."""
    nums = [_finite(b) for b in (rig.baselines_mm or [])]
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
    p = [_finite(x) for x in positions[:3]]
    if any(x is None for x in p):
        return None
    b1, b2 = abs(p[1] - p[0]), abs(p[2] - p[0])  # type: ignore[operator]
    if b1 == 0.0 or b2 == 0.0:
        return None
    return _check_order(b1, b2, f"the capture plan {list(positions)} mm of session.json", source)


def rig_info_from_rig(rig: Rig, session: Mapping[str, Any] | None = None, source: str = RIG_FILE) -> RigInfo:
    """The :class:`RigInfo` of a formats :class:`~mbrig.formats.rigfile.Rig`.

    Baselines: the rig's first two ``baselines_mm``; else the capture plan ``positions_mm`` of
    ``session`` (a session.json dict), with a warning. Focal length: ``K_rect`` (3x3 px), else the
    migrated ``focal_px``. Width: ``rect_size`` [w, h] (a current-format rig without one: ``size``).
    Only a rig that contradicts the R1-small, R2-wide contract raises :class:`DatasetError`.
    """
    K = None if rig.K_rect is None else tuple(tuple(float(x) for x in row) for row in np.asarray(rig.K_rect, dtype=np.float64).reshape(3, 3))
    size = rig.rect_size if rig.rect_size is not None or rig.version == 0 else rig.size
    size = None if size is None else (int(size[0]), int(size[1]))
    baselines = _rig_baselines(rig, source)
    origin = RIG_FILE if baselines is not None else "none"
    if baselines is None and isinstance(session, Mapping):
        baselines = _plan_baselines(session, source)
        if baselines is not None:
            origin = "session.json plan"
            if source not in _PLAN_WARNED:
                _PLAN_WARNED.add(source)
                log.warning("%s has no measured baselines_mm: using the commanded positions of session.json, "
                            "%g and %g mm (run `mbrig calibrate stage` for measured ones)", source, *baselines)
    fx = float(rig.focal_px) if K is None and rig.focal_px is not None else None
    return RigInfo.of(baselines, K, size, origin, fx)


def parse_rig(rig: Mapping[str, Any] | None, session: Mapping[str, Any] | None = None,
              source: str = RIG_FILE) -> RigInfo:
    """:func:`rig_info_from_rig` of a rig dict (rig.json contents, or a checkpoint's ``rig``),
    read by :func:`mbrig.formats.rigfile.rig_from_dict` (raw camera optional); a malformed
    current-format rig raises :class:`DatasetError`. ``source`` names the file in messages."""
    try:
        r = rig_from_dict(dict(rig) if isinstance(rig, Mapping) else {}, source, require_camera=False)
    except RigFileError as exc:
        raise DatasetError(str(exc)) from None
    return rig_info_from_rig(r, session, source)


def geometry_from_rig_dict(d: Mapping[str, Any], source: str = RIG_FILE, session: Mapping[str, Any] | None = None) -> RigGeometry | None:
    """The :class:`RigGeometry` of a rig dict (and optionally session.json for the baselines), or
    None when the focal length, width or baselines are missing: :func:`parse_rig`, then
    :meth:`RigInfo.geometry`."""
    return parse_rig(d, session, source).geometry(source)


def pair_for_model(kind: str, pair: str = "wide") -> str:
    """The pair a model's inference disparity belongs to: "small" for single with pair small, else "wide"."""
    return "small" if kind == "single" and pair == "small" else "wide"


def baseline_mm_for_model(geometry: RigGeometry, kind: str, pair: str = "wide") -> float:
    """The baseline (mm) a model's inference disparity belongs to: wide for multi, else its pair's."""
    return geometry.baseline_mm(pair_for_model(kind, pair))
