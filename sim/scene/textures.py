"""Textures for the virtual rig: ``skimage.data`` images, procedural noise, checkers and ChArUco
boards, as linear-RGB float32 mip pyramids that the renderer samples with ``cv2.remap``.

Texture coordinates are continuous texel positions of level 0 with OpenCV's pixel-centre
convention (texel ``i`` covers ``[i - 0.5, i + 0.5)``). Level ``k`` is ``cv2.pyrDown`` applied
``k`` times; its texel ``i`` is centred on level-0 texel ``2**k * i`` (pyrDown keeps the even
samples), so a level-0 coordinate ``x`` is ``x / 2**k`` at level ``k``.
Natural images tile without seams: each tile is the image and its mirror images (2x2).
"""

from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np
import skimage.data

from mbrig.sim.scene.model import SceneError, TextureSpec

__all__ = [
    "Texture",
    "get_texture",
    "SKIMAGE_TEXTURES",
    "TEXTURE_GAMMA",
    "charuco_texture_px_per_square",
]

log = logging.getLogger(__name__)

#: Images of ``skimage.data`` that ship with scikit-image (no download).
SKIMAGE_TEXTURES: tuple[str, ...] = (
    "brick",
    "grass",
    "gravel",
    "astronaut",
    "coffee",
    "rocket",
    "chelsea",
    "camera",
    "coins",
    "moon",
    "text",
    "page",
    "hubble_deep_field",
    "immunohistochemistry",
    "cell",
    "clock",
    "colorwheel",
)

#: Textures are stored as sRGB-like 8-bit images and decoded with this gamma.
TEXTURE_GAMMA = 2.2
_TILE_PX = 512
_NOISE_PX = 256
_CHARUCO_PX_PER_SQUARE = 128


def charuco_texture_px_per_square() -> int:
    return _CHARUCO_PX_PER_SQUARE


@dataclass(frozen=True, eq=False)
class Texture:
    """A mip pyramid and how it is laid out.

    ``levels[k]``: HxWx3 float32 linear RGB, or HxW for a grey texture (sampled as one channel,
    three times cheaper) that ``tint`` (linear RGB) colours. ``wrap``: the texture tiles
    (repeats); otherwise it is stretched once over a face (``fit``) and clamps at its border.
    ``size_px``: (width, height) of level 0.
    """

    levels: tuple[np.ndarray, ...]
    wrap: bool
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)

    @property
    def grey(self) -> bool:
        return self.levels[0].ndim == 2

    @property
    def size_px(self) -> tuple[int, int]:
        h, w = self.levels[0].shape[:2]
        return w, h

    def sample(self, x: np.ndarray, y: np.ndarray, lod: np.ndarray | float, trilinear: bool = True) -> np.ndarray:
        """Colours (N, 3) float32 at level-0 texel coordinates ``x, y`` (N,), trilinear in
        ``lod`` (level of detail, log2 of texels per sample; <= 0 means level 0). With
        ``trilinear=False`` each sample reads the nearest level only (half the work; for
        sub-pixel samples that are averaged anyway)."""
        n = x.shape[0]
        if n == 0:
            return np.zeros((n, 3), np.float32)
        if not trilinear:
            lod = np.floor(np.asarray(lod, np.float32) + np.float32(0.5))
        if self.grey:
            g = self._sample_channels(x, y, lod)
            return g[:, None] * np.asarray(self.tint, np.float32)[None, :]
        return self._sample_channels(x, y, lod)

    def _sample_channels(self, x: np.ndarray, y: np.ndarray, lod: np.ndarray | float) -> np.ndarray:
        n = x.shape[0]
        shape = (n,) if self.grey else (n, 3)
        if self.wrap:  # remap wraps by itself, but its fixed-point maps need |coord| < 2**15
            w0, h0 = self.size_px
            if max(-x.min(), x.max()) > 30000.0:
                x = x - np.floor(x * np.float32(1.0 / w0)) * np.float32(w0)
            if max(-y.min(), y.max()) > 30000.0:
                y = y - np.floor(y * np.float32(1.0 / h0)) * np.float32(h0)
        nlev = len(self.levels)
        lod_arr = np.clip(np.asarray(lod, np.float32), 0.0, nlev - 1)
        lod_arr = np.broadcast_to(lod_arr, (n,))
        lo = lod_arr.astype(np.int8)  # floor (lod >= 0)
        lo_min, lo_max = int(lo.min()), int(lo.max())
        if lo_min == lo_max:  # one level (and the next): no sorting
            return self._blend(lo_min, x, y, lod_arr - np.float32(lo_min))
        # group the samples by level with one (radix) sort, sample contiguous runs
        order = np.argsort(lo, kind="stable")
        bounds = np.searchsorted(lo[order], np.arange(lo_min, lo_max + 2))
        xs, ys, fs = x[order], y[order], lod_arr[order] - lo[order]
        sorted_out = np.empty(shape, np.float32)
        for k, (a, b) in zip(range(lo_min, lo_max + 1), zip(bounds[:-1], bounds[1:])):
            if b > a:
                sorted_out[a:b] = self._blend(k, xs[a:b], ys[a:b], fs[a:b])
        out = np.empty(shape, np.float32)
        out[order] = sorted_out
        return out

    def _blend(self, k: int, x: np.ndarray, y: np.ndarray, frac: np.ndarray) -> np.ndarray:
        """(1 - frac) * level k + frac * level k+1 (k+1 skipped where it does not exist or
        frac is zero everywhere)."""
        base = self._sample_level(k, x, y)
        if k + 1 >= len(self.levels) or not np.any(frac > 1e-3):
            return base
        up = self._sample_level(k + 1, x, y)
        f = frac.astype(np.float32)
        return base + (f if self.grey else f[:, None]) * (up - base)

    def _sample_level(self, level: int, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        img = self.levels[level]
        h, w = img.shape[:2]
        if level:
            s = np.float32(0.5**level)
            xl, yl = x * s, y * s
        else:
            xl, yl = x, y
        border = cv2.BORDER_WRAP if self.wrap else cv2.BORDER_REPLICATE
        n = x.shape[0]
        cols = 4096
        rows = -(-n // cols)
        pad = rows * cols - n
        if pad:
            xl = np.concatenate([xl, np.zeros(pad, np.float32)])
            yl = np.concatenate([yl, np.zeros(pad, np.float32)])
        xl = np.ascontiguousarray(xl, np.float32)
        yl = np.ascontiguousarray(yl, np.float32)
        out = cv2.remap(img, xl.reshape(rows, cols), yl.reshape(rows, cols), cv2.INTER_LINEAR, borderMode=border)
        return out.reshape(-1)[:n] if img.ndim == 2 else out.reshape(-1, 3)[:n]


def _pyramid(img: np.ndarray) -> tuple[np.ndarray, ...]:
    levels = [np.ascontiguousarray(img, dtype=np.float32)]
    while min(levels[-1].shape[:2]) >= 8:
        levels.append(cv2.pyrDown(levels[-1]))
    return tuple(levels)


def _pyramid_wrap(img: np.ndarray) -> tuple[np.ndarray, ...]:
    """Pyramid of a tiling texture: each level filtered with wrap-around (periodic) borders."""
    levels = [np.ascontiguousarray(img, dtype=np.float32)]
    while min(levels[-1].shape[:2]) >= 8 and all(s % 2 == 0 for s in levels[-1].shape[:2]):
        prev = levels[-1]
        pad = 4
        padded = cv2.copyMakeBorder(prev, pad, pad, pad, pad, cv2.BORDER_WRAP)
        down = cv2.pyrDown(padded)
        levels.append(np.ascontiguousarray(down[pad // 2 : pad // 2 + prev.shape[0] // 2, pad // 2 : pad // 2 + prev.shape[1] // 2]))
    return tuple(levels)


def _gamma_to_linear(img: np.ndarray) -> np.ndarray:
    """``img ** TEXTURE_GAMMA`` for values in [0, 1] (OpenCV's pow: within an ulp of numpy's, and
    several times faster where numpy has no vector pow, as on CPUs without AVX-512)."""
    return cv2.pow(np.ascontiguousarray(img), TEXTURE_GAMMA)


@functools.lru_cache(maxsize=1)
def _u8_to_linear_table() -> np.ndarray:
    """The 256 linear values of 8-bit display values (the same expression, once per value)."""
    table = np.power(np.arange(256, dtype=np.uint8).astype(np.float32) / 255.0, TEXTURE_GAMMA).astype(np.float32)
    table.setflags(write=False)
    return table


def _to_linear(img_u8: np.ndarray) -> np.ndarray:
    """8-bit display values -> linear float32 (grey stays 2-D)."""
    if img_u8.ndim == 3 and img_u8.shape[2] == 4:
        img_u8 = img_u8[:, :, :3]
    return cv2.LUT(np.ascontiguousarray(img_u8, np.uint8), _u8_to_linear_table())


@functools.lru_cache(maxsize=len(SKIMAGE_TEXTURES))
def _skimage_image(name: str) -> np.ndarray:
    """The bundled image ``name`` as uint8 (read-only: cached, as scikit-image decodes it again on
    every call)."""

    if name not in SKIMAGE_TEXTURES:
        raise SceneError(f"texture name {name!r} is not one of the bundled skimage.data images: {', '.join(SKIMAGE_TEXTURES)}")
    img = getattr(skimage.data, name)()
    img = np.asarray(img)
    if img.dtype == bool:
        img = img.astype(np.uint8) * 255
    elif img.dtype != np.uint8:
        img = np.clip(img * 255.0 if img.max() <= 1.0 else img, 0, 255).astype(np.uint8)
    img = np.ascontiguousarray(img)
    img.setflags(write=False)
    return img


@functools.lru_cache(maxsize=16)
def _octave_band(size: int, octave: int) -> np.ndarray:
    """The log-Gaussian band filter (half spectrum, float64) of one noise octave: centre
    frequency 2**(octave+1)/size cycles per texel, half an octave wide."""
    fy = np.fft.fftfreq(size)[:, None]
    fx = np.fft.rfftfreq(size)[None, :]
    fr = np.sqrt(fx * fx + fy * fy)
    f0 = 2.0 ** (octave + 1) / size
    band = np.exp(-0.5 * (np.log2(np.maximum(fr, 1e-9) / f0)) ** 2 / 0.5**2)
    band.setflags(write=False)
    return band


@functools.lru_cache(maxsize=4)
def _half_spectrum_counts(size: int) -> np.ndarray:
    """How often each column of an ``rfft2`` half spectrum stands in the full one (1 for the DC
    column and, for an even size, the Nyquist one; 2 for the others), (1, size // 2 + 1)."""
    counts = np.full((1, size // 2 + 1), 2.0)
    counts[0, 0] = 1.0
    if size % 2 == 0:
        counts[0, -1] = 1.0
    counts.setflags(write=False)
    return counts


def _periodic_noise(rng: np.random.Generator, size: int, octaves: int) -> np.ndarray:
    """Tileable multi-scale noise in [0, 1], (size, size) float32: band-limited white noise
    at ``octaves`` scales (periods size/2 .. size/2**octaves), summed with 1/f weights."""
    spec = np.fft.rfft2(rng.standard_normal((size, size)))
    # Each octave's layer irfft2(spec * band) has mean 0 (the band is 0 at DC) and, by
    # Parseval, std sqrt(sum |spec * band|^2) / size^2 over the full spectrum. So the sum of
    # the normalised, weighted layers is one inverse transform of a mixed filter.
    power = (spec.real**2 + spec.imag**2) * _half_spectrum_counts(size)
    mix = np.zeros(spec.shape, np.float64)
    for o in range(max(1, octaves)):
        band = _octave_band(size, o)
        std = math.sqrt(float(np.sum(power * (band * band)))) / (size * size)
        mix += band * (1.0 / ((std + 1e-12) * (1.0 + 0.35 * o)))
    total = np.fft.irfft2(spec * mix, s=(size, size))
    total = (total - total.mean()) / (total.std() + 1e-12)
    return (0.5 + 0.22 * total).clip(0.0, 1.0).astype(np.float32)


def _noise_texture(seed: int, octaves: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    a = _periodic_noise(rng, _NOISE_PX, octaves)
    b = _periodic_noise(rng, _NOISE_PX, max(1, octaves - 2))
    c0, c1, c2 = (rng.uniform(0.05, 0.95, 3) for _ in range(3))
    t = a[:, :, None]
    img = c0 * (1 - t) + c1 * t
    img = img * (0.75 + 0.5 * b[:, :, None]) * 0.8 + 0.2 * c2 * b[:, :, None]
    return _gamma_to_linear(np.clip(img, 0.0, 1.0)).astype(np.float32)


def _checker_texture(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    n = 64
    yy, xx = np.mgrid[0:n, 0:n]
    sq = ((xx // (n // 2)) + (yy // (n // 2))) % 2
    c0, c1 = rng.uniform(0.05, 0.35, 3), rng.uniform(0.6, 0.95, 3)
    img = np.where(sq[:, :, None] == 0, c0, c1).astype(np.float32)
    return np.power(img, TEXTURE_GAMMA).astype(np.float32)


def _charuco_texture(spec: TextureSpec) -> np.ndarray:
    board = spec.board
    assert board is not None
    ppsq = _CHARUCO_PX_PER_SQUARE
    margin_px = int(round(spec.margin_squares * ppsq / 32.0)) * 32
    grey = board.image(px_per_square=ppsq, margin_px=margin_px)
    img = _to_linear(grey)
    # printed paper is not a perfect white/black
    return (0.02 + 0.86 * img).astype(np.float32)


def _finish(img: np.ndarray, spec: TextureSpec) -> np.ndarray:
    """Contrast; the tint of a colour texture (a grey one keeps it as ``Texture.tint``)."""
    if spec.contrast != 1.0:
        m = img.mean(axis=(0, 1), keepdims=True)
        img = np.clip(m + spec.contrast * (img - m), 0.0, 1.0)
    tint = np.asarray(spec.tint, np.float32)
    if img.ndim == 3 and np.any(tint != 1.0):
        img = np.clip(img * tint, 0.0, 1.0)
    return np.ascontiguousarray(img, dtype=np.float32)


def _tint(img: np.ndarray, spec: TextureSpec) -> tuple[float, float, float]:
    return tuple(float(v) for v in spec.tint) if img.ndim == 2 else (1.0, 1.0, 1.0)  # type: ignore[return-value]


@functools.lru_cache(maxsize=96)
def get_texture(spec: TextureSpec) -> Texture:
    """The (cached) mip pyramid of a texture spec."""
    if spec.kind == "solid":
        col = np.power(np.clip(np.asarray(spec.color, np.float32), 0, 1), TEXTURE_GAMMA)
        img = np.broadcast_to(col, (8, 8, 3)).astype(np.float32)
        return Texture(levels=(_finish(img, spec),), wrap=True)
    if spec.kind == "noise":
        img = _noise_texture(spec.seed, spec.octaves)
    elif spec.kind == "checker":
        img = _checker_texture(spec.seed)
    elif spec.kind == "skimage":
        raw = _skimage_image(spec.name)
        half = cv2.resize(raw, (_TILE_PX // 2, _TILE_PX // 2), interpolation=cv2.INTER_AREA)
        top = np.concatenate([half, half[:, ::-1]], axis=1)
        img = _to_linear(np.ascontiguousarray(np.concatenate([top, top[::-1]], axis=0)))
    elif spec.kind == "charuco":
        img = _finish(_charuco_texture(spec), spec)
        return Texture(levels=_pyramid(img), wrap=False, tint=_tint(img, spec))
    else:  # pragma: no cover - TextureSpec validates kinds
        raise SceneError(f"texture kind {spec.kind!r} unknown")
    img = _finish(img, spec)
    if spec.fit:
        return Texture(levels=_pyramid(img), wrap=False, tint=_tint(img, spec))
    return Texture(levels=_pyramid_wrap(img), wrap=True, tint=_tint(img, spec))
