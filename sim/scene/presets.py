"""Scenes generated from a seed: ``small-objects``, ``cluttered``, ``street`` and ``charuco``.

All presets share one virtual rig (camera :data:`RIG_CAMERA` on mount :data:`RIG_MOUNT`), so
a calibration from ``charuco`` scenes applies to the other scenes of the same rig.

* ``small-objects``: the paper's lab set: a webcam 12 cm above a table, a wall at 1.5-2 m, and
  3-12 textured objects (boxes, spheres, upright cylinders, standing cards) of 4-25 cm standing on
  the table between 0.15 and 1.4 m, with strong occlusion boundaries. Sizes and texture scales are
  physical (they do not grow with the distance), so the image holds the cues a monocular network
  learns from: apparent size, texture density, and where an object meets the table.
* ``cluttered``: small-objects' room with more objects, nearer ones and objects behind each
  other, for more occlusion: 2-5 slender objects (bottles, pens, cards on edge, 10-30 cm tall)
  at 0.11-0.35 m (no surface nearer than 0.1 m), then 8-20 of small-objects' objects at
  0.3-1.4 m, some just behind another; footprints never overlap. At 256x128 about 7 % of L's
  pixels are hidden in the 10 mm view (small-objects: about 1.3 %; ``mbrig sim stats``).
* ``street``: a CARLA-like set: ground, facades, car-sized boxes, poles, 1.6-80 m (every pixel within the 0.3 W wide head of a 54 cm pair at 256x128), for
  10 cm / 54 cm baselines.
* ``charuco``: the ChArUco board at a random pose that keeps it in view, with the tilt and
  distance spread a calibration needs, in front of a wall; no smaller than markers of 22 px
  across allow, where the frame is wide enough (the virtual rig places it for the delivered,
  possibly cropped, frame).

``make_scene(name, seed, **overrides)``; overrides: ``width``/``height`` (intrinsics scaled),
``camera``, ``mount``, ``lights``, ``realism``, ``ideal`` (no mount rotation, no distortion),
``board`` (charuco), ``n_objects`` (small-objects; cluttered: the objects after the slender
ones), ``backdrop_depth_m``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from typing import Any, Callable

import cv2
import numpy as np

from mbrig.formats.board import DEFAULT_BOARD, BoardSpec
from mbrig.sim.scene.model import (
    CameraModel,
    DirectionalLight,
    Lighting,
    Mount,
    Realism,
    Scene,
    SceneError,
    SceneObject,
    TextureSpec,
    rodrigues,
)
from mbrig.sim.scene.textures import charuco_texture_px_per_square

__all__ = [
    "PRESETS",
    "RIG_CAMERA",
    "SMALL_OBJECTS_NEAREST_M",
    "CLUTTERED_NEAREST_M",
    "SMALL_OBJECTS_CAMERA_HEIGHT_M",
    "STREET_CAMERA_HEIGHT_M",
    "RIG_MOUNT",
    "make_scene",
    "board_pose_in_camera",
    "board_pose_in_world",
    "charuco_board_object",
    "BOARD_OBJECT_NAME",
]

log = logging.getLogger(__name__)

#: The virtual rig's webcam: 1280x720, about 60 degrees HFOV, mild barrel distortion.
RIG_CAMERA = CameraModel()
#: The virtual rig's mount: the camera a fraction of a degree off the stage axis.
RIG_MOUNT = Mount(rotation_rvec=(0.004, -0.011, 0.006), offset_m=(0.0, 0.0, 0.0), axis=(1.0, 0.0, 0.0))
BOARD_OBJECT_NAME = "charuco_board"
_MIN_MARKER_PX = 22.0  # the smallest marker side (px) a charuco scene draws the board at, where it can

_NATURAL = ("brick", "grass", "gravel", "astronaut", "coffee", "rocket", "chelsea", "camera", "coins", "moon",
            "hubble_deep_field", "immunohistochemistry", "cell", "clock", "page", "text", "colorwheel")
_WALLS = ("brick", "page", "text", "moon", "camera", "coins")
_GROUNDS = ("gravel", "grass", "brick")
_NOISE_SEEDS = 64  # procedural textures are drawn from a fixed pool so the texture cache hits


def _random_texture(rng: np.random.Generator, tile_lo: float, tile_hi: float, pool: tuple[str, ...] = _NATURAL) -> TextureSpec:
    tile = float(math.exp(rng.uniform(math.log(tile_lo), math.log(tile_hi))))
    if rng.random() < 0.35:
        return TextureSpec(kind="noise", seed=int(rng.integers(_NOISE_SEEDS)), octaves=int(rng.integers(3, 7)), tile_m=tile)
    tint = tuple(float(v) for v in rng.uniform(0.75, 1.0, 3))
    return TextureSpec(kind="skimage", name=str(rng.choice(pool)), tile_m=tile, tint=tint)


def _random_rotation(rng: np.random.Generator, max_angle: float = math.pi) -> tuple[float, float, float]:
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    angle = rng.uniform(-max_angle, max_angle)
    return tuple(float(v) for v in axis * angle)


def _lights(rng: np.random.Generator) -> Lighting:
    d = (rng.uniform(-0.6, 0.6), rng.uniform(0.4, 1.0), rng.uniform(0.3, 1.0))
    return Lighting(ambient=float(rng.uniform(0.3, 0.5)), directional=(DirectionalLight(direction=d, intensity=float(rng.uniform(0.45, 0.75))),))


#: The nearest surface (m) of a small-objects scene: the default heads' nearest depth (``--near-m 0.15``).
SMALL_OBJECTS_NEAREST_M = 0.15
#: The webcam's height (m) above the table top in small-objects scenes. The rig stands on the table
#: and the stage moves the camera sideways only, so a lab's sessions share it while the objects and
#: the wall change. (Were it drawn per scene, one image could not tell a low camera near a small
#: scene from a high one far from a large scene: a scale no monocular network can learn.)
SMALL_OBJECTS_CAMERA_HEIGHT_M = 0.12


def _resting_object(rng: np.random.Generator, name: str, kind: str, z: float, x: float, table_y: float, size: float) -> tuple[SceneObject, float]:
    """One object of height ``size`` (m) standing on the table (its base at ``y = table_y``) at
    depth ``z``; with the half-extent (m) it reaches towards the camera. A real object's size
    and its texture's scale do not change with its distance, so the apparent size, the texture
    density and where its base meets the table all tell the depth, as in a lab."""
    tex = _random_texture(rng, 0.02, 0.12)
    yaw = float(rng.uniform(-math.pi, math.pi))
    if kind == "box":
        dims = (size * float(rng.uniform(0.5, 1.5)), size, size * float(rng.uniform(0.5, 1.5)))
        extent = 0.5 * math.hypot(dims[0], dims[2])
        centre = (x, table_y - size / 2, z)
        return SceneObject("box", name=name, center_m=centre, rotation_rvec=(0.0, yaw, 0.0), size_m=dims, texture=tex), extent
    if kind == "sphere":
        r = size / 2
        return SceneObject("sphere", name=name, center_m=(x, table_y - r, z), radius_m=r, rotation_rvec=_random_rotation(rng), texture=tex), r
    if kind == "cylinder":  # upright: local z turned onto the world's vertical
        r = size * float(rng.uniform(0.15, 0.4))
        return SceneObject("cylinder", name=name, center_m=(x, table_y - size / 2, z), rotation_rvec=(math.pi / 2, 0.0, 0.0),
                           radius_m=r, height_m=size, texture=tex), r
    w = size * float(rng.uniform(0.6, 1.4))  # a standing card or frame, turned a little away from the camera
    rv = (0.0, float(rng.uniform(-0.6, 0.6)), 0.0)
    return SceneObject("rect", name=name, center_m=(x, table_y - size / 2, z), rotation_rvec=rv, size_m=(w, size), texture=tex), w / 2


def _lab_room(rng: np.random.Generator, cam: CameraModel) -> tuple[list[SceneObject], float, float]:
    """The wall at 1.5-2 m and the table the rig stands on (``table_y``, m below the camera):
    the objects, the wall's depth and ``table_y``."""
    tan_x = (cam.width / 2) / cam.fx
    tan_y = (cam.height / 2) / cam.fy
    z_wall = float(rng.uniform(1.5, 2.0))
    table_y = SMALL_OBJECTS_CAMERA_HEIGHT_M  # the rig stands on the table: the same height in every scene
    objs = [
        SceneObject("rect", name="wall", center_m=(0.0, 0.0, z_wall), size_m=(4 * z_wall * tan_x, 4 * z_wall * tan_y),
                    texture=_random_texture(rng, 0.25, 0.8, _WALLS)),
        SceneObject("rect", name="table", center_m=(0.0, table_y, z_wall / 2), rotation_rvec=(math.pi / 2, 0.0, 0.0),
                    size_m=(4 * z_wall * tan_x, z_wall), texture=_random_texture(rng, 0.05, 0.3, _GROUNDS + _NATURAL)),
    ]
    return objs, z_wall, table_y


def _small_objects(rng: np.random.Generator, cam: CameraModel, n_objects: int | None = None) -> tuple[list[SceneObject], dict[str, Any]]:
    tan_x = (cam.width / 2) / cam.fx
    objs, z_wall, table_y = _lab_room(rng, cam)
    n = int(rng.integers(3, 13)) if n_objects is None else int(n_objects)
    for i in range(n):
        z = float(math.exp(rng.uniform(math.log(0.2), math.log(1.4))))
        size = float(math.exp(rng.uniform(math.log(0.04), math.log(0.25))))  # 4-25 cm tall, whatever the distance
        kind = str(rng.choice(["box", "box", "sphere", "cylinder", "rect"]))
        x = float(rng.uniform(-0.9, 0.9)) * tan_x * z
        obj, extent = _resting_object(rng, f"{kind}{i}", kind, z, x, table_y, size)
        if z - extent < SMALL_OBJECTS_NEAREST_M:  # pushed back so that no surface comes nearer than the heads allow
            obj = dataclasses.replace(obj, center_m=(obj.center_m[0], obj.center_m[1], SMALL_OBJECTS_NEAREST_M + extent))
        objs.append(obj)
    return objs, {"wall_depth_m": z_wall, "table_y_m": table_y}


#: The nearest surface (m) of a cluttered scene: the near range's lower end (0.1-0.5 m).
CLUTTERED_NEAREST_M = 0.1


def _clear_of(x: float, z: float, extent: float, placed: list[tuple[float, float, float]]) -> bool:
    """Whether a footprint (centre x, z and half-extent, m) keeps 5 mm from every placed one."""
    return all(math.hypot(x - px, z - pz) >= extent + pe + 0.005 for px, pz, pe in placed)


def _slender_object(rng: np.random.Generator, name: str, z: float, x: float, table_y: float) -> tuple[SceneObject, float]:
    """A bottle, pen or rod (an upright cylinder of 0.5-3 cm radius) or a card or book standing
    on edge (1-6 cm wide, 0.5-3 cm thick), 10-30 cm tall, standing on the table at depth ``z``;
    with its half-extent (m)."""
    tex = _random_texture(rng, 0.02, 0.12)
    h = float(math.exp(rng.uniform(math.log(0.1), math.log(0.3))))
    half = float(math.exp(rng.uniform(math.log(0.005), math.log(0.03))))
    centre = (x, table_y - h / 2, z)
    if rng.random() < 0.6:
        return SceneObject("cylinder", name=name, center_m=centre, rotation_rvec=(math.pi / 2, 0.0, 0.0), radius_m=half,
                           height_m=h, texture=tex), half
    depth = float(rng.uniform(0.005, 0.03))
    yaw = float(rng.uniform(-0.6, 0.6))
    return SceneObject("box", name=name, center_m=centre, rotation_rvec=(0.0, yaw, 0.0), size_m=(2 * half, h, depth),
                       texture=tex), 0.5 * math.hypot(2 * half, depth)


def _cluttered(rng: np.random.Generator, cam: CameraModel, n_objects: int | None = None) -> tuple[list[SceneObject], dict[str, Any]]:
    """small-objects' room, cluttered: 2-5 slender objects 0.11-0.35 m from the camera (no
    surface nearer than 0.1 m), then 8-20 (``n_objects``) of small-objects' kinds and sizes at
    0.3-1.4 m, three in ten of them just behind an object already there (partly hidden by it).
    Footprints never overlap: every object stands on the table on a spot of its own."""
    tan_x = (cam.width / 2) / cam.fx
    objs, z_wall, table_y = _lab_room(rng, cam)
    placed: list[tuple[float, float, float]] = []  # footprints: x, z, half-extent (m)

    def put(obj: SceneObject, extent: float) -> bool:
        x, z = obj.center_m[0], obj.center_m[2]
        if z - extent < CLUTTERED_NEAREST_M or z + extent > z_wall - 0.02 or not _clear_of(x, z, extent, placed):
            return False
        objs.append(obj)
        placed.append((x, z, extent))
        return True

    n_near = int(rng.integers(2, 6))
    for i in range(n_near):
        for _ in range(20):  # tries for a free spot
            z = float(math.exp(rng.uniform(math.log(0.11), math.log(0.35))))
            if put(*_slender_object(rng, f"slender{i}", z, float(rng.uniform(-0.9, 0.9)) * tan_x * z, table_y)):
                break
    n = int(rng.integers(8, 21)) if n_objects is None else int(n_objects)
    for i in range(n):
        size = float(math.exp(rng.uniform(math.log(0.04), math.log(0.25))))  # 4-25 cm tall, as small-objects
        kind = str(rng.choice(["box", "box", "sphere", "cylinder", "rect"]))
        for _ in range(20):
            if placed and rng.random() < 0.3:  # behind an object already there, on the same bearing
                px, pz, pe = placed[int(rng.integers(len(placed)))]
                z = pz + pe + float(rng.uniform(0.05, 0.5))
                x = px * z / pz + float(rng.uniform(-1.5, 1.5)) * pe
            else:
                z = float(math.exp(rng.uniform(math.log(0.3), math.log(1.4))))
                x = float(rng.uniform(-0.95, 0.95)) * tan_x * z
            if put(*_resting_object(rng, f"{kind}{i}", kind, z, x, table_y, size)):
                break
    return objs, {"wall_depth_m": z_wall, "table_y_m": table_y, "slender_objects": n_near}


#: The nearest depth (m) of a street scene's objects: the disparity of a 54 cm baseline at 256x128 (the
#: benchmark's size; f = 0.866 W) is 0.3 W, the default wide head's range, at 1.56 m.
STREET_NEAREST_M = 1.6


#: The camera's height (m) above the street: fixed, as a car-mounted camera is (CARLA's sets too), so
#: the ground's depth at each image row is the same in every scene.
STREET_CAMERA_HEIGHT_M = 1.5


def _street(rng: np.random.Generator, cam: CameraModel) -> tuple[list[SceneObject], dict[str, Any]]:
    far = 80.0
    height = STREET_CAMERA_HEIGHT_M
    ground_tex = TextureSpec(kind="skimage", name=str(rng.choice(_GROUNDS)), tile_m=float(rng.uniform(1.0, 3.0)), tint=(0.8, 0.8, 0.8))
    objs = [SceneObject("rect", name="ground", center_m=(0.0, height, far / 2), rotation_rvec=(math.pi / 2, 0.0, 0.0), size_m=(60.0, far), texture=ground_tex)]
    for side in (-1.0, 1.0):
        z = 0.0
        while z < far:
            length = float(rng.uniform(8.0, 30.0))
            length = min(length, far - z)
            x = side * float(rng.uniform(5.0, 11.0))
            h = float(rng.uniform(6.0, 20.0))
            objs.append(SceneObject("rect", name=f"facade{len(objs)}", center_m=(x, height - h / 2, z + length / 2),
                                    rotation_rvec=(0.0, math.pi / 2, 0.0), size_m=(length, h),
                                    texture=_random_texture(rng, 1.5, 5.0, _WALLS)))
            z += length
    for i in range(int(rng.integers(2, 9))):
        z = float(rng.uniform(STREET_NEAREST_M + 3.5, 60.0))  # the near face (half a 5 m car, turned) beyond the limit
        x = float(rng.choice([-1, 1]) * rng.uniform(1.2, 3.5))
        dims = (float(rng.uniform(1.6, 2.0)), float(rng.uniform(1.4, 1.9)), float(rng.uniform(3.8, 5.0)))
        objs.append(SceneObject("box", name=f"car{i}", center_m=(x, height - dims[1] / 2, z), rotation_rvec=(0.0, float(rng.uniform(-0.2, 0.2)), 0.0),
                                size_m=dims, texture=TextureSpec(kind="noise", seed=int(rng.integers(_NOISE_SEEDS)), tile_m=float(rng.uniform(0.5, 2.0)))))
    for i in range(int(rng.integers(3, 11))):
        z = float(rng.uniform(3.0, 70.0))
        x = float(rng.choice([-1, 1]) * rng.uniform(3.8, 4.8))
        hp = float(rng.uniform(3.5, 6.0))
        objs.append(SceneObject("cylinder", name=f"pole{i}", center_m=(x, height - hp / 2, z), rotation_rvec=(math.pi / 2, 0.0, 0.0),
                                radius_m=float(rng.uniform(0.08, 0.15)), height_m=hp, texture=_random_texture(rng, 0.3, 1.0)))
    for i in range(int(rng.integers(1, 4))):  # bollards and crates close to the camera
        s = float(rng.uniform(0.2, 0.6))
        # every corner (half-diagonal s / sqrt(2) for a turn about y) at least STREET_NEAREST_M away
        z = float(rng.uniform(STREET_NEAREST_M + 0.75 * s, 6.0))
        tan_x = (cam.width / 2) / cam.fx
        x = float(rng.uniform(-0.8, 0.8) * tan_x * z)
        y = min(height - s / 2, float(rng.uniform(-0.3, 0.3) * z))
        objs.append(SceneObject("box", name=f"crate{i}", center_m=(x, y, z), rotation_rvec=(0.0, float(rng.uniform(-0.8, 0.8)), 0.0),
                                size_m=(s, s, s), texture=_random_texture(rng, 0.2, 0.6)))
    return objs, {"camera_height_m": height}


def charuco_board_object(board: BoardSpec, R_wb: np.ndarray, t_wb: np.ndarray, margin_squares: float = 0.5) -> SceneObject:
    """The rectangle that shows ``board`` with its board frame (origin at the outer chessboard
    corner, x along columns, y along rows, z into the board) at pose ``R_wb, t_wb`` (world)."""
    ppsq = charuco_texture_px_per_square()
    margin_px = int(round(margin_squares * ppsq / 32.0)) * 32
    px_per_m = ppsq / board.square_m
    w = (board.squares_x * ppsq + 2 * margin_px) / px_per_m
    h = (board.squares_y * ppsq + 2 * margin_px) / px_per_m
    m = margin_px / px_per_m
    center = np.asarray(t_wb, np.float64) + np.asarray(R_wb) @ np.array([w / 2 - m, h / 2 - m, 0.0])

    rvec, _ = cv2.Rodrigues(np.asarray(R_wb, np.float64))
    return SceneObject(
        "rect",
        name=BOARD_OBJECT_NAME,
        center_m=tuple(float(v) for v in center),
        rotation_rvec=tuple(float(v) for v in rvec.ravel()),
        size_m=(w, h),
        texture=TextureSpec(kind="charuco", board=board, fit=True, margin_squares=margin_px / ppsq),
    )


def _charuco(rng: np.random.Generator, cam: CameraModel, board: BoardSpec) -> tuple[list[SceneObject], dict[str, Any]]:
    tan_x = (cam.width / 2) / cam.fx
    bw, bh = board.size_m
    corners = np.array([[0, 0, 0], [bw, 0, 0], [0, bh, 0], [bw, bh, 0]], np.float64)
    pose = None
    # markers below about 18 px across do not decode (docs/calibration.md): a board no smaller
    # than that allows, where the frame is wide enough for it
    fill_min = min(0.85, max(0.3, _MIN_MARKER_PX * board.squares_x * board.square_mm / board.marker_mm / cam.width))
    for _ in range(200):
        fill = float(rng.uniform(fill_min, 0.85))  # board width over frame width
        z = bw / (fill * 2 * tan_x)
        tilt = float(rng.uniform(0.0, 0.8))  # up to ~46 degrees off fronto-parallel, any direction
        phi = float(rng.uniform(0.0, 2 * math.pi))
        R = rodrigues((tilt * math.cos(phi), tilt * math.sin(phi), 0.0)) @ rodrigues((0.0, 0.0, float(rng.uniform(-0.5, 0.5))))
        centre_b = np.array([bw / 2, bh / 2, 0.0])
        target = np.array([rng.uniform(-0.5, 0.5) * tan_x * z, rng.uniform(-0.5, 0.5) * (cam.height / 2 / cam.fy) * z, z])
        t = target - R @ centre_b
        pc = corners @ R.T + t
        if np.any(pc[:, 2] < 0.05):
            continue
        u = cam.fx * pc[:, 0] / pc[:, 2] + cam.cx
        v = cam.fy * pc[:, 1] / pc[:, 2] + cam.cy
        mx, my = 0.06 * cam.width, 0.06 * cam.height
        if u.min() > mx and u.max() < cam.width - mx and v.min() > my and v.max() < cam.height - my:
            pose = (R, t)
            break
    if pose is None:
        raise SceneError(f"could not place a {board.squares_x}x{board.squares_y} board of {board.square_mm} mm squares in view")
    R_wb, t_wb = pose
    z_wall = float(max(1.2, t_wb[2] + 0.6) + rng.uniform(0.0, 0.5))
    tan_y = (cam.height / 2) / cam.fy
    objs = [
        SceneObject("rect", name="wall", center_m=(0.0, 0.0, z_wall), size_m=(4 * z_wall * tan_x, 4 * z_wall * tan_y),
                    texture=TextureSpec(kind="noise", seed=int(rng.integers(_NOISE_SEEDS)), tile_m=0.6, contrast=0.5)),
        charuco_board_object(board, R_wb, t_wb),
    ]
    rvec = _rvec(R_wb)
    return objs, {"board": board.to_dict(), "board_rvec_world": rvec, "board_tvec_world_m": [float(v) for v in t_wb]}


def _rvec(R: np.ndarray) -> list[float]:
    r, _ = cv2.Rodrigues(np.asarray(R, np.float64))
    return [float(v) for v in r.ravel()]


def board_pose_in_world(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """``(R_wb, t_wb)`` of the ChArUco board frame in the world (from the board object)."""
    for obj in scene.objects:
        if obj.name == BOARD_OBJECT_NAME and obj.texture.kind == "charuco":
            board = obj.texture.board
            assert board is not None
            R = obj.R
            ppsq = charuco_texture_px_per_square()
            margin_px = int(round(obj.texture.margin_squares * ppsq / 32.0)) * 32
            m = margin_px * board.square_m / ppsq
            w, h = obj.size_m
            t = np.asarray(obj.center_m) - R @ np.array([w / 2 - m, h / 2 - m, 0.0])
            return R, t
    raise SceneError(f"the scene has no object named {BOARD_OBJECT_NAME!r} (make one with the charuco preset)")


def board_pose_in_camera(scene: Scene, position_mm: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """``(rvec, tvec)`` (float64, OpenCV convention: X_cam = R X_board + t) of the board seen
    from stage position ``position_mm``: what ``solvePnP`` should recover."""

    R_wb, t_wb = board_pose_in_world(scene)
    R_cw, t_cw = scene.world_to_camera(position_mm)
    R_cb = R_cw @ R_wb
    t_cb = R_cw @ t_wb + t_cw
    rvec, _ = cv2.Rodrigues(R_cb)
    return rvec.ravel(), t_cb


PRESETS: dict[str, Callable[..., Any]] = {"small-objects": _small_objects, "cluttered": _cluttered, "street": _street,
                                          "charuco": _charuco}

_OVERRIDES = ("width", "height", "camera", "mount", "lights", "realism", "ideal", "board", "n_objects", "backdrop_depth_m")


def make_scene(name: str, seed: int = 0, **overrides: Any) -> Scene:
    """A scene of preset ``name`` drawn from ``seed`` (same seed, same scene)."""
    if name not in PRESETS:
        raise SceneError(f"unknown scene preset {name!r}; one of {', '.join(PRESETS)}")
    unknown = sorted(set(overrides) - set(_OVERRIDES))
    if unknown:
        raise SceneError(f"make_scene: unknown override(s) {', '.join(unknown)}; known: {', '.join(_OVERRIDES)}")
    cam: CameraModel = overrides.get("camera") or RIG_CAMERA
    if "width" in overrides or "height" in overrides:
        cam = cam.scaled(int(overrides.get("width", cam.width)), int(overrides.get("height", cam.height)))
    rng = np.random.default_rng([int(seed), sum(map(ord, name))])
    if name in ("small-objects", "cluttered"):
        objs, meta = PRESETS[name](rng, cam, overrides.get("n_objects"))
        backdrop = 10.0
    elif name == "street":
        objs, meta = _street(rng, cam)
        backdrop = 80.0
    else:
        board = overrides.get("board") or DEFAULT_BOARD
        if isinstance(board, dict):
            board = BoardSpec(**board)
        objs, meta = _charuco(rng, cam, board)
        backdrop = 10.0
    lights = overrides.get("lights") or _lights(rng)
    scene = Scene(
        objects=tuple(objs),
        camera=cam,
        mount=overrides.get("mount") or RIG_MOUNT,
        lights=lights,
        realism=overrides.get("realism") or Realism(),
        backdrop_depth_m=float(overrides.get("backdrop_depth_m", backdrop)),
        meta={"preset": name, "seed": int(seed), **meta},
    )
    if overrides.get("ideal"):
        scene = scene.with_ideal_mount()
    return scene

