"""Scenes of the virtual rig: plain frozen dataclasses that read from and write to JSON.

A scene holds everything the renderer needs: the camera (pinhole intrinsics plus the OpenCV
distortion model), the camera's mount on the stage, lights, textured objects, the far backdrop
and the realism options. Lengths are metres unless a name says otherwise.

Frames
------
* World frame: the stage axis runs along ``mount.axis`` (world +x by default). With an ideal
  mount the camera at stage position 0 mm sits at the world origin looking along +z with
  OpenCV axes (x right, y down, z forward), so the world frame is the reference camera L.
* At stage position ``x_mm`` the camera centre is ``mount.offset_m + x_mm / 1000 * axis``
  and the camera is rotated relative to the world by ``mount.rotation_rvec`` (a small
  Rodrigues vector, camera-to-world). So the stage axis seen from the camera is
  ``R_mount.T @ axis``.

A hand-written scene (every field but ``objects`` has a default)::

    {
      "camera": {"width": 640, "height": 480, "hfov_deg": 60, "k1": -0.05},
      "objects": [
        {"kind": "rect", "center_m": [0, 0, 1.5], "size_m": [3, 2],
         "texture": {"kind": "skimage", "name": "brick", "tile_m": 0.4}},
        {"kind": "sphere", "center_m": [0.1, 0, 0.6], "radius_m": 0.08,
         "texture": {"kind": "noise", "seed": 4, "tile_m": 0.1}}
      ]
    }
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np

from mbrig.errors import UsageError
from mbrig.formats.board import BoardSpec
from mbrig.formats.rigfile import Rig

__all__ = [
    "SceneError",
    "CameraModel",
    "Mount",
    "DirectionalLight",
    "Lighting",
    "TextureSpec",
    "SceneObject",
    "Realism",
    "Scene",
    "OBJECT_KINDS",
    "TEXTURE_KINDS",
    "rodrigues",
]

OBJECT_KINDS = ("rect", "box", "sphere", "cylinder")
TEXTURE_KINDS = ("solid", "noise", "skimage", "charuco", "checker")


class SceneError(UsageError):
    """A scene file or scene parameter is malformed; the message names the field."""


def rodrigues(rvec: tuple[float, float, float] | np.ndarray) -> np.ndarray:
    """3x3 rotation matrix (float64) of a Rodrigues vector (axis * angle in radians)."""
    r = np.asarray(rvec, dtype=np.float64).reshape(3)
    theta = float(np.linalg.norm(r))
    if theta < 1e-15:
        return np.eye(3)
    k = r / theta
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(theta) * kx + (1.0 - math.cos(theta)) * (kx @ kx)


def _vec(value: Any, n: int, name: str) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError) as exc:
        raise SceneError(f"{name} must be a list of {n} numbers, got {value!r}") from exc
    if len(out) != n or not all(math.isfinite(v) for v in out):
        raise SceneError(f"{name} must be a list of {n} finite numbers, got {value!r}")
    return out


@dataclass(frozen=True)
class CameraModel:
    """Pinhole intrinsics (px) and OpenCV distortion (k1, k2, p1, p2, k3) of the virtual camera.

    Default: a 720p USB webcam, about 60 degrees horizontal field of view, mild barrel.
    """

    width: int = 1280
    height: int = 720
    fx: float = 1108.5
    fy: float = 1108.5
    cx: float = 639.5
    cy: float = 359.5
    k1: float = -0.06
    k2: float = 0.02
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0

    def __post_init__(self) -> None:
        if not (8 <= int(self.width) <= 8192 and 8 <= int(self.height) <= 8192):
            raise SceneError(f"camera width/height must be 8..8192 px, got {self.width}x{self.height}")
        if not (self.fx > 0 and self.fy > 0):
            raise SceneError(f"camera fx, fy must be positive, got {self.fx}, {self.fy}")
        for name in ("cx", "cy", "k1", "k2", "p1", "p2", "k3"):
            if not math.isfinite(getattr(self, name)):
                raise SceneError(f"camera {name} must be finite")

    @classmethod
    def from_hfov(cls, width: int = 1280, height: int = 720, hfov_deg: float = 60.0, **dist: float) -> CameraModel:
        """Square pixels, principal point at the centre, focal length from the horizontal FOV;
        no distortion unless given (``k1=..., k2=...``)."""
        dist = {"k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0, "k3": 0.0, **dist}
        if not 1.0 < hfov_deg < 170.0:
            raise SceneError(f"hfov_deg must be between 1 and 170, got {hfov_deg}")
        f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        return cls(width=width, height=height, fx=f, fy=f, cx=(width - 1) / 2.0, cy=(height - 1) / 2.0, **dist)

    @property
    def K(self) -> np.ndarray:
        """3x3 camera matrix (float64)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist(self) -> np.ndarray:
        """OpenCV distortion vector (k1, k2, p1, p2, k3), float64."""
        return np.array([self.k1, self.k2, self.p1, self.p2, self.k3])

    def to_rig(self) -> Rig:
        """This camera as a :class:`~mbrig.formats.rigfile.Rig` of the camera alone (``K``, ``dist``, ``size``): the
        truth that `mbrig calibrate intrinsics` recovers from the virtual camera's board views."""
        return Rig.from_camera(self.K, self.dist, (int(self.width), int(self.height)))

    @property
    def has_distortion(self) -> bool:
        return any(v != 0.0 for v in (self.k1, self.k2, self.p1, self.p2, self.k3))

    @property
    def hfov_deg(self) -> float:
        return math.degrees(2.0 * math.atan((self.width / 2.0) / self.fx))

    def scaled(self, width: int, height: int) -> CameraModel:
        """The same lens at another resolution (intrinsics scaled, pixel-centre convention)."""
        sx, sy = width / self.width, height / self.height
        return replace(
            self,
            width=int(width),
            height=int(height),
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
        )

    def undistorted(self) -> CameraModel:
        return replace(self, k1=0.0, k2=0.0, p1=0.0, p2=0.0, k3=0.0)


@dataclass(frozen=True)
class Mount:
    """The camera on the stage carriage.

    ``rotation_rvec``: camera-to-world rotation (Rodrigues, radians), the small misalignment
    between the camera's x-axis and the stage axis. ``offset_m``: camera centre at 0 mm.
    ``axis``: the stage axis direction in the world frame (normalised on use).
    """

    rotation_rvec: tuple[float, float, float] = (0.0, 0.0, 0.0)
    offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    axis: tuple[float, float, float] = (1.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        object.__setattr__(self, "rotation_rvec", _vec(self.rotation_rvec, 3, "mount.rotation_rvec"))
        object.__setattr__(self, "offset_m", _vec(self.offset_m, 3, "mount.offset_m"))
        object.__setattr__(self, "axis", _vec(self.axis, 3, "mount.axis"))
        if np.linalg.norm(self.axis) < 1e-9:
            raise SceneError("mount.axis must be a non-zero direction")

    @property
    def axis_unit(self) -> np.ndarray:
        a = np.asarray(self.axis, dtype=np.float64)
        return a / np.linalg.norm(a)

    @property
    def R_wc(self) -> np.ndarray:
        """Camera-to-world rotation."""
        return rodrigues(self.rotation_rvec)


@dataclass(frozen=True)
class DirectionalLight:
    """A distant light; ``direction`` is the way the light travels (world frame)."""

    direction: tuple[float, float, float] = (0.3, 0.6, 1.0)
    intensity: float = 0.7
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)

    def __post_init__(self) -> None:
        object.__setattr__(self, "direction", _vec(self.direction, 3, "light.direction"))
        object.__setattr__(self, "color", _vec(self.color, 3, "light.color"))
        if np.linalg.norm(self.direction) < 1e-9:
            raise SceneError("light.direction must be non-zero")
        if self.intensity < 0:
            raise SceneError(f"light.intensity must be >= 0, got {self.intensity}")


@dataclass(frozen=True)
class Lighting:
    """Ambient plus directional (Lambertian) lighting; no shadows."""

    ambient: float = 0.45
    directional: tuple[DirectionalLight, ...] = (DirectionalLight(),)

    def __post_init__(self) -> None:
        if self.ambient < 0:
            raise SceneError(f"lights.ambient must be >= 0, got {self.ambient}")
        object.__setattr__(self, "directional", tuple(self.directional))


@dataclass(frozen=True)
class TextureSpec:
    """What is painted on a surface.

    ``kind``: ``solid`` (``color``), ``noise`` (procedural, ``seed``, ``octaves``),
    ``skimage`` (an image of ``skimage.data`` by ``name``: brick, grass, gravel, astronaut,
    coffee, rocket, chelsea, ...), ``charuco`` (the board of ``board``), ``checker``.
    ``tile_m``: the size on the surface of one texture tile (it repeats); with ``fit`` the
    texture is stretched once over the whole face instead (a ChArUco board always fits).
    ``tint`` multiplies the colours; ``contrast`` scales them about their mean.
    """

    kind: str = "noise"
    name: str = ""
    seed: int = 0
    octaves: int = 5
    tile_m: float = 0.25
    fit: bool = False
    color: tuple[float, float, float] = (0.7, 0.7, 0.7)
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    contrast: float = 1.0
    board: BoardSpec | None = None
    margin_squares: float = 0.5

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TextureSpec:
        """The texture of plain data (as in a scene's JSON); unknown fields are an error."""
        if not isinstance(d, dict):
            raise SceneError(f"texture must be an object, got {d!r}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise SceneError(f"texture: unknown field(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        return cls(**d)  # a board given as a dict becomes a BoardSpec in __post_init__

    def __post_init__(self) -> None:
        if self.kind not in TEXTURE_KINDS:
            raise SceneError(f"texture.kind {self.kind!r} unknown; one of {', '.join(TEXTURE_KINDS)}")
        if self.kind == "skimage" and not self.name:
            raise SceneError("texture.kind 'skimage' needs a name (e.g. brick, grass, gravel, astronaut, coffee)")
        if not self.tile_m > 0:
            raise SceneError(f"texture.tile_m must be positive, got {self.tile_m}")
        object.__setattr__(self, "color", _vec(self.color, 3, "texture.color"))
        object.__setattr__(self, "tint", _vec(self.tint, 3, "texture.tint"))
        if isinstance(self.board, dict):
            try:
                object.__setattr__(self, "board", BoardSpec(**self.board))
            except TypeError as exc:
                raise SceneError(f"texture.board: {exc}") from exc
        if self.kind == "charuco":
            if self.board is None:
                object.__setattr__(self, "board", BoardSpec())
            object.__setattr__(self, "fit", True)


@dataclass(frozen=True)
class SceneObject:
    """A textured primitive with a pose (world frame).

    * ``rect``: a flat rectangle ``size_m = (w, h)`` in its local x-y plane (normal local z),
      texture row 0 at local y = -h/2 (like an image: local x right, y down).
    * ``box``: ``size_m = (sx, sy, sz)`` along its local axes.
    * ``sphere``: ``radius_m``.
    * ``cylinder``: ``radius_m``, ``height_m`` along local z, with caps.
    ``center_m`` is the centre; ``rotation_rvec`` rotates local to world (Rodrigues, radians).
    """

    kind: str
    center_m: tuple[float, float, float] = (0.0, 0.0, 1.0)
    rotation_rvec: tuple[float, float, float] = (0.0, 0.0, 0.0)
    size_m: tuple[float, ...] = (1.0, 1.0, 1.0)
    radius_m: float = 0.1
    height_m: float = 0.2
    texture: TextureSpec = field(default_factory=TextureSpec)
    name: str = ""

    def __post_init__(self) -> None:
        if self.kind not in OBJECT_KINDS:
            raise SceneError(f"object kind {self.kind!r} unknown; one of {', '.join(OBJECT_KINDS)}")
        label = f"object {self.name or self.kind}"
        object.__setattr__(self, "center_m", _vec(self.center_m, 3, f"{label}: center_m"))
        object.__setattr__(self, "rotation_rvec", _vec(self.rotation_rvec, 3, f"{label}: rotation_rvec"))
        n = 2 if self.kind == "rect" else 3
        size = tuple(self.size_m)
        if self.kind == "rect" and len(size) == 3:
            size = size[:2]
        size = _vec(size, n, f"{label}: size_m")
        if self.kind in ("rect", "box") and not all(s > 0 for s in size):
            raise SceneError(f"{label}: size_m must be positive, got {size}")
        object.__setattr__(self, "size_m", size)
        if self.kind in ("sphere", "cylinder") and not self.radius_m > 0:
            raise SceneError(f"{label}: radius_m must be positive, got {self.radius_m}")
        if self.kind == "cylinder" and not self.height_m > 0:
            raise SceneError(f"{label}: height_m must be positive, got {self.height_m}")
        if isinstance(self.texture, dict):
            object.__setattr__(self, "texture", TextureSpec.from_dict(self.texture))

    @property
    def R(self) -> np.ndarray:
        return rodrigues(self.rotation_rvec)

    def corners_m(self) -> np.ndarray:
        """Corners of a world-frame bounding box of the object (8x3 or 4x3), metres."""
        c = np.asarray(self.center_m)
        if self.kind == "rect":
            w, h = self.size_m
            local = np.array([[sx * w / 2, sy * h / 2, 0.0] for sx in (-1, 1) for sy in (-1, 1)])
        elif self.kind == "box":
            half = np.asarray(self.size_m) / 2
            local = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
        elif self.kind == "sphere":
            r = self.radius_m
            local = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * r
            return c + local
        else:
            r, hh = self.radius_m, self.height_m / 2
            local = np.array([[sx * r, sy * r, sz * hh] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        return c + local @ self.R.T


@dataclass(frozen=True)
class Realism:
    """What makes a render look like a webcam frame rather than a clean render.

    ``supersampling``: samples per pixel along each axis at object edges (1 = none);
    ``noise``: shot noise (variance ``shot_noise_dn`` per DN of signal) and read noise
    (std ``read_noise_dn``); ``vignetting``: relative fall-off at the image corner;
    ``jpeg_quality``: MJPG compression (None = none); ``gain``: exposure gain; ``gamma``:
    encoding gamma of the output (textures are decoded with it, shading is linear);
    ``noise_area_px``: sensor pixels (times frames) averaged into one output pixel, dividing the
    noise std by its square root: a render at a fraction of the webcam's 1280x720 stands for a
    capture area-resized to that size (``write_virtual_set`` sets it), and ``--average N`` frames
    multiply it by N. 1 = noise of one sensor pixel of one frame.
    """

    supersampling: int = 2
    noise: bool = True
    shot_noise_dn: float = 0.08
    read_noise_dn: float = 1.0
    vignetting: float = 0.25
    jpeg_quality: int | None = 92
    gain: float = 1.0
    gamma: float = 2.2
    noise_area_px: float = 1.0

    def __post_init__(self) -> None:
        if not self.noise_area_px >= 1.0:
            raise SceneError(f"realism.noise_area_px must be >= 1, got {self.noise_area_px}")
        if not 1 <= int(self.supersampling) <= 4:
            raise SceneError(f"realism.supersampling must be 1..4, got {self.supersampling}")
        if self.jpeg_quality is not None and not 1 <= int(self.jpeg_quality) <= 100:
            raise SceneError(f"realism.jpeg_quality must be 1..100 or null, got {self.jpeg_quality}")
        if not self.gain > 0 or not self.gamma > 0:
            raise SceneError("realism.gain and realism.gamma must be positive")
        if not 0 <= self.vignetting < 1:
            raise SceneError(f"realism.vignetting must be in [0, 1), got {self.vignetting}")
        if self.shot_noise_dn < 0 or self.read_noise_dn < 0:
            raise SceneError("realism noise levels must be >= 0")

    @classmethod
    def clean(cls, supersampling: int = 2) -> Realism:
        """No noise, vignetting or JPEG: for geometry checks."""
        return cls(supersampling=supersampling, noise=False, vignetting=0.0, jpeg_quality=None)


@dataclass(frozen=True)
class Scene:
    """Everything the renderer needs. ``backdrop_depth_m`` is the depth of pixels that hit
    nothing (never NaN or inf); ``backdrop_color`` their colour (linear RGB 0..1)."""

    objects: tuple[SceneObject, ...] = ()
    camera: CameraModel = field(default_factory=CameraModel)
    mount: Mount = field(default_factory=Mount)
    lights: Lighting = field(default_factory=Lighting)
    realism: Realism = field(default_factory=Realism)
    backdrop_depth_m: float = 100.0
    backdrop_color: tuple[float, float, float] = (0.55, 0.6, 0.68)
    meta: dict[str, Any] = field(default_factory=dict, compare=False, hash=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "objects", tuple(self.objects))
        object.__setattr__(self, "backdrop_color", _vec(self.backdrop_color, 3, "backdrop_color"))
        if not (math.isfinite(self.backdrop_depth_m) and self.backdrop_depth_m > 0):
            raise SceneError(f"backdrop_depth_m must be positive and finite, got {self.backdrop_depth_m}")

    # --- variants -------------------------------------------------------------------------
    def with_ideal_mount(self) -> Scene:
        """No mount rotation and no lens distortion: triplets come out rectified."""
        return replace(self, mount=replace(self.mount, rotation_rvec=(0.0, 0.0, 0.0)), camera=self.camera.undistorted())

    def with_resolution(self, width: int, height: int) -> Scene:
        """The same scene seen at another resolution (intrinsics scaled)."""
        return replace(self, camera=self.camera.scaled(width, height))

    def with_realism(self, **changes: Any) -> Scene:
        return replace(self, realism=replace(self.realism, **changes))

    def with_objects(self, objects: tuple[SceneObject, ...] | list[SceneObject]) -> Scene:
        return replace(self, objects=tuple(objects))

    # --- geometry ------------------------------------------------------------------------
    def camera_center_m(self, position_mm: float) -> np.ndarray:
        """Camera centre in the world frame at stage position ``position_mm``."""
        return np.asarray(self.mount.offset_m) + (float(position_mm) / 1000.0) * self.mount.axis_unit

    def world_to_camera(self, position_mm: float) -> tuple[np.ndarray, np.ndarray]:
        """``(R_cw, t_cw)``: X_cam = R_cw @ X_world + t_cw at stage position ``position_mm``."""
        R_wc = self.mount.R_wc
        C = self.camera_center_m(position_mm)
        R_cw = R_wc.T
        return R_cw, -R_cw @ C

    def stage_axis_in_camera(self) -> np.ndarray:
        """Unit stage axis in the camera frame (what calibration should find)."""
        return self.mount.R_wc.T @ self.mount.axis_unit
