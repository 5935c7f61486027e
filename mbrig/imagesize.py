"""One image-size type, :class:`ImageSize` (height, width) in px, with the one parser of ``"HxW"``
strings and the one "divisible by the encoder's multiple" check.

An ``ImageSize`` is a tuple ``(height, width)`` (it unpacks as ``h, w`` and compares equal to a
plain ``(h, w)`` tuple). On disk sizes keep their own order: rig.json's ``size`` / ``rect_size``
and a checkpoint's ``train_size`` are ``[w, h]`` (:meth:`ImageSize.from_wh`, :meth:`ImageSize.wh`);
``--size`` and ``DataConfig`` are (H, W).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

__all__ = ["ImageSize", "parse_image_size"]


class ImageSize(NamedTuple):
    """An image size: ``height`` and ``width`` in px (both > 0 when made by :meth:`parse` or :meth:`of`)."""

    height: int
    width: int

    @classmethod
    def of(cls, height: int, width: int) -> ImageSize:
        """(height, width) as ints; ValueError unless both are > 0."""
        h, w = int(height), int(width)
        if h <= 0 or w <= 0:
            raise ValueError(f"image size {h}x{w}: both sides must be > 0")
        return cls(h, w)

    @classmethod
    def parse(cls, text: str) -> ImageSize:
        """``"256x512"`` (HxW, case-insensitive ``x``) -> ImageSize(256, 512); ValueError when malformed or <= 0."""
        try:
            h, w = str(text).lower().split("x")
            return cls.of(int(h), int(w))
        except ValueError:
            raise ValueError(f"{text!r}: give HxW in px (both > 0), e.g. 256x512") from None

    @classmethod
    def from_wh(cls, wh: Sequence[int]) -> ImageSize:
        """From an on-disk ``[w, h]`` pair."""
        return cls.of(int(wh[1]), int(wh[0]))

    @property
    def wh(self) -> tuple[int, int]:
        """(width, height): the on-disk ``[w, h]`` order and OpenCV's ``dsize``."""
        return self.width, self.height

    def divisible_by(self, multiple: int) -> bool:
        """Whether both sides are divisible by ``multiple`` (the encoder's total stride: 128 VGG, 32 ResNet-18)."""
        return self.height % multiple == 0 and self.width % multiple == 0

    def rounded_to(self, multiple: int) -> ImageSize:
        """Each side rounded to the nearest multiple of ``multiple`` (at least ``multiple``)."""
        return ImageSize(max(multiple, int(round(self.height / multiple)) * multiple),
                         max(multiple, int(round(self.width / multiple)) * multiple))

    def __str__(self) -> str:
        return f"{self.height}x{self.width}"


def parse_image_size(text: str) -> ImageSize:
    """:meth:`ImageSize.parse` (for ``argparse`` ``type=`` and plain calls)."""
    return ImageSize.parse(text)
