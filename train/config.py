"""Frozen configurations of the networks and of the losses.

:class:`ModelConfig` says which network to build (the paper's three-decoder ``multi`` model or
the Monodepth-style ``single`` stereo baseline on one pair), with which encoder, and the
disparity ranges of the sigmoid heads (as fractions of the image width). :class:`LossConfig`
holds the loss weights. Both round-trip through plain dicts (``to_dict`` / ``from_dict``) so
they can live in checkpoints (``torch.load(weights_only=True)`` accepts dicts of str/float/int)
and JSON run files, through the one config reader and writer of the training package,
:func:`config_from_dict` and :func:`config_to_dict` (also used by
:class:`~mbrig.train.train_config.TrainConfig` and its parts).

Defaults follow the official code of Imran et al. (saadi297/MultiBaselineDepth): decoder 1's
disparity is ``0.08 * sigmoid``, decoders 2 and 3 ``0.3 * sigmoid``; SSIM weight 0.85;
smoothness weight 0.1; 4 scales; occlusion threshold 1 full-resolution pixel. The code's
baseline ratio default 5.4 was for 10 cm / 54 cm; this rig's 2 mm / 10 mm gives 5.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, fields
from typing import Any, ClassVar, TypeVar

from mbrig.errors import UsageError
from mbrig.train.errors import TrainError

__all__ = [
    "ConfigError",
    "ModelConfig",
    "LossConfig",
    "MODEL_KINDS",
    "PAIRS",
    "ENCODERS",
    "input_multiple",
    "DictConfig",
    "config_from_dict",
    "config_to_dict",
]

log = logging.getLogger(__name__)

_C = TypeVar("_C")

MODEL_KINDS: tuple[str, ...] = ("multi", "single", "supervised")
PAIRS: tuple[str, ...] = ("small", "wide")
ENCODERS: tuple[str, ...] = ("vgg", "resnet18")

# Input sides must be divisible by this (the encoder's total stride).
_INPUT_MULTIPLE = {"vgg": 128, "resnet18": 32}


class ConfigError(TrainError, UsageError, ValueError):
    """A model or loss setting out of range, or a config dict with unknown or bad keys.

    In the training package's family (:class:`~mbrig.train.errors.TrainError`), a user's
    mistake (:class:`~mbrig.errors.UsageError`), and a ``ValueError`` for library callers."""


def input_multiple(encoder: str) -> int:
    """The number that input height and width must be divisible by for ``encoder``."""
    if encoder not in _INPUT_MULTIPLE:
        raise ConfigError(f"encoder {encoder!r} is unknown; use one of {', '.join(ENCODERS)}")
    return _INPUT_MULTIPLE[encoder]


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        return f.default_factory()  # type: ignore[misc]
    return dataclasses.MISSING


def _checked(value: Any, default: Any, name: str, what: str) -> Any:
    """``value`` for a field whose default is ``default``, of the default's kind (or an error)."""
    if dataclasses.is_dataclass(default):
        return config_from_dict(type(default), value)
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"{what} key {name!r} must be true or false, got {value!r}")
    elif isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{what} key {name!r} must be a number, got {value!r}")
        value = float(value)
    elif isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{what} key {name!r} must be an integer, got {value!r}")
    elif isinstance(default, str):
        if not isinstance(value, str):
            raise ConfigError(f"{what} key {name!r} must be a string, got {value!r}")
    elif isinstance(default, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{what} key {name!r} must be a list of {len(default)} values, got {value!r}")
        value = tuple(value)
    return value


def config_from_dict(cls: type[_C], data: Any) -> _C:
    """The one reader of config dicts: ``cls`` (a frozen config dataclass, nested ones included)
    from the plain dict :func:`config_to_dict` writes. Missing keys take the defaults; an unknown
    key or a value of the wrong kind is a :class:`ConfigError`; lists become tuples."""
    what = getattr(cls, "CONFIG_NAME", cls.__name__)
    if not isinstance(data, dict):
        raise ConfigError(f"{what} must be a dict of settings, got {type(data).__name__}")
    retired = getattr(cls, "RETIRED_KEYS", {})
    for name in sorted(set(data) & set(retired)):
        log.debug("%s: key %r of an older mbrig ignored: %s", what, name, retired[name])
    data = {k: v for k, v in data.items() if k not in retired}
    known = {f.name: f for f in fields(cls) if f.init}
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ConfigError(
            f"{what} has unknown key(s) {', '.join(map(repr, unknown))} (written by a newer mbrig?); "
            f"known keys are {', '.join(known)}"
        )
    kwargs = {name: _checked(value, _default(known[name]), name, what) for name, value in data.items()}
    return cls(**kwargs)


def _plain(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _plain(getattr(obj, f.name)) for f in fields(obj)}
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    return obj


def config_to_dict(config: Any) -> dict[str, Any]:
    """A config dataclass (nested ones included) as a plain dict of str, int, float, bool and
    lists, for JSON and ``torch.load(weights_only=True)``; :func:`config_from_dict` reads it."""
    return _plain(config)


class DictConfig:
    """Mixin of the frozen config dataclasses: ``to_dict`` / ``from_dict`` through the one reader
    and writer (:func:`config_to_dict`, :func:`config_from_dict`). CONFIG_NAME names it in errors."""

    CONFIG_NAME: ClassVar[str] = "config"
    #: keys that older versions wrote and that no longer change anything: {key: why}; the reader
    #: drops them (a log line at debug level) so that old checkpoints and run folders still load
    RETIRED_KEYS: ClassVar[dict[str, str]] = {}

    def to_dict(self) -> dict[str, Any]:
        """Plain dict of the settings (:func:`config_to_dict`)."""
        return config_to_dict(self)

    @classmethod
    def from_dict(cls: type[_C], data: dict[str, Any]) -> _C:
        """Inverse of :meth:`to_dict`; missing keys take defaults, unknown keys are an error."""
        return config_from_dict(cls, data)


@dataclass(frozen=True)
class ModelConfig(DictConfig):
    """Which network to build.

    kind: ``"multi"`` (three decoders on a shared encoder, the paper), ``"single"``
        (Monodepth-style stereo: one decoder with left and right disparities, one pair) or
        ``"supervised"`` (the single network with pair wide, trained on the ground-truth
        disparity instead of the photometric loss: the oracle reference, :mod:`mbrig.train.supervised`).
    pair: for ``single`` only: ``"small"`` trains on (L, R1), ``"wide"`` on (L, R2).
    encoder: ``"vgg"`` (Monodepth's VGG, input sides divisible by 128) or ``"resnet18"``
        (sides divisible by 32).
    baseline_ratio: r = wide baseline / small baseline, used by the multi model's L_da term
        (r * d_s is the wide-pair disparity predicted from the small pair). 5.0 for 2 mm / 10 mm.
    max_disp_small: the small-pair heads' range, d = max * sigmoid (fraction of image width).
    max_disp_wide: the wide-pair heads' range (decoders 2 and 3, and single with pair wide).
    wide_disp_at_1m: ``fx_px * B_wide / width_px`` (B in m): the wide pair's disparity (fraction of
        width) of a point 1 m away; the supervised kind's target is ``wide_disp_at_1m / depth_m``.
        Set from the rig by :func:`mbrig.train.config_for_data.config_for_data` for that kind; 0 = unset.
    """

    CONFIG_NAME: ClassVar[str] = "model config"

    kind: str = "multi"
    pair: str = "wide"
    encoder: str = "vgg"
    baseline_ratio: float = 5.0
    max_disp_small: float = 0.08
    max_disp_wide: float = 0.3
    wide_disp_at_1m: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in MODEL_KINDS:
            raise ConfigError(f"model kind {self.kind!r} is unknown; use multi, single or supervised")
        if self.kind == "supervised" and self.pair != "wide":
            raise ConfigError("the supervised model predicts the wide pair's disparity: use pair wide")
        if not (self.wide_disp_at_1m >= 0.0):
            raise ConfigError(f"wide_disp_at_1m {self.wide_disp_at_1m!r} must be >= 0")
        if self.pair not in PAIRS:
            raise ConfigError(f"pair {self.pair!r} is unknown; use small or wide")
        input_multiple(self.encoder)  # raises for an unknown encoder
        if not (self.baseline_ratio > 0.0):
            raise ConfigError(
                f"baseline_ratio {self.baseline_ratio!r} must be > 0 (wide / small baseline)"
            )
        for name in ("max_disp_small", "max_disp_wide"):
            value = getattr(self, name)
            if not (0.0 < value <= 1.0):
                raise ConfigError(f"{name} {value!r} must be in (0, 1] (a fraction of width)")

    @property
    def input_multiple(self) -> int:
        """Input height and width must be divisible by this."""
        return input_multiple(self.encoder)

    @property
    def single_max_disp(self) -> float:
        """The single model's head range: that of its pair."""
        return self.max_disp_small if self.pair == "small" else self.max_disp_wide

    @property
    def single_right_key(self) -> str:
        """The batch key of the single model's right view: R1 (small) or R2 (wide)."""
        return "R1" if self.pair == "small" else "R2"




@dataclass(frozen=True)
class LossConfig(DictConfig):
    """Loss weights.

    ssim_weight: alpha in L_a = alpha (1 - SSIM) / 2 + (1 - alpha) |I - I'| (0.85).
    smooth_weight: weight of the edge-aware disparity smoothness (0.1).
    num_scales: scales of the pyramid the losses are summed over (1 to 4; the network always
        predicts 4).
    occlusion_threshold_px: a pixel is occluded (M = 1) where the left-right disparities of
        decoder 2 disagree by more than this many full-resolution pixels (1.0).
    lr_weight: weight of Monodepth's left-right disparity consistency term, used by the single
        model only (Monodepth's default 1.0; the official multi code has no such term).
    smooth_y: also penalise vertical disparity gradients. Off by default because Monodepth's
        and the multi-baseline code's smoothness takes only the first 4 entries of the list
        [x-terms..., y-terms...], i.e. horizontal gradients only.
    """

    CONFIG_NAME: ClassVar[str] = "loss config"

    ssim_weight: float = 0.85
    smooth_weight: float = 0.1
    num_scales: int = 4
    occlusion_threshold_px: float = 1.0
    lr_weight: float = 1.0
    smooth_y: bool = False

    def __post_init__(self) -> None:
        if not (0.0 <= self.ssim_weight <= 1.0):
            raise ConfigError(f"ssim_weight {self.ssim_weight!r} must be in [0, 1]")
        if not (self.smooth_weight >= 0.0):
            raise ConfigError(f"smooth_weight {self.smooth_weight!r} must be >= 0")
        if not (1 <= self.num_scales <= 4):
            raise ConfigError(f"num_scales {self.num_scales!r} must be 1, 2, 3 or 4")
        if not (self.occlusion_threshold_px > 0.0):
            raise ConfigError(
                f"occlusion_threshold_px {self.occlusion_threshold_px!r} must be > 0"
            )
        if not (self.lr_weight >= 0.0):
            raise ConfigError(f"lr_weight {self.lr_weight!r} must be >= 0")
