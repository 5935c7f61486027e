"""Evaluation end to end on tiny virtual-rig and layered-plane sets, through `mbrig eval`."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from torch import nn

from mbrig.tools.cli import main
from mbrig.train.checkpoint import save_checkpoint
from mbrig.train.config import ModelConfig
from mbrig.train.data import discover_scenes
from mbrig.train.evaluate import EvalConfig, evaluate_models, format_markdown, select_scenes
from mbrig.train.metrics import DepthRange, compute_depth_errors
from mbrig.train.models import build_model
from mbrig.train.predict import LoadedModel
from mbrig.train.virtual_sets import LayeredPlanes, write_layered_set
from mbrig.train.train_config import DataConfig, OptimConfig, TrainConfig

#: several seconds or more in all: left out of `make test-fast`
pytestmark = pytest.mark.slow

torch.set_num_threads(1)

H, W = 128, 256  # resnet18 input (sides divisible by 32)


def _write_run(run: Path, mc: ModelConfig, seed: int = 0, test_fraction: float = 0.5) -> Path:
    """A run folder as the trainer leaves it: model.pt (config, weights, rig)."""
    torch.manual_seed(seed)
    model = build_model(mc)
    cfg = TrainConfig(model=mc, data=DataConfig(height=H, width=W, test_fraction=test_fraction, val_fraction=0.0))
    save_checkpoint(run / "model.pt", {"kind": "model", "config": cfg.to_dict(), "model": model.state_dict(),
                                       "rig": {"baselines_mm": [2.0, 10.0], "K_rect": None, "rect_size": [W, H],
                                               "focal_px": 0.9 * W}})
    return run


class ConstantDisparity(nn.Module):
    """A stand-in network with a known output: disparity ``value`` (fraction of width) everywhere."""

    def __init__(self, value: float) -> None:
        super().__init__()
        self.value = nn.Parameter(torch.tensor(float(value)), requires_grad=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.value.expand(x.shape[0], 1, x.shape[2], x.shape[3]).clone()


def _constant(value: float, kind: str, pair: str, label: str) -> LoadedModel:
    return LoadedModel(ConstantDisparity(value).eval(), kind, pair, "resnet18", (H, W), 32, label=label)


@pytest.fixture(scope="module")
def layered(tmp_path_factory) -> Path:
    return write_layered_set(tmp_path_factory.mktemp("layered") / "lay", 4, size=(W, H), seed=5,
                             planes=LayeredPlanes(depth_range_m=(0.3, 1.8)))


def test_metric_conversion_uses_each_models_baseline_and_the_ranges(layered):
    """With a known constant disparity, the table equals the errors computed by hand from depth.png."""
    scenes = select_scenes([layered], split="all")
    assert len(scenes) == 4
    f_px = 0.9 * W  # write_layered_set's focal length
    d = 0.05  # disparity as a fraction of width
    z_wide = f_px * 0.010 / (d * W)  # 0.18 m for the wide baseline (multi, single(wide))
    z_small = f_px * 0.002 / (d * W)  # 0.036 m for the small one (single(small))
    models = [_constant(d, "multi", "wide", "m"), _constant(d, "single", "small", "s")]
    ranges = (DepthRange(0.1, 0.5), DepthRange(0.5, 2.0), DepthRange(0.1, 2.0))
    result = evaluate_models(models, scenes, EvalConfig(ranges=ranges, figure_scenes=0))
    assert len(result.rows) == 6
    for row in result.rows:
        z = z_wide if row.label == "m" else z_small
        per_image = []
        for s in scenes:
            gt = cv2.imread(str(s.depth), cv2.IMREAD_UNCHANGED).astype(np.float64) / 1000.0
            m = (gt > 0) & (gt >= row.depth_range.min_m) & (gt <= row.depth_range.max_m)
            if m.any():
                pred = np.clip(np.full(m.sum(), z), row.depth_range.min_m, row.depth_range.max_m)
                per_image.append(compute_depth_errors(gt[m], pred))
        assert row.n_images == len(per_image)
        if per_image:
            for k in ("abs_rel", "rmse", "a1"):
                assert row.metrics[k] == pytest.approx(np.mean([p[k] for p in per_image]), rel=1e-6)
        else:
            assert math.isnan(row.metrics["abs_rel"])
    # the two models differ (their baselines differ): multi's 0.18 m sits in 0.1-0.5 m, single(small)'s
    # 0.036 m is clamped to 0.1
    a = {(r.label, r.depth_range): r.metrics["abs_rel"] for r in result.rows}
    assert a[("m", ranges[2])] != a[("s", ranges[2])]
    table = format_markdown(result)
    assert table.count("**") > 0 and "| 0.5-2 m |" in table


def test_median_scaling_by_hand(tmp_path):
    # a constant prediction, median-scaled per image, becomes median(gt) of that image's valid pixels
    session = write_layered_set(tmp_path / "s", 2, size=(W, H), seed=1)
    scenes = select_scenes([session], split="all")
    r = DepthRange(0.1, 80.0)
    res = evaluate_models([_constant(0.01, "multi", "wide", "m")], scenes, EvalConfig(ranges=(r,), median_scaling=True, figure_scenes=0))
    plain = evaluate_models([_constant(0.01, "multi", "wide", "m")], scenes, EvalConfig(ranges=(r,), figure_scenes=0))
    assert res.rows[0].median_scaling and "[median-scaled]" in res.rows[0].method
    assert not plain.rows[0].median_scaling
    want = []
    for s in scenes:
        gt = cv2.imread(str(s.depth), cv2.IMREAD_UNCHANGED).astype(np.float64) / 1000.0
        g = gt[gt > 0]
        want.append(compute_depth_errors(g, np.full(g.size, np.median(g)))["abs_rel"])
    assert res.rows[0].metrics["abs_rel"] == pytest.approx(np.mean(want), rel=1e-5)
    assert res.rows[0].metrics["abs_rel"] != pytest.approx(plain.rows[0].metrics["abs_rel"], rel=1e-3)


@pytest.mark.timeout(120)
def test_mbrig_eval_on_a_virtual_rig_set(tmp_path, capsys):
    pytest.importorskip("mbrig.sim.scene.presets")
    from mbrig.train.virtual_sets import write_virtual_set

    from mbrig.train.run_options import TrainOptions
    from mbrig.train.trainer import train

    session = write_virtual_set(tmp_path / "vr", 4, preset="small-objects", size=(W, H), seed=11)
    # the multi run comes from the real trainer (one step: 2 train scenes, batch 2), the baseline
    # is saved as the trainer saves model.pt
    cfg = TrainConfig(model=ModelConfig(kind="multi", encoder="resnet18"),
                      data=DataConfig(height=H, width=W, workers=0, test_fraction=0.5, val_fraction=0.0),
                      optim=OptimConfig(epochs=1, batch_size=2))
    train(cfg, [session], tmp_path / "multi", TrainOptions(progress=False))
    runs = [tmp_path / "multi",
            _write_run(tmp_path / "single_small", ModelConfig(kind="single", pair="small", encoder="resnet18"), seed=2)]
    out = tmp_path / "eval"
    rc = main(["eval", *map(str, runs), "--data", str(session), "--split", "test", "--pp", "--out", str(out),
               "--figure-scenes", "1"])
    assert rc == 0
    printed = capsys.readouterr().out
    # the test scenes of the first run's split.json (the trainer's seeded split: half of the 4)
    assert f"split: {tmp_path / 'multi' / 'split.json'}" in printed
    expect = select_scenes([session], "test", tmp_path / "multi" / "split.json")
    assert len(expect) == 2
    assert expect == select_scenes([session], "test", None, cfg.data)
    assert f"on {len(expect)} test scene(s)" in printed and "+pp rows" in printed
    md = (out / "eval.md").read_text()
    for label in ("multi (multi, resnet18)", "single_small (single(small), resnet18)"):
        assert f"{label} |" in md and f"{label} +pp |" in md
    assert "**" in md
    rows = list(csv.DictReader((out / "eval.csv").open()))
    assert len(rows) == 2 * 2 * 3  # models x (plain, +pp) x ranges
    assert {r["range_min_m"] + "-" + r["range_max_m"] for r in rows} == {"0.1-0.5", "0.5-2", "0.1-2"}
    assert {r["range_unit"] for r in rows} == {"m"}
    for r in rows:
        assert int(r["n_images"]) <= len(expect)
        if int(r["n_images"]):
            assert 0 <= float(r["a1"]) <= 1 and float(r["abs_rel"]) >= 0
    fig = cv2.imread(str(out / "qualitative.png"))
    assert fig is not None and fig.shape[0] > 200 and fig.shape[1] > 600
    # the per-scene rows average to the table
    scenes = list(csv.DictReader((out / "eval_scenes.csv").open()))
    for r in rows:
        mine = [s for s in scenes if (s["run"], s["pp"], s["range_min_m"], s["range_max_m"])
                == (r["run"], r["pp"], r["range_min_m"], r["range_max_m"])]
        assert len(mine) == int(r["n_images"])
        if mine:
            assert sum(float(s["abs_rel"]) for s in mine) / len(mine) == pytest.approx(float(r["abs_rel"]), rel=1e-12)
    # an earlier evaluation is replaced only on purpose, and the refusal touches nothing
    before = (out / "eval.md").read_bytes()
    capsys.readouterr()
    again = ["eval", *map(str, runs), "--data", str(session), "--split", "test", "--out", str(out), "--figure-scenes", "0"]
    assert main(again) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds an earlier evaluation" in err[0] and "--overwrite" in err[0]
    assert (out / "eval.md").read_bytes() == before
    assert main([*again, "--overwrite", "--no-progress"]) == 0
    assert (out / "eval.md").read_bytes() != before  # no +pp rows now


def test_eval_bad_input_is_one_line(tmp_path, capsys, layered):
    run = _write_run(tmp_path / "r", ModelConfig(kind="multi", encoder="resnet18"))
    assert main(["eval", str(run), "--data", str(tmp_path / "missing")]) != 0
    err = capsys.readouterr().err
    assert err.startswith("mbrig: error:") and err.count("\n") == 1 and "missing" in err
    assert main(["eval", str(run), "--data", str(layered), "--ranges", "2-1"]) != 0
    assert "0 < min < max" in capsys.readouterr().err
    assert main(["eval", str(tmp_path / "norun"), "--data", str(layered)]) != 0
    assert "norun" in capsys.readouterr().err
    # a session without ground truth
    nogt = tmp_path / "nogt"
    for s in discover_scenes(layered):
        dst = nogt / "rectified" / s.scene_id
        dst.mkdir(parents=True)
        for v in ("L", "R1", "R2"):
            (dst / f"{v}.png").write_bytes(getattr(s, v).read_bytes())
    assert main(["eval", str(run), "--data", str(nogt), "--split", "all"]) != 0
    assert "ground truth" in capsys.readouterr().err


def test_saturated_ground_truth_is_not_counted(tmp_path):
    session = write_layered_set(tmp_path / "s", 1, size=(W, H), seed=2)
    (scene,) = select_scenes([session], split="all")
    gt = cv2.imread(str(scene.depth), cv2.IMREAD_UNCHANGED)
    gt[:, : W // 2] = 65535  # the uint16 mm ceiling: beyond 65.5 m, not a measurement
    cv2.imwrite(str(scene.depth), gt)
    r = DepthRange(0.1, 80.0)
    (row,) = evaluate_models([_constant(0.05, "multi", "wide", "m")], [scene], EvalConfig(ranges=(r,), figure_scenes=0)).rows
    g = gt[:, W // 2 :].astype(np.float64) / 1000.0
    g = g[g > 0]
    want = compute_depth_errors(g, np.clip(np.full(g.size, 0.9 * W * 0.010 / (0.05 * W)), 0.1, 80.0))
    assert row.metrics["abs_rel"] == pytest.approx(want["abs_rel"], rel=1e-5)


def test_focal_length_is_taken_at_the_evaluation_resolution(layered, tmp_path):
    """rig.json at twice the stored images' resolution (K_rect and rect_size doubled) describes the
    same camera: depth must use f scaled to the ground truth's width, so the table is unchanged."""
    import json
    import shutil

    twice = tmp_path / "twice"
    shutil.copytree(layered, twice)
    rig = json.loads((twice / "rig.json").read_text())
    K = np.asarray(rig["K_rect"], dtype=float)
    K[:2] *= 2.0
    rig["K_rect"] = K.tolist()
    rig["rect_size"] = [2 * W, 2 * H]
    rig["size"] = [2 * W, 2 * H]
    (twice / "rig.json").write_text(json.dumps(rig))
    ranges = (DepthRange(0.1, 0.5), DepthRange(0.1, 2.0))
    model = [_constant(0.05, "multi", "wide", "m")]
    plain = evaluate_models(model, select_scenes([layered], split="all"), EvalConfig(ranges=ranges, figure_scenes=0))
    scaled = evaluate_models(model, select_scenes([twice], split="all"), EvalConfig(ranges=ranges, figure_scenes=0))
    for a, b in zip(plain.rows, scaled.rows):
        for k in ("abs_rel", "rmse", "a1"):
            assert b.metrics[k] == pytest.approx(a.metrics[k], rel=1e-9)
    assert any(f"f = {2 * 0.9 * W:.2f} px at width {2 * W}" in n for n in scaled.notes), scaled.notes
    # and by hand for one image: z = f(at W) * B_wide / (d * W) = 0.9 * 0.010 / 0.05 = 0.18 m
    s0 = select_scenes([twice], split="all")[0]
    gt = cv2.imread(str(s0.depth), cv2.IMREAD_UNCHANGED).astype(np.float64) / 1000.0
    m = (gt >= 0.1) & (gt <= 0.5)
    want = compute_depth_errors(gt[m], np.full(m.sum(), 0.18))
    one = evaluate_models(model, [s0], EvalConfig(ranges=ranges[:1], figure_scenes=0)).rows[0]
    assert one.metrics["abs_rel"] == pytest.approx(want["abs_rel"], rel=1e-6)


def test_focal_length_and_baselines_given_replace_the_rigs(layered):
    """EvalConfig's fx_px / baselines_mm (``mbrig eval --focal-px --baselines-mm``) are what converts the disparity:
    z = fx * B_wide / (d * W), by hand for a constant disparity 0.05 (the rig's: 0.9 W and 10 mm, z = 0.18 m)."""
    ranges = (DepthRange(0.05, 2.0),)
    model = [_constant(0.05, "multi", "wide", "m")]
    s0 = select_scenes([layered], split="all")[:1]
    gt = cv2.imread(str(s0[0].depth), cv2.IMREAD_UNCHANGED).astype(np.float64) / 1000.0
    m = (gt >= 0.05) & (gt <= 2.0)
    for cfg, z in ((EvalConfig(ranges=ranges, figure_scenes=0), 0.18),
                   (EvalConfig(ranges=ranges, figure_scenes=0, fx_px=0.45 * W), 0.09),
                   (EvalConfig(ranges=ranges, figure_scenes=0, baselines_mm=(4.0, 20.0)), 0.36),
                   (EvalConfig(ranges=ranges, figure_scenes=0, fx_px=0.45 * W, baselines_mm=(4.0, 20.0)), 0.18)):
        row = evaluate_models(model, s0, cfg).rows[0]
        assert row.metrics["abs_rel"] == pytest.approx(compute_depth_errors(gt[m], np.full(m.sum(), z))["abs_rel"], rel=1e-6)


def test_runs_of_one_name_are_labelled_by_path(tmp_path):
    from mbrig.train.eval_report import evaluate_runs

    session = write_layered_set(tmp_path / "s", 2, size=(W, H), seed=1)
    runs = [_write_run(tmp_path / d / "run", ModelConfig(kind="multi", encoder="resnet18")) for d in ("a", "b")]
    report = evaluate_runs(runs, [session], tmp_path / "eval", EvalConfig(split="all", figure_scenes=0))
    assert report.result.models == [str(r) for r in runs]
    assert {row.label for row in report.result.rows} == {str(r) for r in runs}
