"""`mbrig sim stats` and the cluttered preset: occlusion, disparity and depth statistics of the
virtual rig's scenes, checked on hand-built scenes whose answers are known analytically."""

from __future__ import annotations

import hashlib
import json
import math

import numpy as np
import pytest

from mbrig.sim.scene.model import CameraModel, Mount, Realism, Scene, SceneObject, TextureSpec
from mbrig.sim.scene.presets import CLUTTERED_NEAREST_M, make_scene
from mbrig.sim.scene.render import render, render_depth
from mbrig.sim.scene.scene_json import scene_to_dict
from mbrig.sim.stats import (
    bench_scene,
    collect,
    pair_visibility,
    preset_stats,
    scene_stats,
    summary_line,
    virtual_set_stats,
)
from mbrig.tools.cli import main
from mbrig.train.metrics import PRESET_RANGES
from mbrig.train.virtual_sets import _virtual_scene, write_virtual_set

W, H = 256, 128
CAM = CameraModel.from_hfov(W, H, 60.0)  # no distortion; f = 128 / tan 30 deg = 221.7 px
F = CAM.fx
TEX = TextureSpec(kind="noise", seed=1, tile_m=0.1)


def _wall(z: float) -> SceneObject:
    return SceneObject("rect", name="wall", center_m=(0.0, 0.0, z), size_m=(8.0, 4.0), texture=TEX)


def _plate_scene(z_near: float, z_far: float, u_left: float, u_right: float, v_top: float, v_bottom: float) -> Scene:
    """A fronto-parallel plate at z_near whose edges project to the given L pixel coordinates,
    in front of a wall at z_far that fills both views."""
    x0, x1 = ((u - CAM.cx) * z_near / F for u in (u_left, u_right))
    y0, y1 = ((v - CAM.cy) * z_near / F for v in (v_top, v_bottom))
    plate = SceneObject("rect", name="plate", center_m=((x0 + x1) / 2, (y0 + y1) / 2, z_near), size_m=(x1 - x0, y1 - y0), texture=TEX)
    return Scene(objects=(_wall(z_far), plate), camera=CAM, mount=Mount(), realism=Realism.clean(1), backdrop_depth_m=10.0)


def _pixels_in(lo: float, hi: float) -> int:
    """Integer pixel centres x with lo <= x < hi."""
    return math.ceil(hi) - math.ceil(lo)


@pytest.mark.parametrize("baseline_mm, z_near, z_far", [(10.0, 0.25, 2.0), (2.0, 0.12, 1.5), (40.0, 0.6, 3.0)])
def test_occluded_strip_of_a_plate_in_front_of_a_wall(baseline_mm, z_near, z_far):
    u_left, u_right, v_top, v_bottom = 100.27, 180.61, 30.3, 90.3
    scene = _plate_scene(z_near, z_far, u_left, u_right, v_top, v_bottom)
    depth, _ = render_depth(scene, 0.0)
    vis = pair_visibility(scene, depth, 0.0, baseline_mm)
    strip = F * baseline_mm / 1000.0 * (1.0 / z_near - 1.0 / z_far)  # px: the wall hidden left of the plate
    rows = np.arange(H)
    plate_rows = (rows >= v_top) & (rows < v_bottom)
    per_row = vis.occluded.sum(axis=1)
    assert np.all(per_row[plate_rows] == _pixels_in(u_left - strip, u_left))  # exactly the pixel centres in the strip
    assert np.all(per_row[~plate_rows] == 0)
    cols = np.flatnonzero(vis.occluded.any(axis=0))
    assert cols.min() == math.ceil(u_left - strip) and cols.max() == math.ceil(u_left) - 1  # left of the plate only
    assert abs(vis.occluded.mean() - strip * plate_rows.sum() / (W * H)) <= plate_rows.sum() / (W * H)  # within 1 px a row
    # out of frame: the wall's columns that move past the left border, f B / Z_far of them
    d_far = F * baseline_mm / 1000.0 / z_far
    assert np.all(vis.out_of_frame.sum(axis=1) == _pixels_in(0.0, d_far - 0.5))
    assert not np.any(vis.occluded & vis.out_of_frame)


def test_the_other_direction_hides_the_right_side():
    """Seen from a camera to the left (a negative position), the strip is right of the plate."""
    scene = _plate_scene(0.3, 2.0, 100.27, 180.61, 30.3, 90.3)
    depth, _ = render_depth(scene, 0.0)
    vis = pair_visibility(scene, depth, 0.0, -10.0)
    strip = F * 0.01 * (1 / 0.3 - 1 / 2.0)
    cols = np.flatnonzero(vis.occluded.any(axis=0))
    assert cols.min() == math.ceil(180.61) and cols.max() == math.ceil(180.61 + strip) - 1


@pytest.mark.parametrize("z", [0.4, 1.0, 2.5])
def test_disparity_percentiles_of_a_plane(z):
    scene = Scene(objects=(_wall(z),), camera=CAM, mount=Mount(), realism=Realism.clean(1), backdrop_depth_m=10.0)
    s = scene_stats(scene, (0.0, 2.0, 10.0))
    assert s.pairs[0].occluded.sum() == 0 and s.pairs[1].occluded.sum() == 0
    for k, b_mm in enumerate((2.0, 10.0)):
        assert np.allclose(s.pairs[k].disparity_px, F * b_mm / 1000.0 / z, rtol=1e-5)
    stats = collect([(0, scene)], (0.0, 2.0, 10.0))
    assert np.allclose(stats.disparity_percentiles_px[1], F * 0.01 / z, rtol=1e-5)
    assert np.allclose(stats.disparity_percentiles_px[0], F * 0.002 / z, rtol=1e-5)
    assert stats.depth_counts.sum() == W * H and stats.depth_min_m == pytest.approx(z, rel=1e-6)


def test_render_depth_is_the_renderers_depth_bit_for_bit():
    for preset, seed, pos in [("small-objects", 1, 10.0), ("cluttered", 2, 2.0), ("street", 3, 540.0), ("charuco", 0, 0.0)]:
        for scene in (make_scene(preset, seed=seed).with_resolution(320, 180), bench_scene(preset, seed, (W, H))):
            r = render(scene, pos)
            depth, index = render_depth(scene, pos)
            assert np.array_equal(depth, r.depth) and np.array_equal(index, r.object_index)


def test_occlusion_agrees_with_a_lookup_in_the_rendered_other_view():
    """An independent estimate: L's point looked up at the nearest pixel of the other view's
    rendered depth (5 % tolerance, as neighbouring pixels on a slanted table differ by more
    than the exact test's 0.1 %) finds about as many hidden pixels."""
    exact = lookup = 0
    for seed in range(3):
        scene = bench_scene("cluttered", seed, (W, H))
        s = scene_stats(scene, (0.0, 10.0))
        other, _ = render_depth(scene, 10.0)
        x = np.rint(np.arange(W)[None, :] - s.pairs[0].disparity_px).astype(int)
        inside = (x >= 0) & (x < W)
        seen = other[np.arange(H)[:, None], np.clip(x, 0, W - 1)]
        lookup += int((inside & (seen < 0.95 * s.depth_m)).sum())
        exact += int(s.pairs[0].occluded.sum())
    assert exact > 0.03 * 3 * W * H
    assert abs(lookup - exact) < 0.1 * exact


def test_cluttered_hides_at_least_5_percent_in_the_wide_pair():
    clut = preset_stats("cluttered", 30, (W, H))
    plain = preset_stats("small-objects", 30, (W, H))
    # measured over 200 scenes: 7.1 % (docs/virtual-rig.md); these 30 give 6.4 %
    assert clut.occluded[:, 1].mean() >= 0.05
    assert clut.occluded[:, 1].mean() > 3 * plain.occluded[:, 1].mean()
    assert clut.occluded[:, 0].mean() < clut.occluded[:, 1].mean()
    assert CLUTTERED_NEAREST_M - 1e-6 <= clut.depth_min_m < 0.15 <= plain.depth_min_m + 1e-6
    assert "wide 10 mm: occluded" in summary_line(clut)


def test_cluttered_scenes_are_physical_and_varied():
    counts = set()
    for seed in range(12):
        scene = make_scene("cluttered", seed=seed)
        table_y = scene.meta["table_y_m"]
        things = [o for o in scene.objects if o.name not in ("wall", "table")]
        counts.add(len(things))
        spots = []
        for o in things:
            corners = o.corners_m()
            assert corners[:, 1].max() == pytest.approx(table_y, abs=1e-9)  # standing on the table
            assert corners[:, 2].max() < scene.meta["wall_depth_m"]
            extent = {"box": 0.5 * math.hypot(o.size_m[0], o.size_m[-1]), "rect": o.size_m[0] / 2}.get(o.kind, o.radius_m)
            spots.append((o.center_m[0], o.center_m[2], extent))
        for i, (x, z, e) in enumerate(spots):  # no two footprints overlap
            assert all(math.hypot(x - x2, z - z2) >= e + e2 for x2, z2, e2 in spots[i + 1:])
    assert len(counts) >= 5
    assert PRESET_RANGES["cluttered"] == PRESET_RANGES["small-objects"]


def _rounded(v):
    """Floats to 10 significant digits, so a last-bit difference of a platform's libm stays out."""
    if isinstance(v, float):
        return float(f"{v:.10g}")
    if isinstance(v, (list, tuple)):
        return [_rounded(x) for x in v]
    if isinstance(v, dict):
        return {k: _rounded(x) for k, x in v.items()}
    return v


#: sha256 of the JSON of seeds 0-49's scene descriptions, computed with the code before the
#: cluttered preset was added (commit 8eff965, `_rounded(scene_to_dict(make_scene(p, seed=s)))`
#: for s in range(50), json.dumps(sort_keys=True)): the committed benchmark results rest on them.
PRESET_DIGESTS = {
    "small-objects": "59921c18ad82149242fcec25e8e475b469670a46b9ed66ce1ae3e0573bcad8ef",
    "street": "49fe0f3947c244f803d12ba9ea36770eb48aa82d09b2bc670ece84c3d463654b",
    "charuco": "2bf0718b2dc2fad4e23ab977fe5508b00b941e648bdcb24ce624d6d49bc6fa05",
}


@pytest.mark.parametrize("preset", sorted(PRESET_DIGESTS))
def test_the_existing_presets_are_unchanged(preset):
    scenes = [_rounded(scene_to_dict(make_scene(preset, seed=s))) for s in range(50)]
    assert hashlib.sha256(json.dumps(scenes, sort_keys=True).encode()).hexdigest() == PRESET_DIGESTS[preset]


def test_stats_describe_the_scenes_bench_depth_renders(tmp_path):
    for preset in ("small-objects", "cluttered", "street"):
        a, b = bench_scene(preset, 7, (W, H)), _virtual_scene(preset, 7, (W, H))
        assert a.objects == b.objects and a.camera == b.camera and a.mount == b.mount
    out = write_virtual_set(tmp_path / "set", 3, preset="cluttered", size=(64, 32), seed=4)
    from_folder = virtual_set_stats(out)
    direct = preset_stats("cluttered", 3, (64, 32), seed=4)
    assert from_folder.seeds == (4, 5, 6) and from_folder.size == (64, 32)
    assert np.array_equal(from_folder.occluded, direct.occluded)
    assert np.array_equal(from_folder.disparity_percentiles_px, direct.disparity_percentiles_px)
    assert virtual_set_stats(out, scenes=[2]).seeds == (6,)


def test_cli_prints_the_table_the_summary_and_json(tmp_path, capsys):
    path = tmp_path / "s.json"
    assert main(["sim", "stats", "--preset", "cluttered", "--scenes", "3", "--width", "64", "--height", "32", "--json", str(path)]) == 0
    out = capsys.readouterr().out
    summaries = [line for line in out.splitlines() if line.startswith("SUMMARY sim-stats:")]
    assert len(summaries) == 2 and "small pair 2 mm" in summaries[0] and "wide pair 10 mm" in summaries[1]
    data = json.loads(path.read_text())
    assert data["preset"] == "cluttered" and data["size"] == [64, 32] and len(data["pairs"][1]["per_scene"]) == 3
    assert data["pairs"][1]["occluded_mean"] == pytest.approx(np.mean([s["occluded"] for s in data["pairs"][1]["per_scene"]]))


@pytest.mark.parametrize("argv, says", [
    (["--preset", "kitchen"], "--preset 'kitchen' unknown"),
    (["--scenes", "0"], "--scenes must be > 0"),
    (["--scenes", "-3"], "--scenes must be > 0"),
    (["--width", "0", "--height", "128"], "--width/--height must be 8..8192 px"),
    (["--width", "-256", "--height", "-128"], "--width/--height must be 8..8192 px"),
    (["--width", "256"], "give both --width and --height"),
    (["--set", "nowhere", "--scenes", "3"], "--set takes its preset"),
])
def test_cli_bad_input_is_one_line_and_exit_2(argv, says, capsys):
    assert main(["sim", "stats", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mbrig: error: ") and says in err[0] and "Traceback" not in err[0]
