"""Scene JSON: plain data <-> the frozen dataclasses of :mod:`mbrig.sim.scene.model`.

Use the names re-exported there (``load_scene``, ``save_scene``, ``scene_from_dict``,
``scene_to_dict``). Unknown fields, wrong types and bad values raise :class:`SceneError`
naming the file and the field.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any

from mbrig.errors import MbrigError
from mbrig.fileio import atomic_write_json
from mbrig.sim.scene.model import (
    OBJECT_KINDS,
    CameraModel,
    DirectionalLight,
    Lighting,
    Mount,
    Realism,
    Scene,
    SceneError,
    SceneObject,
    TextureSpec,
)

__all__ = ["load_scene", "save_scene", "scene_from_dict", "scene_to_dict"]


def _build(cls: type, d: Any, where: str) -> Any:
    if not isinstance(d, dict):
        raise SceneError(f"{where} must be a JSON object, got {type(d).__name__}")
    types = {f.name: str(f.type) for f in fields(cls)}
    unknown = sorted(set(d) - set(types))
    if unknown:
        raise SceneError(f"{where}: unknown field(s) {', '.join(unknown)}; known: {', '.join(sorted(types))}")
    d = dict(d)
    for name, value in d.items():
        kind = types[name]
        if value is None and "None" in kind:
            continue
        try:
            if kind.startswith("float"):
                d[name] = float(value)
                if not math.isfinite(d[name]):
                    raise ValueError("not finite")
            elif kind.startswith("int"):
                if isinstance(value, bool) or float(value) != int(value):
                    raise ValueError("not an integer")
                d[name] = int(value)
            elif kind == "bool" and not isinstance(value, bool):
                raise ValueError("not true/false")
        except (TypeError, ValueError) as exc:
            raise SceneError(f"{where}: {name} must be a finite {kind.split(' ')[0]}, got {value!r}") from exc
    try:
        return cls(**d)
    except TypeError as exc:
        raise SceneError(f"{where}: {exc}") from exc


def scene_from_dict(d: dict[str, Any]) -> Scene:
    """Build a scene from plain data (as in a hand-written JSON file)."""
    if not isinstance(d, dict):
        raise SceneError("a scene must be a JSON object")
    d = dict(d)
    d.pop("version", None)
    cam = dict(d.pop("camera", {}) or {})
    if "hfov_deg" in cam:
        hfov = float(cam.pop("hfov_deg"))
        width, height = int(cam.pop("width", 1280)), int(cam.pop("height", 720))
        dist = {k: float(cam.pop(k)) for k in ("k1", "k2", "p1", "p2", "k3") if k in cam}
        base = CameraModel.from_hfov(width, height, hfov, **dist)
        camera = _build(CameraModel, {**asdict(base), **cam}, "camera")
    else:
        camera = _build(CameraModel, cam, "camera")
    mount = _build(Mount, d.pop("mount", {}) or {}, "mount")
    lights_d = dict(d.pop("lights", {}) or {})
    if "directional" in lights_d:
        lights_d["directional"] = tuple(
            _build(DirectionalLight, ld, f"lights.directional[{i}]") for i, ld in enumerate(lights_d["directional"])
        )
    lights = _build(Lighting, lights_d, "lights")
    realism = _build(Realism, d.pop("realism", {}) or {}, "realism")
    objs = []
    for i, od in enumerate(d.pop("objects", [])):
        if not isinstance(od, dict) or "kind" not in od:
            raise SceneError(f"objects[{i}] must be an object with a 'kind' ({', '.join(OBJECT_KINDS)})")
        od = dict(od)
        if "texture" in od:
            try:
                od["texture"] = TextureSpec.from_dict(od["texture"])
            except SceneError as exc:
                raise SceneError(f"objects[{i}]: {exc}") from exc
        try:
            objs.append(_build(SceneObject, od, f"objects[{i}]"))
        except SceneError as exc:
            msg = str(exc)
            raise SceneError(msg if msg.startswith("objects[") else f"objects[{i}]: {msg}") from exc
    return _build(Scene, {**d, "objects": tuple(objs), "camera": camera, "mount": mount, "lights": lights, "realism": realism}, "scene")


def scene_to_dict(scene: Scene) -> dict[str, Any]:
    """Plain data for JSON (tuples become lists)."""
    d = asdict(scene)
    for od in d["objects"]:
        if od["kind"] == "sphere":  # its rotation turns the texture
            od.pop("size_m"), od.pop("height_m")
        elif od["kind"] == "cylinder":
            od.pop("size_m")
        else:
            od.pop("radius_m"), od.pop("height_m")
        if od["texture"].get("board") is None:
            od["texture"].pop("board")
    return {"version": 1, **d}


def save_scene(scene: Scene, path: str | os.PathLike[str]) -> Path:
    """Write a scene as JSON, atomically."""

    return atomic_write_json(path, scene_to_dict(scene))


def load_scene(path: str | os.PathLike[str]) -> Scene:
    """Read a scene JSON file; errors name the file and the field."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise SceneError(f"{path}: cannot read the scene ({exc.strerror}); write one with `mbrig sim scene`") from exc
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise SceneError(f"{path}: not valid JSON: {exc}") from exc
    try:
        return scene_from_dict(data)
    except SceneError as exc:
        raise SceneError(f"{path}: {exc}") from exc
    except Exception as exc:  # BoardSpecError etc.

        if isinstance(exc, MbrigError):
            raise SceneError(f"{path}: {exc}") from exc
        raise
