"""`mbrig bench infer` runs end to end on a tiny input and ends with its SUMMARY line."""

from __future__ import annotations

import pytest
import torch

from mbrig.tools.cli import main
from mbrig.tools.bench.bench_infer import count_gflop

torch.set_num_threads(1)


def test_flop_count_of_one_conv_by_hand():
    conv = torch.nn.Conv2d(4, 8, 3, padding=1)
    # 2 * Cin * Cout * 9 * H * W
    assert count_gflop(conv, torch.rand(1, 4, 10, 20)) * 1e9 == pytest.approx(2 * 4 * 8 * 9 * 10 * 20)


@pytest.mark.timeout(120)
def test_bench_infer_smoke(capsys):
    rc = main(["bench", "infer", "--encoders", "resnet18", "--size", "64x128", "--train-size", "64x128",
               "--iters", "1", "--warmup", "0", "--backends", "eager,torchscript", "--threads", "1"])
    assert rc == 0
    out = capsys.readouterr().out
    lines = [l for l in out.splitlines() if l.startswith("SUMMARY infer:")]
    assert len(lines) == 1 and out.rstrip().splitlines()[-1] == lines[0]
    assert "resnet18 64x128 eager" in lines[0] and "torchscript" in lines[0]
    assert "dense 3x3 convolution limit" in out


@pytest.mark.timeout(120)
def test_bench_infer_of_a_checkpoint_times_its_plain_and_fast_graphs(tmp_path, capsys):
    from mbrig.train.checkpoint import save_checkpoint
    from mbrig.train.config import ModelConfig
    from mbrig.train.models import build_model
    from mbrig.train.train_config import DataConfig, TrainConfig

    mc = ModelConfig(kind="multi", encoder="resnet18")
    torch.manual_seed(0)
    model = build_model(mc).eval()
    cfg = TrainConfig(model=mc, data=DataConfig(height=64, width=96))
    save_checkpoint(tmp_path / "run" / "model.pt", {"kind": "model", "config": cfg.to_dict(), "model": model.state_dict()})
    rc = main(["bench", "infer", "--checkpoint", str(tmp_path / "run"), "--size", "64x64", "--iters", "1",
               "--warmup", "0", "--backends", "eager,fast", "--threads", "1"])
    assert rc == 0
    out = capsys.readouterr().out
    # the reference size and the run's training size, each with both graphs and both FLOP counts
    assert "resnet18 64x64:" in out and "resnet18 64x96 (training size):" in out
    summary = [line for line in out.splitlines() if line.startswith("SUMMARY infer:")][0]
    assert summary.count("eager ") == 2 and summary.count("fast ") == 2 and "network)" in summary
