"""A synthetic calibration session for the tests: a session folder in the capture layout, rendered
with exact truth from :mod:`mbrig.calibrate.board_views` (board views for the intrinsics and the
stage, textured planes for the scenes). Only tests and tests/data/calibrated-rig/make_rig.py use it,
so it lives beside them rather than in the product tree."""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from mbrig.calibrate.board_views import (
    TexturedPlane,
    noise_texture,
    random_board_poses,
    render_board,
    render_texture,
    stage_pose,
)
from mbrig.fileio import atomic_write_image, atomic_write_json, atomic_write_npy, sha256_file
from mbrig.formats.board import BoardSpec
from mbrig.formats.rigfile import Rig
from mbrig.formats.session import SessionFolder

__all__ = ["StageTruth", "SyntheticSession", "write_synthetic_session"]


@dataclass(frozen=True)
class StageTruth:
    """The true stage motion of a synthetic session: the camera centre moves by ``scale`` times
    the commanded position (mm) along ``axis_cam``, a direction in the camera frame at position 0
    (normalised where it is used; :func:`stage_pose`)."""

    axis_cam: Sequence[float] = (1.0, 0.0, 0.0)
    scale: float = 1.0


@dataclass(frozen=True)
class SyntheticSession:
    """What :func:`write_synthetic_session` renders.

    ``n_intrinsics`` board views for intrinsics; ``n_stage_captures`` board poses, each seen at
    every one of ``stage_positions_mm`` (mm) for the stage axis; ``n_scenes`` textured planes, each
    seen at ``plan_mm`` (mm); the stage moves as ``stage`` says. ``noise_dn``: Gaussian image noise
    (sigma, grey levels; 0: none); ``supersample``: samples per pixel per axis.
    """

    n_intrinsics: int = 20
    n_stage_captures: int = 2
    stage_positions_mm: Sequence[float] = tuple(range(0, 11))
    n_scenes: int = 2
    plan_mm: Sequence[float] = (0.0, 2.0, 10.0)
    stage: StageTruth = StageTruth()
    noise_dn: float = 0.0
    supersample: int = 2


def write_synthetic_session(
    folder: str | os.PathLike[str],
    camera: Rig,
    board: BoardSpec,
    rng: np.random.Generator,
    plan: SyntheticSession = SyntheticSession(),
) -> dict:
    """A session folder in the capture layout, rendered with known truth; returns the truth.

    ``session.json``, ``journal.jsonl`` (through the capture package's SessionFolder),
    ``calib/intrinsics/NNNN.png``, ``calib/stage/NNNN/pos{k}.png`` + ``meta.json`` and
    ``scenes/NNNN/pos{k}.png`` + ``depth{k}.npy`` (a tilted textured plane), as ``plan`` says.
    """

    n_intrinsics, n_stage_captures, stage_positions_mm = plan.n_intrinsics, plan.n_stage_captures, plan.stage_positions_mm
    n_scenes, plan_mm, noise_dn, supersample = plan.n_scenes, plan.plan_mm, plan.noise_dn, plan.supersample
    axis_cam, scale = plan.stage.axis_cam, plan.stage.scale
    sf = SessionFolder(folder)
    sf.write_session_info({**sf.positions_entry(plan_mm), "rig": "synthetic (tests/synthetic_session.py)"})
    axis = np.asarray(axis_cam, np.float64) / np.linalg.norm(axis_cam)

    def noisy(img: np.ndarray) -> np.ndarray:
        if noise_dn <= 0:
            return img
        return np.clip(img + rng.normal(0, noise_dn, img.shape), 0, 255).astype(np.uint8)

    def entry(kind: str, i: int, paths: list) -> None:
        sf.append_journal({"kind": kind, "id": i, "files": [{"path": sf.rel(p), "sha256": sha256_file(p)} for p in paths]})

    for i, (r, t) in enumerate(random_board_poses(board, camera, n_intrinsics, rng)):
        p = sf.intrinsics_image(i)
        atomic_write_image(p, noisy(render_board(board, camera, r, t, supersample=supersample)))
        entry("intrinsics", i, [p])
    for c, (r, t) in enumerate(random_board_poses(board, camera, n_stage_captures, rng, tilt_deg=30.0, fill=0.7)):
        d = sf.stage_dir(c)
        files, views = [], []
        for k, pos in enumerate(stage_positions_mm):
            rr, tt = stage_pose(r, t, pos, axis, scale)
            p = d / f"pos{k}.png"
            atomic_write_image(p, noisy(render_board(board, camera, rr, tt, supersample=supersample)))
            files.append(p)
            views.append({"view": k, "file": p.name, "commanded_mm": float(pos), "readback_mm": float(pos)})
        atomic_write_json(sf.meta_path(d), {"kind": "stage", "id": c, "positions_mm": [float(p) for p in stage_positions_mm], "views": views})
        entry("stage", c, files + [sf.meta_path(d)])
    tex = noise_texture(rng)
    for s in range(n_scenes):
        R = cv2.Rodrigues(np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.4, 0.4), 0.0]))[0]
        dist_m = rng.uniform(0.6, 1.2)
        ppm = tex.shape[1] / (2.5 * dist_m)
        t = np.array([0, 0, dist_m]) - R @ np.array([tex.shape[1] / 2 / ppm, tex.shape[0] / 2 / ppm, 0])
        rvec = cv2.Rodrigues(R)[0].ravel()
        d = sf.scene_dir(s)
        files = []
        for k, pos in enumerate(plan_mm):
            rr, tt = stage_pose(rvec, t, pos, axis, scale)
            img, depth = render_texture(TexturedPlane(tex, ppm, (0.0, 0.0)), camera, rr, tt, supersample=supersample)
            p = d / f"pos{k}.png"
            atomic_write_image(p, noisy(img))
            dp = d / f"depth{k}.npy"
            atomic_write_npy(dp, np.where(np.isfinite(depth), depth, 100.0).astype(np.float32))
            files += [p, dp]
        atomic_write_json(sf.meta_path(d), {"positions_mm": [float(p) for p in plan_mm]})
        entry("scene", s, files + [sf.meta_path(d)])
    return {"K": camera.K_array, "dist": camera.dist_array, "size": camera.size, "axis_cam": axis, "scale": scale, "plan_mm": list(plan_mm)}
