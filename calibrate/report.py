"""The intrinsics report: ``report.png`` (matplotlib, headless) and ``report.json``.

Panels: per-view RMS bar chart; residual vectors of the worst views; residual heatmap over
the image; corner coverage; projection uncertainty; even/odd cross-validation difference;
and the verdict lines.
"""

from __future__ import annotations

import io
import logging
import os
from pathlib import Path

import numpy as np

from mbrig.calibrate.intrinsics import IntrinsicsResult
from mbrig.calibrate.quality import (
    assess,
    corner_coverage,
    cross_validate,
    projection_uncertainty,
    residual_heatmap,
    ros_coverage,
)
from mbrig.fileio import atomic_write_bytes, atomic_write_json

__all__ = ["quality_report", "write_report"]

log = logging.getLogger(__name__)


def quality_report(result: IntrinsicsResult, virtual: bool = False) -> tuple[dict, list, dict | None]:
    """(figures for report.json, verdicts, cross-validation maps or None); ``virtual``: advice for
    the virtual rig (:func:`~mbrig.calibrate.quality.assess`)."""
    cross = cross_validate(result)
    coverage = corner_coverage(result.detections, result.image_size)
    ros = ros_coverage(result.detections)
    figures, verdicts = assess(result, cross, coverage, ros, virtual=virtual)
    return figures, verdicts, cross


def _figure(result: IntrinsicsResult, verdicts: list, cross: dict | None) -> bytes:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    w, h = result.image_size
    fig, axes = plt.subplots(3, 3, figsize=(16, 13))
    fig.suptitle(f"mbrig intrinsics: {result.n_views} views, RMS {result.rms_px:.3f} px, model {result.model}", fontsize=14)
    pv = result.per_view_rms_px
    ax = axes[0, 0]
    ax.bar(np.arange(len(pv)), pv, color=["tab:red" if v > 2 * np.median(pv) else "tab:blue" for v in pv])
    ax.axhline(np.median(pv), color="k", ls="--", lw=1, label="median")
    ax.set_title("per-view RMS error (px)")
    ax.set_xlabel("view")
    ax.legend()
    residuals = result.residuals()
    worst = np.argsort(pv)[::-1][:3]
    ax = axes[0, 1]
    scale = 0.05 * w / max(float(np.max([np.abs(residuals[i]).max() for i in worst])), 1e-6)
    for i, c in zip(worst, ("tab:red", "tab:orange", "tab:green")):
        d = result.detections[i]
        ax.quiver(d.corners_px[:, 0], d.corners_px[:, 1], residuals[i][:, 0] * scale, residuals[i][:, 1] * scale, color=c, angles="xy", scale_units="xy", scale=1, width=0.003, label=f"{Path(d.source).name} ({pv[i]:.2f} px)")
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.set_aspect("equal")
    ax.set_title(f"residuals of the worst views (x{scale:.0f})")
    ax.legend(fontsize=7)
    ax = axes[0, 2]
    heat = residual_heatmap(result)
    im = ax.imshow(heat, extent=(0, w, h, 0), cmap="magma")
    fig.colorbar(im, ax=ax, label="mean |residual| px")
    ax.set_title("residual heatmap")
    ax = axes[1, 0]
    pts = np.concatenate([d.corners_px for d in result.detections])
    ax.scatter(pts[:, 0], pts[:, 1], s=1, alpha=0.4)
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.set_aspect("equal")
    ax.set_title("corner coverage")
    ax = axes[1, 1]
    xs, ys, unc = projection_uncertainty(result)
    im = ax.imshow(unc, extent=(0, w, h, 0), cmap="viridis")
    fig.colorbar(im, ax=ax, label="px (1 sigma)")
    ax.set_title("projection uncertainty")
    ax = axes[1, 2]
    if cross is not None:
        im = ax.imshow(cross["diff_px"], extent=(0, w, h, 0), cmap="viridis")
        fig.colorbar(im, ax=ax, label="px")
        ax.set_title(f"even/odd cross-validation (expected ~{cross['median_expected_px']:.2f} px)")
    else:
        ax.text(0.5, 0.5, "cross-validation skipped (< 10 views)", ha="center")
        ax.set_axis_off()
    for ax in axes[2, 1:]:
        ax.set_axis_off()
    ax = axes[2, 0]
    ax.set_axis_off()
    colours = {"good": "green", "fair": "darkorange", "warn": "red"}
    for k, v in enumerate(verdicts):
        fig.text(0.05, 0.30 - k * 0.025, v.line(), fontsize=9, color=colours.get(v.level, "black"), family="monospace")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80)
    plt.close(fig)
    return buf.getvalue()


def write_report(result: IntrinsicsResult, out_dir: str | os.PathLike[str], png: bool = True,
                 virtual: bool = False) -> tuple[dict, list]:
    """Write ``report.json`` (and ``report.png``) into ``out_dir``; returns (figures, verdicts)."""
    out_dir = Path(out_dir)
    figures, verdicts, cross = quality_report(result, virtual)
    figures = dict(figures)
    figures["K"] = result.K.tolist()
    figures["dist"] = result.dist.tolist()
    figures["image_size"] = list(result.image_size)
    if png:
        atomic_write_bytes(out_dir / "report.png", _figure(result, verdicts, cross))
    atomic_write_json(out_dir / "report.json", figures)
    return figures, verdicts
