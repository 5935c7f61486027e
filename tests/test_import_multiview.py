"""`mbrig import multiview` (issue 32) on the real Middlebury 2001 Venus views the tests carry
(tests/data/middlebury2001-venus: im2, im3, im6 and disp2.png), and on a generic three-file set made
from them: the imported set passes `session check`, `session info` and `rectify --check`, its
photometric loss is lowest at the true disparity for both pairs, a short training runs on it, and
`mbrig eval` scores it in disparity with no focal length or baseline in mm anywhere."""

from __future__ import annotations

import csv
import dataclasses
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from mbrig.formats.multiview_import import resize_disparity
from mbrig.formats.rectified import decode_disparity_px
from mbrig.tools.cli import main
from mbrig.train.data import discover_scenes, read_rig_info
from mbrig.train.errors import DatasetError
from mbrig.train.eval_disparity import disparity_ranges, ground_truth_kind
from mbrig.train.landscape import loss_landscape

#: a few seconds of training and evaluation: left out of `make test-fast`
pytestmark = pytest.mark.slow
#: the shared real data beside the repository (read-only; the tests carry their own copy of three views)
SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def _disp(path: Path) -> np.ndarray:
    return decode_disparity_px(cv2.imread(str(path), cv2.IMREAD_UNCHANGED))


@pytest.fixture(scope="module")
def venus_src(test_data) -> Path:
    return test_data / "middlebury2001-venus"


@pytest.fixture(scope="module")
def venus(venus_src, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("import") / "venus"
    assert main(["import", "multiview", str(venus_src), "--layout", "middlebury2001", "--out", str(out)]) == 0
    return out


def test_the_venus_import_records_what_it_did(venus, venus_src):
    record = json.loads((venus / "import.json").read_text())
    entry = record["scenes"]["0000"]
    # the tests carry im2, im3 and im6: the best ratio present is 1:4 (im7 would give the rig's 1:5)
    assert record["steps"] == [1.0, 4.0] and record["baseline_ratio"] == 4.0
    assert entry["views"] == {"L": "im2.png", "R1": "im3.png", "R2": "im6.png"}
    assert entry["disparity"] == {"file": "disp2.png", "scale": 8.0, "steps": 4.0} and "Middlebury" in entry["licence"]
    raw = cv2.imread(str(venus_src / "disp2.png"), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(_disp(venus / "rectified" / "0000" / "disparity.png"), raw.astype(np.float32) / 8)
    rig = json.loads((venus / "rig.json").read_text())
    assert rig["K_rect"] is None and rig["baselines_mm"] is None  # no f*B invented
    assert read_rig_info(venus).baseline_ratio == 4.0 and read_rig_info(venus).geometry() is None


@pytest.mark.skipif(not (SHARED_DATA / "middlebury2001-venus" / "im7.png").is_file(),
                    reason="../shared/data/middlebury2001-venus (all nine views) is not here")
def test_the_shared_nine_view_venus_imports_as_the_rig_s_1_to_5(tmp_path, capsys):
    out = tmp_path / "venus"
    assert main(["import", "multiview", str(SHARED_DATA / "middlebury2001-venus"), "--layout", "middlebury2001",
                 "--out", str(out)]) == 0
    entry = json.loads((out / "import.json").read_text())["scenes"]["0000"]
    assert entry["views"] == {"L": "im2.png", "R1": "im3.png", "R2": "im7.png"} and entry["disparity_factor"] == 1.25
    assert main(["session", "check", str(out)]) == 0 and read_rig_info(out).baseline_ratio == 5.0
    (scene,) = discover_scenes(out)
    land = loss_landscape(scene, 5.0, (0.5, 1.0, 1.5))
    assert all(land.loss[p][1.0] < min(land.loss[p][0.5], land.loss[p][1.5]) for p in ("small", "wide")), land.loss


def test_the_imported_set_passes_session_check_info_and_rectify_check(venus, capsys):
    assert main(["session", "check", str(venus)]) == 0
    assert "ground-truth disparity (no metric depth) in 1" in capsys.readouterr().out
    assert main(["session", "info", str(venus)]) == 0
    out = capsys.readouterr().out
    assert "import      1 scene(s) from middlebury2001: steps 1:4" in out
    assert main(["rectify", str(venus), "--check"]) == 0
    out = capsys.readouterr().out
    rms = float(out.split("scene 0000 features: dy RMS ")[1].split()[0])
    assert rms < 1.0, out  # rectified by the source: features match along rows


@pytest.mark.parametrize("pair", ["small", "wide"])
def test_the_loss_at_the_true_disparity_is_below_half_and_one_and_a_half_times_it(venus, pair):
    (scene,) = discover_scenes(venus)
    land = loss_landscape(scene, read_rig_info(venus).baseline_ratio, (0.5, 1.0, 1.5))
    loss = land.loss[pair]
    assert loss[1.0] < loss[0.5] and loss[1.0] < loss[1.5], loss


def test_a_short_training_and_eval_run_on_the_imported_set_in_disparity(venus, tmp_path, capsys):
    split = tmp_path / "split.json"
    split.write_text(json.dumps({"train": ["0000"], "val": [], "test": ["0000"], "transductive": True}))
    run = tmp_path / "run"
    assert main(["train", "--data", str(venus), "--out", str(run), "--model", "multi", "--encoder", "resnet18",
                 "--size", "64x128", "--epochs", "1", "--batch", "1", "--workers", "0", "--max-steps", "2",
                 "--split", str(split), "--no-progress"]) == 0
    cfg = json.loads((run / "train_config.json").read_text())
    assert cfg["model"]["baseline_ratio"] == 4.0  # from the import record's steps
    capsys.readouterr()
    assert main(["eval", str(run), "--data", str(venus), "--out", str(tmp_path / "E"), "--references",
                 "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "| Range | Method | Abs Rel |" in out and " px | run (multi, resnet18) |" in out
    assert "in disparity: the ground truth is disparity" in out and "f = " not in out
    assert "in disparity: px of L toward R2, no f*B" in (tmp_path / "E" / "eval.md").read_text()
    for flags, named in ((["--focal-px", "500"], "--focal-px"), (["--baselines-mm", "2,10"], "--baselines-mm"),
                         (["--baselines-mm", "2,10", "--focal-px", "500"], "--focal-px")):  # no f*B here: refused, not ignored
        assert main(["eval", str(run), "--data", str(venus), "--out", str(tmp_path / "E2"), "--no-progress", *flags]) != 0
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"mbrig: error: {named}: the ground truth is disparity"), err
    assert not (tmp_path / "E2").exists()


def test_a_disparity_set_evaluates_with_the_same_metrics_and_no_f_b(venus, tmp_path):
    """The prior's row is the metric of disparity by hand: abs_rel of the best constant c (clamped
    to the range) against the ground truth in px, no depth conversion on the way."""
    split = tmp_path / "split.json"
    split.write_text(json.dumps({"train": ["0000"], "val": [], "test": ["0000"], "transductive": True}))
    run = tmp_path / "run"
    assert main(["train", "--data", str(venus), "--out", str(run), "--model", "single", "--pair", "small",
                 "--encoder", "resnet18", "--size", "64x128", "--epochs", "1", "--batch", "1", "--workers", "0",
                 "--max-steps", "1", "--split", str(split), "--no-progress"]) == 0
    assert main(["eval", str(run), "--data", str(venus), "--out", str(tmp_path / "E"), "--references",
                 "--ranges", "2-30", "--no-progress"]) == 0
    rows = list(csv.DictReader((tmp_path / "E" / "eval.csv").open()))
    assert {(r["range_min_m"], r["range_max_m"], r["range_unit"]) for r in rows} == {("2", "30", "px")}
    scenes = list(csv.DictReader((tmp_path / "E" / "eval_scenes.csv").open()))
    assert scenes and {r["range_unit"] for r in scenes} == {"px"}
    prior = next(r for r in rows if r["model"] == "best constant")
    c = float(next(line for line in (tmp_path / "E" / "eval.md").read_text().splitlines()
                   if "prior (best constant)" in line and line.startswith("- ")).rsplit(": ", 1)[1].split()[0])
    g = _disp(venus / "rectified" / "0000" / "disparity.png")
    g = g[(g >= 2) & (g <= 30)]
    assert float(prior["abs_rel"]) == pytest.approx(np.mean(np.abs(g - np.clip(c, 2, 30)) / g), rel=2e-3)
    assert float(prior["a1"]) == pytest.approx(np.mean(np.maximum(g / c, c / g) < 1.25), abs=2e-3)


def test_a_generic_three_file_set_imports_cropped_and_resized_consistently(venus_src, tmp_path, capsys):
    src = tmp_path / "src"
    src.mkdir()
    for name, new in (("im2.png", "a.png"), ("im3.png", "b.png"), ("im6.png", "c.png")):
        shutil.copy(venus_src / name, src / new)
    gt = cv2.imread(str(venus_src / "disp2.png"), cv2.IMREAD_UNCHANGED)
    gt[100:140, 200:260] = 0  # an unknown block
    cv2.imwrite(str(src / "gt.png"), gt)
    out = tmp_path / "set"
    assert main(["import", "multiview", str(src), "--layout", "generic", "--views", "a.png,b.png,c.png",
                 "--disparity", "gt.png", "--disparity-scale", "8", "--disparity-steps", "4", "--wide-step", "4",
                 "--crop", "10,20,400,340", "--size", "170x200", "--out", str(out), "--licence", "test copy"]) == 0
    scene = out / "rectified" / "0000"
    assert cv2.imread(str(scene / "L.png")).shape == (170, 200, 3)
    d = _disp(scene / "disparity.png")
    src_px = gt[20:360, 10:410].astype(np.float32) / 8
    # px scale with the width (200 / 400), area-averaged over known pixels only
    assert np.array_equal(d, decode_disparity_px(np.round(resize_disparity(src_px, (200, 170)) * 64).astype(np.uint16)))
    ok = src_px > 0
    assert d[d > 0].mean() == pytest.approx(src_px[ok].mean() * 0.5, rel=0.02)
    assert not d[45:55, 97:120].any()  # the unknown block (rows 80-120, cols 190-250 of the crop) stays unknown
    assert json.loads((out / "import.json").read_text())["scenes"]["0000"]["crop"] == [10, 20, 400, 340]
    assert main(["session", "check", str(out)]) == 0
    # a second scene joins the set; a scene with another ratio is refused and writes nothing
    assert main(["import", "multiview", str(src), "--layout", "generic", "--views", "a.png,b.png,c.png",
                 "--wide-step", "4", "--size", "170x200", "--out", str(out)]) == 0
    assert (out / "rectified" / "0001" / "L.png").is_file() and not (out / "rectified" / "0001" / "disparity.png").exists()
    capsys.readouterr()
    assert main(["import", "multiview", str(src), "--layout", "generic", "--views", "a.png,b.png,c.png",
                 "--wide-step", "5", "--size", "170x200", "--out", str(out)]) != 0
    assert "one set holds one baseline ratio" in capsys.readouterr().err
    assert sorted(p.name for p in (out / "rectified").iterdir() if p.is_dir()) == ["0000", "0001"]


def test_the_right_reference_view_is_mirrored(venus_src, tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    for k in (2, 5, 6):
        shutil.copy(venus_src / f"im{2 if k == 2 else 6}.png", src / f"im{k}.png")  # stand-ins: only names matter
    shutil.copy(venus_src / "disp2.png", src / "disp6.png")
    out = tmp_path / "set"
    assert main(["import", "multiview", str(src), "--layout", "middlebury2001", "--reference", "6",
                 "--out", str(out)]) == 0
    entry = json.loads((out / "import.json").read_text())["scenes"]["0000"]
    assert entry["mirrored"] and entry["views"] == {"L": "im6.png", "R1": "im5.png", "R2": "im2.png"}
    raw = cv2.imread(str(src / "disp6.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 8
    assert np.array_equal(_disp(out / "rectified" / "0000" / "disparity.png"), raw[:, ::-1])


def test_the_ranges_of_a_disparity_set_come_from_its_ground_truth_and_kinds_do_not_mix(venus):
    (scene,) = discover_scenes(venus)
    near, far, whole = disparity_ranges([scene])
    g = _disp(scene.disparity)
    g = g[g > 0]
    assert whole.unit == "px" and whole.label == f"{whole.min_m:g}-{whole.max_m:g} px"
    assert whole.min_m <= g.min() and whole.max_m >= g.max() and far.max_m == near.min_m
    assert abs(near.min_m - float(np.median(g))) < 0.05 * float(np.median(g))
    depth_scene = dataclasses.replace(scene, depth=scene.disparity, disparity=None)
    with pytest.raises(DatasetError, match="mix ground-truth depth"):
        ground_truth_kind([scene, depth_scene])
    assert ground_truth_kind([depth_scene]) == "depth" and ground_truth_kind([scene]) == "disparity"


@pytest.mark.parametrize("layout,nested", [("middlebury2005", True), ("middlebury2006", False)])
def test_the_2005_and_2006_layouts_read_view1_to_view5_with_the_divisor_of_their_size(venus_src, tmp_path, layout,
                                                                                     nested):
    """A 2005/2006-named tree (views view0..view6, in SOURCE or SOURCE/Illum1/Exp1; disp1.png spans
    view1 to view5, 4 steps) made of the Venus images (stand-ins: only names and sizes matter here).
    At Venus's 434 px the divisor is the third-size one, 3; the reference's R1 and R2 are view2 and
    view6 (the rig's 1:5), and the ground truth, measured over 4 steps, is scaled by 5 / 4 (equally
    spaced views: disparity grows with the baseline)."""
    src = tmp_path / "src"
    views = src / "Illum1" / "Exp1" if nested else src
    views.mkdir(parents=True)
    for k in range(7):
        shutil.copy(venus_src / ("im2.png" if k == 1 else "im3.png" if k == 2 else "im6.png"), views / f"view{k}.png")
    px = cv2.imread(str(venus_src / "disp2.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 8
    cv2.imwrite(str(src / "disp1.png"), np.round(px * 3).astype(np.uint8))  # third size: value = 3 x px
    out = tmp_path / "set"
    assert main(["import", "multiview", str(src), "--layout", layout, "--out", str(out)]) == 0
    record = json.loads((out / "import.json").read_text())
    entry = record["scenes"]["0000"]
    assert [Path(entry["views"][k]).name for k in ("L", "R1", "R2")] == ["view1.png", "view2.png", "view6.png"]
    assert entry["disparity"]["scale"] == 3.0 and entry["disparity"]["steps"] == 4.0 and record["baseline_ratio"] == 5.0
    got = _disp(out / "rectified" / "0000" / "disparity.png")
    want = np.round(px * 3) / 3 * 5 / 4  # value / 3 px over 4 steps, to R2 5 steps away
    assert np.abs(got - want)[px > 0].max() <= 1 / 128 + 1e-6  # to the format's 1/64 px
    assert main(["session", "check", str(out)]) == 0


def test_the_2003_layout_divides_by_four(venus_src, tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    for k in (2, 3, 6):
        shutil.copy(venus_src / f"im{k}.png", src / f"im{k}.png")
    px = cv2.imread(str(venus_src / "disp2.png"), cv2.IMREAD_UNCHANGED).astype(np.float32) / 8
    cv2.imwrite(str(src / "disp2.png"), np.round(px * 4).astype(np.uint8))  # quarter-pixel steps, x 4
    out = tmp_path / "set"
    assert main(["import", "multiview", str(src), "--layout", "middlebury2003", "--out", str(out)]) == 0
    entry = json.loads((out / "import.json").read_text())["scenes"]["0000"]
    assert entry["disparity"]["scale"] == 4.0
    got = _disp(out / "rectified" / "0000" / "disparity.png")
    assert np.abs(got - np.round(px * 4) / 4)[px > 0].max() <= 1 / 128 + 1e-6
