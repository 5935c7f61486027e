"""Analytic primitives of the virtual rig in the camera frame: rectangles, boxes, spheres and
cylinders intersected with the rays ``(x_n, y_n, 1)``, whose parameter is the depth along the
optical axis.

``intersect(dx, dy)`` gives the first hit's depth (inf on a miss) and the face hit;
``surface(dx, dy, t, face)`` the level-0 texture coordinates, texels per metre and normals.
"""

from __future__ import annotations

import math

import numpy as np

from mbrig.sim.scene.model import SceneObject
from mbrig.sim.scene.textures import Texture, get_texture

__all__ = ["Primitive", "PRIMITIVES", "NEAR_M", "make_primitive"]

#: Hits nearer than this (m) are ignored (the camera's near plane).
NEAR_M = 1e-3
#: What ``Primitive.surface`` returns: texture x, y (level-0 texels), texels per metre, normals.
_Surface = tuple[np.ndarray, np.ndarray, "float | np.ndarray", np.ndarray]
_NEAR_M = NEAR_M


class Primitive:
    """An object moved into the camera frame. ``R``: local-to-camera rotation, ``c``: centre."""

    def __init__(self, index: int, obj: SceneObject, R_cw: np.ndarray, t_cw: np.ndarray) -> None:
        self.index = index
        self.obj = obj
        self.R = (R_cw @ obj.R).astype(np.float64)
        self.c = (R_cw @ np.asarray(obj.center_m) + t_cw).astype(np.float64)
        self.texture: Texture = get_texture(obj.texture)
        self.fit = obj.texture.fit or not self.texture.wrap
        tw, th = self.texture.size_px
        self.tex_w, self.tex_h = tw, th
        self.tpm = tw / obj.texture.tile_m  # texels per metre for tiled textures
        corners = obj.corners_m() @ R_cw.T + t_cw
        z = corners[:, 2]
        if np.all(z > _NEAR_M):
            xs, ys = corners[:, 0] / z, corners[:, 1] / z
            self.bounds: tuple[float, float, float, float] | None = (xs.min(), xs.max(), ys.min(), ys.max())
        else:
            self.bounds = None
        self.visible = bool(np.any(z > _NEAR_M))
        # the ray origin (camera centre) in local coordinates: o = R^T (0 - c)
        self.o = -(self.R.T @ self.c)

    def _local_dir(self, dx: np.ndarray, dy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        Rt = self.R.T.astype(np.float32)
        return (
            Rt[0, 0] * dx + Rt[0, 1] * dy + Rt[0, 2],
            Rt[1, 0] * dx + Rt[1, 1] * dy + Rt[1, 2],
            Rt[2, 0] * dx + Rt[2, 1] * dy + Rt[2, 2],
        )

    def intersect(self, dx: np.ndarray, dy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ray parameter (= depth) of the first hit, inf on a miss, and the face hit (int8)."""
        raise NotImplementedError

    def surface(self, dx: np.ndarray, dy: np.ndarray, t: np.ndarray, face: np.ndarray) -> _Surface:
        """Texture coordinates (level-0 texels), texels per metre and camera-frame normals."""
        raise NotImplementedError

    def _tex_tiled(self, u_m: np.ndarray, v_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return u_m * np.float32(self.tpm) - 0.5, v_m * np.float32(self.tpm) - 0.5

    def _tex_fit(self, u_frac: np.ndarray, v_frac: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return u_frac * np.float32(self.tex_w) - 0.5, v_frac * np.float32(self.tex_h) - 0.5


class _Rect(Primitive):
    def __init__(self, *a) -> None:
        super().__init__(*a)
        self.w, self.h = self.obj.size_m
        self.n_dot_c = float(self.R[:, 2] @ self.c)
        self.ex_dot_c = float(self.R[:, 0] @ self.c)
        self.ey_dot_c = float(self.R[:, 1] @ self.c)

    def intersect(self, dx: np.ndarray, dy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ex, ey, n = (self.R[:, i].astype(np.float32) for i in range(3))
        denom = n[0] * dx + n[1] * dy + n[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.float32(self.n_dot_c) / denom
        lx = t * (ex[0] * dx + ex[1] * dy + ex[2]) - np.float32(self.ex_dot_c)
        ly = t * (ey[0] * dx + ey[1] * dy + ey[2]) - np.float32(self.ey_dot_c)
        hit = (t > _NEAR_M) & (np.abs(lx) <= self.w / 2) & (np.abs(ly) <= self.h / 2)
        t = np.where(hit, t, np.float32(np.inf))
        return t, np.zeros(t.shape, np.int8)

    def surface(self, dx: np.ndarray, dy: np.ndarray, t: np.ndarray, face: np.ndarray) -> _Surface:
        ex, ey, n = (self.R[:, i].astype(np.float32) for i in range(3))
        lx = t * (ex[0] * dx + ex[1] * dy + ex[2]) - np.float32(self.ex_dot_c)
        ly = t * (ey[0] * dx + ey[1] * dy + ey[2]) - np.float32(self.ey_dot_c)
        if self.fit:
            tx, ty = self._tex_fit(lx / np.float32(self.w) + 0.5, ly / np.float32(self.h) + 0.5)
            tpm = self.tex_w / self.w
        else:
            tx, ty = self._tex_tiled(lx, ly)
            tpm = self.tpm
        return tx, ty, tpm, n


class _Box(Primitive):
    def __init__(self, *a) -> None:
        super().__init__(*a)
        self.half = np.asarray(self.obj.size_m, np.float64) / 2

    def intersect(self, dx: np.ndarray, dy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        dl = self._local_dir(dx, dy)
        t_near = np.full(dx.shape, -np.inf, np.float32)
        t_far = np.full(dx.shape, np.inf, np.float32)
        face = np.zeros(dx.shape, np.int8)
        with np.errstate(divide="ignore", invalid="ignore"):
            for a in range(3):
                inv = np.float32(1.0) / dl[a]
                t1 = (np.float32(-self.half[a] - self.o[a])) * inv
                t2 = (np.float32(self.half[a] - self.o[a])) * inv
                tmin = np.minimum(t1, t2)
                tmax = np.maximum(t1, t2)
                better = tmin > t_near
                t_near = np.where(better, tmin, t_near)
                face = np.where(better, np.int8(2 * a) + (dl[a] < 0).astype(np.int8), face)
                t_far = np.minimum(t_far, tmax)
        hit = (t_near <= t_far) & (t_near > _NEAR_M)
        return np.where(hit, t_near, np.float32(np.inf)), face

    def surface(self, dx: np.ndarray, dy: np.ndarray, t: np.ndarray, face: np.ndarray) -> _Surface:
        dl = self._local_dir(dx, dy)
        p = [np.float32(self.o[a]) + t * dl[a] for a in range(3)]
        axis = face // 2
        sign = np.where(face % 2 == 1, 1.0, -1.0).astype(np.float32)  # +face when the ray runs -a
        u = np.where(axis == 0, p[1], np.where(axis == 1, p[0], p[0]))
        v = np.where(axis == 0, p[2], np.where(axis == 1, p[2], p[1]))
        if self.fit:
            hu = np.where(axis == 0, self.half[1], self.half[0]).astype(np.float32)
            hv = np.where(axis == 2, self.half[1], self.half[2]).astype(np.float32)
            tx, ty = self._tex_fit(u / (2 * hu) + 0.5, v / (2 * hv) + 0.5)
            tpm = self.tex_w / (2 * hu)
        else:
            tx, ty = self._tex_tiled(u, v)
            tpm = self.tpm
        normal = self.R.T.astype(np.float32)[axis] * sign[:, None]
        return tx, ty, tpm, normal


class _Sphere(Primitive):
    def __init__(self, *a) -> None:
        super().__init__(*a)
        self.r = float(self.obj.radius_m)
        self.cc = float(self.c @ self.c - self.r * self.r)

    def intersect(self, dx: np.ndarray, dy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = self.c.astype(np.float32)
        a = dx * dx + dy * dy + 1.0
        b = c[0] * dx + c[1] * dy + c[2]  # d . c
        disc = b * b - a * np.float32(self.cc)
        with np.errstate(invalid="ignore"):
            t = (b - np.sqrt(disc)) / a
        hit = (disc >= 0) & (t > _NEAR_M)
        return np.where(hit, t, np.float32(np.inf)).astype(np.float32), np.zeros(dx.shape, np.int8)

    def surface(self, dx: np.ndarray, dy: np.ndarray, t: np.ndarray, face: np.ndarray) -> _Surface:
        c = self.c.astype(np.float32)
        n = np.stack([t * dx - c[0], t * dy - c[1], t - c[2]], axis=1) / np.float32(self.r)
        nl = n @ self.R.astype(np.float32)  # local = R^T n, row form
        lon = np.arctan2(nl[:, 0], nl[:, 2])
        lat = np.arcsin(np.clip(nl[:, 1], -1.0, 1.0))
        if self.fit:
            tx, ty = self._tex_fit(lon / np.float32(2 * math.pi) + 0.5, lat / np.float32(math.pi) + 0.5)
            tpm = self.tex_w / (2 * math.pi * self.r)
        else:
            tx, ty = self._tex_tiled(lon * np.float32(self.r), lat * np.float32(self.r))
            tpm = self.tpm
        return tx, ty, tpm, n


class _Cylinder(Primitive):
    def __init__(self, *a) -> None:
        super().__init__(*a)
        self.r = float(self.obj.radius_m)
        self.hh = float(self.obj.height_m) / 2

    def intersect(self, dx: np.ndarray, dy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        dl = self._local_dir(dx, dy)
        o = self.o.astype(np.float32)
        a = dl[0] * dl[0] + dl[1] * dl[1]
        b = o[0] * dl[0] + o[1] * dl[1]
        cc = np.float32(o[0] * o[0] + o[1] * o[1] - self.r * self.r)
        disc = b * b - a * cc
        with np.errstate(invalid="ignore", divide="ignore"):
            t_side = (-b - np.sqrt(disc)) / a
            z_side = o[2] + t_side * dl[2]
            side_ok = (disc >= 0) & (t_side > _NEAR_M) & (np.abs(z_side) <= self.hh)
            t = np.where(side_ok, t_side, np.float32(np.inf))
            face = np.zeros(dx.shape, np.int8)
            for f, zc in ((1, self.hh), (2, -self.hh)):
                tc = (np.float32(zc) - o[2]) / dl[2]
                xc, yc = o[0] + tc * dl[0], o[1] + tc * dl[1]
                ok = (tc > _NEAR_M) & (xc * xc + yc * yc <= self.r * self.r) & (tc < t)
                t = np.where(ok, tc, t)
                face = np.where(ok, np.int8(f), face)
        return t.astype(np.float32), face

    def surface(self, dx: np.ndarray, dy: np.ndarray, t: np.ndarray, face: np.ndarray) -> _Surface:
        dl = self._local_dir(dx, dy)
        p = [np.float32(self.o[a]) + t * dl[a] for a in range(3)]
        side = face == 0
        ang = np.arctan2(p[1], p[0])
        u = np.where(side, ang * np.float32(self.r), p[0])
        v = np.where(side, p[2], p[1])
        if self.fit:
            tx, ty = self._tex_fit(
                np.where(side, ang / np.float32(2 * math.pi) + 0.5, u / np.float32(2 * self.r) + 0.5),
                np.where(side, v / np.float32(2 * self.hh) + 0.5, v / np.float32(2 * self.r) + 0.5),
            )
            tpm = self.tex_w / (2 * math.pi * self.r)
        else:
            tx, ty = self._tex_tiled(u, v)
            tpm = self.tpm
        zsign = np.where(face == 1, 1.0, -1.0).astype(np.float32)
        nl = np.stack(
            [np.where(side, p[0] / np.float32(self.r), 0.0), np.where(side, p[1] / np.float32(self.r), 0.0), np.where(side, 0.0, zsign)],
            axis=1,
        ).astype(np.float32)
        return tx, ty, tpm, nl @ self.R.T.astype(np.float32)


PRIMITIVES: dict[str, type[Primitive]] = {"rect": _Rect, "box": _Box, "sphere": _Sphere, "cylinder": _Cylinder}

def make_primitive(index: int, obj: SceneObject, R_cw: np.ndarray, t_cw: np.ndarray) -> Primitive:
    """Object ``index`` of a scene moved into the camera frame ``X_cam = R_cw X + t_cw``."""
    return PRIMITIVES[obj.kind](index, obj, R_cw, t_cw)
