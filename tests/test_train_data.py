"""Training data: rectified session folders, rig info, splits, augmentation, the Dataset, the
synthetic set makers."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from mbrig.train import data as D
from mbrig.train.errors import DatasetError, TrainError
from mbrig.formats.rectified import encode_depth_mm
from mbrig.train.virtual_sets import LayeredPlanes, write_layered_set

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def layered(tmp_path_factory) -> Path:
    return write_layered_set(tmp_path_factory.mktemp("sets") / "lay", 7, size=(192, 96), seed=3)


def _warp_from_right(right: np.ndarray, disp_px: np.ndarray) -> np.ndarray:
    """L(x) = R(x - d): sample the right view at x - d."""
    h, w = disp_px.shape
    map_x = (np.arange(w, dtype=np.float32)[None, :] - disp_px).astype(np.float32)
    map_y = np.repeat(np.arange(h, dtype=np.float32)[:, None], w, axis=1)
    return cv2.remap(right.astype(np.float32), map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def test_layered_set_views_follow_their_ground_truth(tmp_path):
    """Warping R1/R2 by f*B/Z of depth.png reproduces L, and any other shift does worse."""
    sess = write_layered_set(tmp_path / "exact", 3, size=(192, 96), seed=3, planes=LayeredPlanes(noise_dn=0.0))
    rig = D.read_rig_info(sess)
    assert rig.baselines_mm == (2.0, 10.0) and rig.source == "rig.json"
    f = rig.focal_px
    for s in D.discover_scenes(sess):
        L = D.read_rgb(s.L).astype(np.float32)
        depth = D.read_depth_m(s.depth)
        assert depth.min() > 0.15 and depth.max() < 2.01
        for view, b_mm in ((s.R1, 2.0), (s.R2, 10.0)):
            R = D.read_rgb(view).astype(np.float32)
            disp = f * b_mm / 1000.0 / depth
            inner = (slice(None), slice(int(disp.max()) + 2, None))  # columns that are in view in R
            errors = {delta: float(np.abs(_warp_from_right(R, disp + delta) - L)[inner].mean())
                      for delta in (-1.0, -0.5, -0.25, 0.0, 0.25, 0.5, 1.0)}
            assert min(errors, key=errors.get) == 0.0, (view.name, errors)
            no_warp = float(np.abs(R - L)[inner].mean())
            assert errors[0.0] < 0.75 * no_warp, (view.name, errors[0.0], no_warp)
            # The sign: the opposite shift is much worse.
            assert float(np.abs(_warp_from_right(R, -disp) - L)[inner].mean()) > 1.4 * errors[0.0]


def test_discover_skips_incomplete_scenes_and_names_missing_folders(tmp_path, layered):
    sess = tmp_path / "s"
    shutil.copytree(layered, sess)
    (sess / "rectified" / "0002" / "R2.png").unlink()
    keys = [s.key for s in D.discover_scenes(sess)]
    assert "s/0002" not in keys and "s/0001" in keys and len(keys) == 6
    with pytest.raises(DatasetError, match="no rectified/"):
        D.discover_scenes(tmp_path)
    with pytest.raises(DatasetError, match="no such session"):
        D.discover_scenes(tmp_path / "nope")


def test_rig_info_read_defensively(tmp_path):
    s = tmp_path / "s"
    s.mkdir()
    assert D.read_rig_info(s).baselines_mm is None
    (s / "session.json").write_text(json.dumps({"positions_mm": [0, 2, 10]}))
    info = D.read_rig_info(s)
    assert info.baselines_mm == (2.0, 10.0) and info.source == "session.json plan" and info.K_rect is None
    rig = {"baselines_mm": [{"value": 2.003, "sigma": 0.004}, {"value": 10.001, "sigma": 0.006}],
           "K_rect": [[700, 0, 320], [0, 700, 240], [0, 0, 1]], "rect_size": [640, 480]}
    (s / "rig.json").write_text(json.dumps(rig))
    info = D.read_rig_info(s)
    assert info.baselines_mm == (2.003, 10.001) and info.source == "rig.json"
    assert info.focal_px == 700 and info.rect_size == (640, 480)
    assert info.baseline_ratio == pytest.approx(10.001 / 2.003)
    (s / "rig.json").write_text(json.dumps({"baselines_mm": {"R1": 2.0, "R2": 10.0}, "K_rect": "bad"}))
    info = D.read_rig_info(s)
    assert info.baselines_mm == (2.0, 10.0) and info.K_rect is None
    (s / "rig.json").write_text("{not json")
    with pytest.raises(DatasetError, match="rig.json"):
        D.read_rig_info(s)


def test_sessions_with_other_baselines_are_not_mixed():
    a = D.RigInfo.of((2.0, 10.0), None, None, "rig.json")
    b = D.RigInfo.of((2.01, 10.02), None, None, "rig.json")
    c = D.RigInfo.of((100.0, 540.0), None, None, "rig.json")
    assert D.combine_rig_info([a, b]).baselines_mm == (2.0, 10.0)
    with pytest.raises(DatasetError, match="disagree"):
        D.combine_rig_info([a, c])


def test_sessions_with_another_focal_length_are_not_mixed():
    """The network's disparity is a fraction of the width: fx / w must agree, not fx itself."""
    K = lambda f, cx: ((f, 0.0, cx), (0.0, f, 60.0), (0.0, 0.0, 1.0))  # noqa: E731
    a = D.RigInfo.of((2.0, 10.0), K(200.0, 80.0), (160, 120), "A/rig.json")
    half = D.RigInfo.of((2.0, 10.0), K(100.0, 40.0), (80, 60), "B/rig.json")  # the same camera at half size
    other = D.RigInfo.of((2.0, 10.0), K(260.0, 80.0), (160, 120), "C/rig.json")
    assert D.combine_rig_info([a, half]).K_rect == a.K_rect
    with pytest.raises(DatasetError, match=r"fx/width 1.2500 \(A/rig.json\) vs 1.6250 \(C/rig.json\)"):
        D.combine_rig_info([a, half, other])


def test_seeded_split_is_disjoint_complete_and_reproducible(layered):
    scenes = D.discover_scenes(layered)
    s1 = D.make_split(scenes, seed=0, val_fraction=0.2, test_fraction=0.2)
    keys = [s.key for name in D.SPLITS for s in s1[name]]
    assert sorted(keys) == sorted(s.key for s in scenes) and len(set(keys)) == len(keys)
    assert [len(s1[n]) for n in ("train", "val", "test")] == [5, 1, 1]
    assert D.make_split(scenes, seed=0, val_fraction=0.2, test_fraction=0.2) == s1
    others = [D.make_split(scenes, seed=k, val_fraction=0.2, test_fraction=0.2)["test"] for k in range(1, 6)]
    assert any(o != s1["test"] for o in others)
    tiny = D.make_split(scenes[:2], seed=0)
    assert len(tiny["train"]) >= 1


def test_split_file_round_trip_and_errors(tmp_path, layered):
    scenes = D.discover_scenes(layered)
    split = D.make_split(scenes, seed=1)
    path = D.write_split(tmp_path / "split.json", split)
    assert D.resolve_split(scenes, path) == split
    (tmp_path / "bare.json").write_text(json.dumps({"train": ["0000", "0001"], "test": ["lay/0002"]}))
    got = D.resolve_split(scenes, tmp_path / "bare.json")
    assert [s.key for s in got["train"]] == ["lay/0000", "lay/0001"] and got["val"] == []
    (tmp_path / "typo.json").write_text(json.dumps({"train": ["0099"]}))
    with pytest.raises(DatasetError, match="0099"):
        D.resolve_split(scenes, tmp_path / "typo.json")
    (tmp_path / "twice.json").write_text(json.dumps({"train": ["0001"], "val": ["lay/0001"]}))
    with pytest.raises(DatasetError, match="both"):
        D.resolve_split(scenes, tmp_path / "twice.json")
    (tmp_path / "bad.json").write_text(json.dumps({"training": []}))
    with pytest.raises(DatasetError, match="unknown split"):
        D.load_split_file(tmp_path / "bad.json")


def test_color_augmentation_is_one_draw_for_all_views():
    rng = np.random.default_rng(0)
    views = [rng.uniform(0.2, 0.6, (8, 8, 3)).astype(np.float32) for _ in range(3)]
    same, info = D.color_augment(views, np.random.default_rng(1), prob=0.0)
    assert not info["applied"] and all(a is b for a, b in zip(same, views))
    out, info = D.color_augment(views, np.random.default_rng(1), prob=1.0)
    assert info["applied"]
    assert 0.8 <= info["gamma"] <= 1.2 and 0.5 <= info["brightness"] <= 2.0
    assert all(0.8 <= c <= 1.2 for c in info["colors"])
    for v, o in zip(views, out):
        expected = np.clip(v ** info["gamma"] * info["brightness"] * np.array(info["colors"]), 0, 1)
        np.testing.assert_allclose(o, expected, rtol=1e-5)
    applied = [D.color_augment(views, np.random.default_rng(k), prob=0.5)[1]["applied"] for k in range(400)]
    assert 0.4 < np.mean(applied) < 0.6


def test_dataset_items_shapes_determinism_and_depth(layered):
    scenes = D.discover_scenes(layered)
    ds = D.TripletDataset(scenes, 64, 128, augment=True, seed=5, color=D.ColorAugment(prob=1.0), with_depth=True)
    item = ds[2]
    for v in D.VIEWS:
        assert item[v].shape == (3, 64, 128) and item[v].dtype == torch.float32
        assert 0.0 <= float(item[v].min()) and float(item[v].max()) <= 1.0
    assert item["depth"].shape == (1, 64, 128) and float(item["depth"].min()) > 0
    again = ds[2]
    assert all(torch.equal(item[v], again[v]) for v in D.VIEWS)
    ds.epoch = 1
    assert not torch.equal(ds[2]["L"], item["L"])
    plain = D.TripletDataset(scenes, 96, 192)[2]
    L = D.read_rgb(scenes[2].L).astype(np.float32) / 255
    np.testing.assert_allclose(plain["L"].permute(1, 2, 0).numpy(), L, atol=1e-6)


def test_loader_workers_give_the_same_batches(layered):
    scenes = D.discover_scenes(layered)
    ds = D.TripletDataset(scenes, 32, 64, augment=True, seed=2)
    ds.epoch = 3
    a = list(torch.utils.data.DataLoader(ds, batch_size=2, num_workers=0))
    b = list(torch.utils.data.DataLoader(ds, batch_size=2, num_workers=2))
    assert all(torch.equal(x["R2"], y["R2"]) for x, y in zip(a, b))


def test_corrupt_image_and_fingerprint(tmp_path, layered):
    sess = tmp_path / "c"
    shutil.copytree(layered, sess)
    scenes = D.discover_scenes(sess)
    fp = D.data_fingerprint(scenes)
    assert D.data_fingerprint(list(reversed(scenes))) == fp
    scenes[1].R1.write_bytes(b"\x89PNG broken")
    assert D.data_fingerprint(scenes) != fp
    with pytest.raises(DatasetError, match="R1.png"):
        D.TripletDataset(scenes, 32, 64)[1]
    with pytest.raises(DatasetError, match="empty split"):
        D.TripletDataset([], 32, 64)


def test_views_of_different_sizes_are_refused_before_resizing(tmp_path, layered):
    sess = tmp_path / "s"
    shutil.copytree(layered, sess)
    scenes = D.discover_scenes(sess)
    r2 = cv2.imread(str(scenes[0].R2))
    cv2.imwrite(str(scenes[0].R2), cv2.resize(r2, (r2.shape[1] // 2, r2.shape[0] // 2)))
    with pytest.raises(DatasetError, match=r"differ in size \(192x96, 192x96, 96x48 px\)"):
        D.TripletDataset(scenes, 32, 64)[0]


def test_depth_png_millimetres():
    d = np.array([[0.5, 0.0, np.inf], [np.nan, 1.2344, 70.0]])
    mm = encode_depth_mm(d, saturate=True)  # what the synthetic sets write
    assert mm.dtype == np.uint16 and mm.tolist() == [[500, 0, 0], [0, 1234, 65535]]


def test_virtual_rig_set_when_the_renderer_exists(tmp_path):
    pytest.importorskip("mbrig.sim.scene.render")
    pytest.importorskip("mbrig.sim.scene.presets")
    from mbrig.train.virtual_sets import write_virtual_set

    sess = write_virtual_set(tmp_path / "v", 2, size=(128, 64), seed=4)
    scenes = D.discover_scenes(sess)
    assert len(scenes) == 2 and all(s.depth is not None for s in scenes)
    rig = D.read_rig_info(sess)
    assert rig.baselines_mm == (2.0, 10.0) and rig.rect_size == (128, 64) and rig.focal_px > 0
    s = scenes[0]
    L = D.read_rgb(s.L).astype(np.float32)
    R2 = D.read_rgb(s.R2).astype(np.float32)
    assert L.shape == (64, 128, 3)
    disp = rig.focal_px * 0.010 / D.read_depth_m(s.depth)
    inner = (slice(None), slice(int(np.ceil(disp.max())) + 2, None))
    assert np.abs(_warp_from_right(R2, disp) - L)[inner].mean() < 0.6 * np.abs(R2 - L)[inner].mean()


def test_virtual_set_in_worker_processes_writes_the_same_files(tmp_path):
    """Scenes rendered by 2 spawned workers are byte for byte those of one process, and a rerun
    with the set on disk makes nothing."""
    pytest.importorskip("mbrig.sim.scene.render")
    from mbrig.train.virtual_sets import SetWriting, render_workers, write_virtual_set

    one = write_virtual_set(tmp_path / "one", 5, size=(64, 32), seed=7, writing=SetWriting(workers=1))
    two = write_virtual_set(tmp_path / "two", 5, size=(64, 32), seed=7, writing=SetWriting(workers=2))
    names = sorted(p.relative_to(one).as_posix() for p in one.rglob("*") if p.is_file())
    assert len([n for n in names if n.endswith("depth.png")]) == 5
    assert names == sorted(p.relative_to(two).as_posix() for p in two.rglob("*") if p.is_file())
    for name in names:
        if name.endswith(".png"):
            assert (one / name).read_bytes() == (two / name).read_bytes(), name
    before = {p: p.stat().st_mtime_ns for p in two.rglob("*.png")}
    write_virtual_set(tmp_path / "two", 5, size=(64, 32), seed=7, writing=SetWriting(workers=2))
    assert {p: p.stat().st_mtime_ns for p in two.rglob("*.png")} == before
    assert render_workers(31) == 1 and render_workers(10_000) == (os.cpu_count() or 1)
    with pytest.raises(TrainError, match="workers"):
        write_virtual_set(tmp_path / "bad", 2, size=(64, 32), writing=SetWriting(workers=0))


def test_set_makers_continue_where_they_stopped(tmp_path):
    sess = write_layered_set(tmp_path / "grow", 2, size=(64, 32), seed=1)
    first = (sess / "rectified" / "0000" / "L.png").stat().st_mtime_ns
    (sess / "rectified" / ".0002.tmp").mkdir()  # a scene left half-written by a killed maker
    write_layered_set(sess, 3, size=(64, 32), seed=1)
    assert [s.scene_id for s in D.discover_scenes(sess)] == ["0000", "0001", "0002"]
    assert (sess / "rectified" / "0000" / "L.png").stat().st_mtime_ns == first
    assert not (sess / "rectified" / ".0002.tmp").exists()
    assert sorted(p.name for p in (sess / "rectified" / "0002").iterdir()) == ["L.png", "R1.png", "R2.png", "depth.png"]
