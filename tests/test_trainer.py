"""The trainer: config, schedule, checkpoints, a run killed mid-epoch that resumes exactly, the NaN
guard, the run folder, `mbrig train` errors."""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from mbrig.tools.cli import main
from mbrig.train.checkpoint import (
    capture_rng_state,
    load_checkpoint,
    read_checkpoint,
    restore_rng_state,
    save_checkpoint,
)
from mbrig.train.config import ModelConfig
from mbrig.train.errors import CheckpointError, TrainError
from mbrig.train.runlog import read_csv
from mbrig.train.train_config import DataConfig, OptimConfig, TrainConfig, lr_factor
from mbrig.train.run_options import TrainOptions
from mbrig.train.run_summary import RunSummary
from mbrig.train.trainer import resume, train

#: several seconds or more in all: left out of `make test-fast`
pytestmark = pytest.mark.slow

torch.set_num_threads(1)

# A tiny multi model: ResNet-18 encoder (sides divisible by 32), 64x128, batch 1, 4 steps/epoch.
TRAIN_ARGS = ["--model", "multi", "--encoder", "resnet18", "--size", "64x128", "--batch", "1", "--epochs", "2",
              "--workers", "0", "--threads", "1", "--log-every", "1", "--no-progress"]


def _cfg(**kw) -> TrainConfig:
    base = dict(model=ModelConfig(kind="multi", encoder="resnet18"),
                data=DataConfig(height=64, width=128, workers=0),
                optim=OptimConfig(epochs=2, batch_size=1), threads=1, log_every_steps=1)
    base.update(kw)
    return TrainConfig(**base)


def _weights(path: Path) -> dict[str, torch.Tensor]:
    return torch.load(path, map_location="cpu", weights_only=True)["model"]


def test_config_round_trip_and_validation():
    cfg = _cfg(seed=3, amp=True, checkpoint_every_steps=5)
    d = json.loads(json.dumps(cfg.to_dict()))
    assert TrainConfig.from_dict(d) == cfg
    with pytest.raises(TrainError):
        TrainConfig.from_dict({**d, "extra": 1})
    with pytest.raises(TrainError):
        OptimConfig(lr=float("nan"))
    with pytest.raises(TrainError):
        DataConfig(gamma_range=(1.2, 0.8))
    with pytest.raises(TrainError):
        DataConfig(val_fraction=0.6, test_fraction=0.5)


def test_lr_is_halved_at_three_fifths_and_quartered_at_four_fifths():
    o = OptimConfig()
    factors = [lr_factor(s, 100, o) for s in range(100)]
    assert factors[:60] == [1.0] * 60 and factors[60:80] == [0.5] * 20 and factors[80:] == [0.25] * 20


def test_rng_state_round_trip():
    state = capture_rng_state()
    a = (torch.rand(3), np.random.rand(3), random.random())
    restore_rng_state(state)
    b = (torch.rand(3), np.random.rand(3), random.random())
    assert torch.equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and a[2] == b[2]


@pytest.fixture(scope="module")
def killed_and_resumed(layered_set6, tmp_path_factory):
    """A `mbrig train` process killed (SIGKILL) mid-epoch after a step checkpoint, then resumed."""
    run = tmp_path_factory.mktemp("runs") / "killed"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "mbrig", "train", "--data", str(layered_set6), "--out", str(run),
           "--checkpoint-every", "2", *TRAIN_ARGS]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            log_csv = run / "log.csv"
            if log_csv.is_file() and any(int(r["step"]) >= 3 for r in read_csv(log_csv)):
                break
            time.sleep(0.05)
        assert proc.poll() is None, f"the run ended before it could be killed: {proc.communicate()[1][-500:]!r}"
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.kill()
        proc.communicate(timeout=60)
    at_kill = read_checkpoint(run / "last.pt")
    rows_at_kill = len(read_csv(run / "log.csv"))
    rc = main(["train", "--resume", str(run), "--no-progress"])
    return run, at_kill, rows_at_kill, rc


@pytest.fixture(scope="module")
def reference(killed_and_resumed, tmp_path_factory, layered_set6):
    """The same run, uninterrupted, through the Python API, with the config the CLI saved."""
    run = killed_and_resumed[0]
    cfg = TrainConfig.from_dict(json.loads((run / "train_config.json").read_text()))
    out = tmp_path_factory.mktemp("runs") / "reference"
    summary = train(cfg, [layered_set6], out, TrainOptions(progress=False))
    return out, summary


@pytest.mark.timeout(180)
def test_run_killed_mid_epoch_resumes_exactly(killed_and_resumed, reference):
    run, at_kill, rows_at_kill, rc = killed_and_resumed
    ref_run, ref = reference
    assert rc == 0
    assert at_kill["step"] >= 2 and at_kill["step_in_epoch"] != 0, "the kill should land inside an epoch"
    assert rows_at_kill > at_kill["step"], "steps logged after the checkpoint are replayed"
    assert ref.status == "finished" and ref.steps == 8 and ref.epochs_done == 2
    a, b = _weights(ref_run / "model.pt"), _weights(run / "model.pt")
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), f"{k} differs after resume"
    rows_ref, rows_run = read_csv(ref_run / "log.csv"), read_csv(run / "log.csv")
    assert [r["step"] for r in rows_run] == [str(s) for s in range(1, 9)]
    assert [r["loss"] for r in rows_run] == [r["loss"] for r in rows_ref]
    assert [float(r["learning_rate"]) for r in rows_run] == [1e-4] * 5 + [5e-5] * 2 + [2.5e-5] * 1


def test_a_resumed_run_counts_the_time_of_every_call(killed_and_resumed, reference):
    """summary.json's seconds_total: this call's time plus that of the calls before it, up to the
    checkpoint it resumed from (the killed call's work after it is lost, so not counted); an
    uninterrupted run's is its one call's time (the CLI's line: the finished-run test below)."""
    run, at_kill, _, _ = killed_and_resumed
    _, ref = reference
    saved = json.loads((run / "summary.json").read_text())
    assert at_kill["train_seconds"] > 0
    assert saved["seconds_total"] == pytest.approx(at_kill["train_seconds"] + saved["seconds"], abs=0.05)
    assert saved["seconds_total"] > saved["seconds"] > 0
    assert ref.seconds_total == pytest.approx(ref.seconds, abs=0.05)
    assert 0 < read_checkpoint(run / "model.pt")["train_seconds"] <= saved["seconds_total"]
    old = {k: v for k, v in saved.items() if k != "seconds_total"}  # a summary.json from before it was kept
    assert RunSummary.from_dict(old).seconds_total is None
    assert RunSummary.from_dict(saved).seconds_total == saved["seconds_total"]


def test_run_folder_contents(reference):
    run, summary = reference
    split = json.loads((run / "split.json").read_text())
    assert [len(split[k]) for k in ("train", "val", "test")] == [4, 1, 1]
    for epoch in (1, 2):
        pic = cv2.imread(str(run / "samples" / f"epoch_{epoch:03d}.png"))
        assert pic is not None and pic.shape == (128, 128, 3)  # L above its disparity
    assert [r["epoch"] for r in read_csv(run / "val.csv")] == ["0", "1"]
    done = json.loads((run / "summary.json").read_text())
    assert done["status"] == "finished" and done["images_seen"] == 8
    model, cfg, meta = load_checkpoint(run)
    assert cfg == TrainConfig.from_dict(json.loads((run / "train_config.json").read_text()))
    assert meta["rig"]["baselines_mm"] == [2.0, 10.0] and meta["rig"]["focal_px_train"] == pytest.approx(0.9 * 128)
    assert meta["step"] == 8 and not model.training
    with torch.no_grad():
        assert model.infer(torch.rand(1, 3, 64, 128)).shape == (1, 1, 64, 128)
    # model.pt: the encoder and decoder 3 only; last.pt: everything a resume needs
    assert meta["weights"] == "inference"
    assert {k.split(".")[0] for k in _weights(run / "model.pt")} == {"encoder", "decoder_multi"}
    last = read_checkpoint(run / "last.pt")
    assert {k.split(".")[0] for k in last["model"]} == {"encoder", "decoder_small", "decoder_wide", "decoder_multi"}
    assert {"optimizer", "scheduler", "rng"} <= set(last) and "optimizer" not in read_checkpoint(run / "model.pt")
    for k, v in _weights(run / "model.pt").items():
        assert torch.equal(v, last["model"][k]), k


def test_resuming_a_finished_run_trains_nothing_and_keeps_its_summary(reference, tmp_path, capsys):
    """A finished run resumed (as `mbrig bench depth --resume` does with every finished job) keeps
    summary.json as the call that finished it wrote it (its time, rate and last loss) and model.pt
    untouched; the returned summary is that one, with this folder's paths."""
    run, ref = reference
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    saved = (copy / "summary.json").read_bytes()
    stamps = {n: (copy / n).stat().st_mtime_ns for n in ("model.pt", "last.pt", "log.csv")}
    summary = resume(copy, progress=False)
    assert summary.status == "finished" and summary.steps == 8 and summary.out_dir == copy
    assert summary.seconds == ref.seconds and summary.last_loss == ref.last_loss and summary.last_loss is not None
    assert summary.model_path == copy / "model.pt" and summary.images_per_s == ref.images_per_s > 0
    assert (copy / "summary.json").read_bytes() == saved
    assert {n: (copy / n).stat().st_mtime_ns for n in stamps} == stamps
    capsys.readouterr()
    assert main(["train", "--resume", str(copy), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "had already finished; nothing trained" in out and "step 8/8" in out
    assert f"({ref.seconds:.0f} s in this call, {ref.seconds_total:.0f} s over all calls)" in out
    assert (copy / "summary.json").read_bytes() == saved


def test_corrupt_or_foreign_checkpoints_are_refused(reference, tmp_path):
    run, _ = reference
    data = (run / "model.pt").read_bytes()
    (tmp_path / "cut.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="cut.pt"):
        read_checkpoint(tmp_path / "cut.pt")
    torch.save({"weights": torch.zeros(2)}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not an mbrig checkpoint"):
        read_checkpoint(tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="no model.pt"):
        load_checkpoint(tmp_path)
    save_checkpoint(tmp_path / "ok.pt", {"config": {}, "model": {"w": torch.ones(2)}, "note": Path("x")})
    assert read_checkpoint(tmp_path / "ok.pt")["note"] == "x"


def test_nan_loss_stops_with_one_line_and_keeps_the_last_good_checkpoint(layered_set6, tmp_path, capsys):
    run = tmp_path / "nan"
    # An absurd learning rate blows the weights up after the first step; the second loss is NaN.
    rc = main(["train", "--data", str(layered_set6), "--out", str(run), "--lr", "1e30", "--checkpoint-every", "1",
               *TRAIN_ARGS])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc != 0
    assert len(err) == 1 and "loss became nan" in err[0] and "last.pt" in err[0]
    ckpt = read_checkpoint(run / "last.pt")
    assert ckpt["step"] == 1 and not (run / "model.pt").exists()


def test_resume_refuses_other_data_and_runs_are_not_overwritten(reference, layered_set6, tmp_path, capsys):
    run, _ = reference
    with pytest.raises(TrainError, match="already holds a finished run"):
        train(TrainConfig.from_dict(json.loads((run / "train_config.json").read_text())), [layered_set6], run,
              TrainOptions(progress=False))
    other = tmp_path / "lay"
    shutil.copytree(layered_set6, other)
    img = cv2.imread(str(other / "rectified" / "0001" / "L.png"))
    cv2.imwrite(str(other / "rectified" / "0001" / "L.png"), img, [cv2.IMWRITE_PNG_COMPRESSION, 0])  # re-encoded
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    with pytest.raises(CheckpointError, match="fingerprint"):
        resume(copy, [other], progress=False)
    assert main(["train", "--resume", str(copy), "--epochs", "3"]) != 0
    assert "--epochs" in capsys.readouterr().err
    assert main(["train", "--data", str(layered_set6), "--out", str(tmp_path / "x"), "--size", "100x128"]) != 0
    assert "divisible" in capsys.readouterr().err
    assert main(["train", "--out", str(tmp_path / "y")]) != 0
    assert "--data" in capsys.readouterr().err


def test_baseline_ratio_comes_from_the_rig(tmp_path, layered_set6, capsys):
    from mbrig.train.config_for_data import config_for_data

    rig = tmp_path / "rig"
    rig.mkdir()
    (rig / "rig.json").write_text(json.dumps({"baselines_mm": [{"value": 2.003}, {"value": 10.001}]}))
    assert config_for_data(_cfg(), [rig]).model.baseline_ratio == pytest.approx(10.001 / 2.003)
    plan = tmp_path / "plan"
    plan.mkdir()
    (plan / "session.json").write_text(json.dumps({"positions_mm": [0, 100, 540]}))
    assert config_for_data(_cfg(), [plan]).model.baseline_ratio == pytest.approx(5.4)
    with pytest.raises(TrainError, match="no such session"):
        config_for_data(_cfg(), [tmp_path / "missing"])
    assert main(["train", "--data", str(layered_set6), "--out", str(tmp_path / "r"), "--baseline-ratio", "wide"]) != 0
    assert "--baseline-ratio" in capsys.readouterr().err


def test_heads_sized_to_the_rig_with_near_m(tmp_path, capsys):
    """--near-m sizes the heads to twice the disparity of the nearest point; --max-disp sets them."""
    from mbrig.train.config_for_data import config_for_data

    rig = tmp_path / "rig"
    rig.mkdir()
    # fx / width = 0.5; baselines 2 and 10 mm; nearest point 0.2 m -> disparities 0.005 and 0.025 of the width
    (rig / "rig.json").write_text(json.dumps({"baselines_mm": [2.0, 10.0], "K_rect": [[128, 0, 128], [0, 128, 64],
                                                                                   [0, 0, 1]], "rect_size": [256, 128]}))
    m = config_for_data(_cfg(), [rig], near_m=0.2).model
    assert m.max_disp_small == pytest.approx(0.01) and m.max_disp_wide == pytest.approx(0.05)
    assert m.baseline_ratio == pytest.approx(5.0)
    far = config_for_data(_cfg(), [rig], near_m=0.001).model  # capped: the wide one at 0.3, the ratio kept
    assert (far.max_disp_small, far.max_disp_wide) == pytest.approx((0.06, 0.3))
    assert config_for_data(_cfg(), [rig]).model.max_disp_small == _cfg().model.max_disp_small
    bare = tmp_path / "bare"
    bare.mkdir()
    with pytest.raises(TrainError, match="--near-m needs"):
        config_for_data(_cfg(), [bare], near_m=0.2)
    with pytest.raises(SystemExit) as exc:  # argparse: usage and one error line, exit 2
        main(["train", "--data", str(rig), "--out", str(tmp_path / "r"), "--max-disp", "0.02"])
    assert exc.value.code == 2 and "SMALL,WIDE" in capsys.readouterr().err
