"""`mbrig predict` on a folder, a camera (a video file through OpenCV) and with a rig.json;
`mbrig export` round trips (TorchScript always, ONNX Runtime when installed)."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from mbrig.tools.cli import main
from mbrig.train.checkpoint import save_checkpoint
from mbrig.train.config import ModelConfig
from mbrig.train.models import build_model, count_parameters
from mbrig.train.predict import load_model
from mbrig.train.train_config import DataConfig, TrainConfig

#: several seconds or more in all: left out of `make test-fast`
pytestmark = pytest.mark.slow

torch.set_num_threads(1)

H, W = 128, 256
F_PX = 200.0


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """A multi (resnet18) run with random weights, saved as the trainer saves model.pt."""
    run = tmp_path_factory.mktemp("runs") / "multi"
    mc = ModelConfig(kind="multi", encoder="resnet18")
    torch.manual_seed(0)
    model = build_model(mc)
    cfg = TrainConfig(model=mc, data=DataConfig(height=H, width=W))
    save_checkpoint(run / "model.pt", {"kind": "model", "config": cfg.to_dict(), "model": model.state_dict(),
                                       "rig": {"baselines_mm": [2.0, 10.0], "K_rect": [[F_PX, 0, W / 2], [0, F_PX, H / 2], [0, 0, 1]],
                                               "rect_size": [W, H]}})
    return run


@pytest.fixture(scope="module")
def images(tmp_path_factory) -> Path:
    from skimage import data

    folder = tmp_path_factory.mktemp("imgs")
    src = data.astronaut()
    for i, (w, h) in enumerate([(W, H), (300, 150), (W, H)]):
        cv2.imwrite(str(folder / f"img{i}.png"), cv2.resize(src[i * 20 : i * 20 + 300, :, ::-1], (w, h)))
    (folder / "notes.txt").write_text("not an image")
    return folder


def test_loaded_model_runs_only_encoder_and_decoder3(run_dir, tmp_path):
    from mbrig.train.checkpoint import load_checkpoint

    loaded = load_model(run_dir, graph="plain")
    full, _, _ = load_checkpoint(run_dir)
    n_inf = count_parameters(loaded.module)
    assert n_inf == count_parameters(full.encoder) + count_parameters(full.decoder_multi) < count_parameters(full)
    assert not any("decoder_small" in k or "decoder_wide" in k for k in loaded.module.state_dict())
    assert loaded.input_size == (H, W) and loaded.kind == "multi"
    assert loaded.geometry is not None and loaded.geometry.fx_px == F_PX and loaded.geometry.wide_mm == 10.0
    # the same disparity as the whole trained model's decoder 3
    x = torch.rand(1, 3, H, W, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        torch.testing.assert_close(loaded.module(x), full.infer(x))
        # the default (fast) graph computes the same, to float rounding
        fast = load_model(run_dir)
        assert fast.graph == "fast" and loaded.graph == "plain"
        torch.testing.assert_close(fast.module(x), full.infer(x), rtol=1e-5, atol=1e-6)
    # the single model: its one decoder's left channel
    mc = ModelConfig(kind="single", pair="small", encoder="resnet18")
    torch.manual_seed(4)
    single = build_model(mc).eval()
    save_checkpoint(tmp_path / "s" / "model.pt", {"kind": "model", "model": single.state_dict(),
                                                  "config": TrainConfig(model=mc, data=DataConfig(height=H, width=W)).to_dict()})
    ls = load_model(tmp_path / "s")
    assert ls.description == "single(small), resnet18" and ls.geometry is None
    with torch.no_grad():
        torch.testing.assert_close(ls.module(x), single.infer(x))


def test_predict_folder_writes_disparity_and_metric_depth(run_dir, images, tmp_path, capsys):
    out = tmp_path / "pred"
    assert main(["predict", str(run_dir), str(images), "--out", str(out)]) == 0
    assert "3 image(s)" in capsys.readouterr().out
    loaded = load_model(run_dir)
    for i in range(3):
        src = cv2.imread(str(images / f"img{i}.png"))
        disp = np.load(out / f"img{i}_disp.npy")
        depth = np.load(out / f"img{i}_depth.npy")
        png = cv2.imread(str(out / f"img{i}_depth.png"), cv2.IMREAD_UNCHANGED)
        color = cv2.imread(str(out / f"img{i}_color.png"))
        assert disp.shape == depth.shape == png.shape == src.shape[:2] == color.shape[:2]
        assert png.dtype == np.uint16 and color.dtype == np.uint8
        assert disp.min() > 0 and disp.max() <= 0.3  # decoder 3: 0.3 * sigmoid
        # depth = f * B_wide / (disp * W) with f scaled to this image's width
        f = F_PX * src.shape[1] / W
        np.testing.assert_allclose(depth, f * 0.010 / (disp.astype(np.float64) * src.shape[1]), rtol=1e-5)
        ok = png > 0
        np.testing.assert_array_equal(png[ok], np.round(depth[ok] * 1000).astype(np.uint16))
        # the network ran on the image resized to the training size as the data loader resizes
        rgb = cv2.resize(src[:, :, ::-1], (W, H), interpolation=cv2.INTER_AREA)
        x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1)[None].float() / 255
        with torch.no_grad():
            ref = loaded.module(x)[0, 0].numpy()
        # and its disparity (a fraction of width) was resampled back to the image
        if src.shape[:2] != (H, W):
            ref = cv2.resize(ref, (src.shape[1], src.shape[0]), interpolation=cv2.INTER_LINEAR)
        np.testing.assert_allclose(disp, ref, atol=1e-6)


def test_predict_pp_differs_and_stays_in_range(run_dir, images, tmp_path):
    out = tmp_path / "pp"
    assert main(["predict", str(run_dir), str(images / "img0.png"), "--out", str(out / "a")]) == 0
    assert main(["predict", str(run_dir), str(images / "img0.png"), "--out", str(out / "b"), "--pp"]) == 0
    a, b = np.load(out / "a" / "img0_disp.npy"), np.load(out / "b" / "img0_disp.npy")
    assert not np.allclose(a, b) and 0 < b.min() and b.max() <= 0.3


def test_predict_from_a_camera_stream(run_dir, images, tmp_path, capsys):
    # --camera takes a video file too: the real OpenCV capture path, without a camera
    video = tmp_path / "cam.avi"
    vw = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (W, H))
    assert vw.isOpened()
    frame = cv2.imread(str(images / "img0.png"))
    for _ in range(8):
        vw.write(frame)
    vw.release()
    out = tmp_path / "cam"
    assert main(["predict", str(run_dir), "--camera", str(video), "--frames", "2", "--out", str(out)]) == 0
    assert sorted(p.name for p in out.glob("*_disp.npy")) == ["frame0000_disp.npy", "frame0001_disp.npy"]
    # the earlier prediction's files are not replaced without --overwrite
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert main(["predict", str(run_dir), "--camera", str(video), "--frames", "8", "--out", str(out)]) == 2
    assert "--overwrite" in capsys.readouterr().err and {p.name: p.read_bytes() for p in out.iterdir()} == before
    # a video file is read from its first frame; asking past its end names the file and the count
    assert main(["predict", str(run_dir), "--camera", str(video), "--frames", "8", "--out", str(out), "--overwrite"]) == 0
    assert len(list(out.glob("*_disp.npy"))) == 8
    capsys.readouterr()
    rc = main(["predict", str(run_dir), "--camera", str(video), "--frames", "9", "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert rc != 0 and not list((tmp_path / "x").glob("*.npy"))
    assert f"video {video}" in err and "--frames 8" in err and "cable" not in err and "Traceback" not in err


def test_predict_rectifies_with_rig_json(run_dir, images, tmp_path, capsys):
    from mbrig.calibrate.rectify import compute_rectification
    from mbrig.formats.rigfile import Rig, save_rig

    K = np.array([[F_PX, 0, 127.5], [0, F_PX, 63.5], [0, 0, 1.0]])
    dist = np.array([-0.05, 0.01, 0, 0, 0])
    centres = [[0, 0, 0], [2.0, 0, 0], [10.0, 0, 0]]
    rect = compute_rectification(Rig.from_camera(K, dist, (W, H)), centres, alpha=0.0)
    rig = Rig(size=(W, H), K=K.tolist(), dist=dist.tolist(), stage_axis=[1, 0, 0], stage_scale=1.0,
              positions_mm=[0, 2, 10], camera_centres_mm=centres, baselines_mm=[2.0, 10.0],
              view_rotations=[np.eye(3).tolist()] * 3, R_rect=rect.R_rect, K_rect=rect.K_rect,
              rect_size=rect.rect_size, mirrored=rect.mirrored)
    rig_path = save_rig(rig, tmp_path / "rig.json")
    out = tmp_path / "rect"
    assert main(["predict", str(run_dir), str(images / "img0.png"), "--calib", str(rig_path), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"f = {rect.K_rect_array[0, 0]:.1f} px" in printed
    depth = np.load(out / "img0_depth.npy")
    disp = np.load(out / "img0_disp.npy")
    assert depth.shape == (rect.rect_size[1], rect.rect_size[0])
    np.testing.assert_allclose(depth, rect.K_rect_array[0, 0] * 0.010 / (disp.astype(np.float64) * rect.rect_size[0]), rtol=1e-5)
    # an image of another resolution than calibrated: one clear line
    assert main(["predict", str(run_dir), str(images / "img1.png"), "--calib", str(rig_path), "--out", str(out)]) != 0
    err = capsys.readouterr().err
    assert "300x150" in err and err.count("\n") == 1


def test_predict_bad_input(run_dir, images, tmp_path, capsys):
    assert main(["predict", str(run_dir), str(tmp_path / "none.png")]) != 0
    assert "none.png" in capsys.readouterr().err
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"\x89PNG not really")
    assert main(["predict", str(run_dir), str(bad), "--out", str(tmp_path / "o")]) != 0
    assert "bad.png" in capsys.readouterr().err
    assert main(["predict", str(run_dir)]) != 0
    assert "IMAGE" in capsys.readouterr().err
    assert main(["predict", str(run_dir), str(images / "img0.png"), "--size", "100x100", "--out", str(tmp_path / "o")]) != 0
    assert "divisible by 32" in capsys.readouterr().err


def test_export_torchscript_round_trip(run_dir, tmp_path, capsys):
    ts = tmp_path / "m.ts"
    assert main(["export", str(run_dir), "--torchscript", str(ts)]) == 0
    assert "max |difference|" in capsys.readouterr().out
    meta = json.loads(Path(str(ts) + ".json").read_text())
    assert meta["input"]["shape"] == [1, 3, H, W] and meta["geometry"]["baseline_mm_for_output"] == 10.0
    # the graph gets the ordinary permissions of every other written file (not mkstemp's 0600)
    assert ts.stat().st_mode & 0o777 == Path(str(ts) + ".json").stat().st_mode & 0o777
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # torch.jit is deprecated in favour of torch.export
        graph = torch.jit.load(str(ts))
    loaded = load_model(run_dir, graph="plain")  # the exported fast graph computes the trained one
    x = torch.rand(3, 3, H, W, generator=torch.Generator().manual_seed(7))
    with torch.no_grad():
        torch.testing.assert_close(graph(x), loaded.module(x), atol=1e-5, rtol=0)


def test_export_onnx_matches_torch(run_dir, tmp_path):
    pytest.importorskip("onnx")
    ort = pytest.importorskip("onnxruntime")
    path = tmp_path / "m.onnx"
    assert main(["export", str(run_dir), "--onnx", str(path)]) == 0
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    loaded = load_model(run_dir, graph="plain")  # the exported fast graph computes the trained one
    # another input and another (dynamic) size than exported
    x = torch.rand(2, 3, 2 * H, W, generator=torch.Generator().manual_seed(3))
    (got,) = sess.run(["disp"], {"image": x.numpy()})
    with torch.no_grad():
        want = loaded.module(x).numpy()
    assert got.shape == want.shape == (2, 1, 2 * H, W)
    assert np.abs(got - want).max() <= 1e-4


def test_export_needs_a_target(run_dir, capsys):
    assert main(["export", str(run_dir)]) != 0
    assert "--onnx" in capsys.readouterr().err


def test_rectifier_for_a_plain_rig_dict_and_its_errors(images):
    from mbrig.train.errors import DatasetError
    from mbrig.train.predict import RawImageRectifier, read_image

    K = [[F_PX, 0, 127.5], [0, F_PX, 63.5], [0, 0, 1]]
    img = read_image(images / "img0.png")
    # no distortion, no rotation, the same K: rectification is the identity
    same = RawImageRectifier({"K": K, "dist": [0, 0, 0, 0, 0], "K_rect": K, "rect_size": [W, H], "size": [W, H],
                      "baselines_mm": [2.0, 10.0]})
    out = same(img)
    assert np.abs(out[2:-2, 2:-2].astype(int) - img[2:-2, 2:-2].astype(int)).max() <= 1
    assert same.geometry is not None and same.geometry.fx_px == F_PX and same.geometry.wide_mm == 10.0
    # mirrored: the written views are flipped left-right
    flipped = RawImageRectifier({"K": K, "K_rect": K, "rect_size": [W, H], "mirrored": True})(img)
    assert np.abs(flipped[2:-2, 2:-2].astype(int) - img[:, ::-1][2:-2, 2:-2].astype(int)).max() <= 1
    with pytest.raises(DatasetError, match="K_rect"):
        RawImageRectifier({"K": K})
    with pytest.raises(DatasetError, match="calibrated for 512x256"):
        RawImageRectifier({"K": K, "K_rect": K, "rect_size": [W, H], "size": [512, 256]})(img)


def test_loaded_model_keeps_the_trained_output_ranges(tmp_path):
    """A run trained with narrower heads (docs/training.md, small disparities) predicts with the
    same ranges: loading must not fall back to the default 0.3 / 0.08."""
    x = torch.rand(1, 3, H, W, generator=torch.Generator().manual_seed(1))
    for mc in (ModelConfig(kind="multi", encoder="resnet18", max_disp_small=0.02, max_disp_wide=0.1),
               ModelConfig(kind="single", pair="small", encoder="resnet18", max_disp_small=0.02)):
        torch.manual_seed(2)
        full = build_model(mc).eval()
        folder = tmp_path / mc.kind
        save_checkpoint(folder / "model.pt", {"kind": "model", "model": full.state_dict(),
                                              "config": TrainConfig(model=mc, data=DataConfig(height=H, width=W)).to_dict()})
        loaded = load_model(folder)
        with torch.no_grad():
            got = loaded.module(x)
            torch.testing.assert_close(got, full.infer(x))
        limit = mc.max_disp_wide if mc.kind == "multi" else mc.max_disp_small
        assert float(got.max()) < limit and float(got.max()) > 0.2 * limit, (mc.kind, float(got.max()))
