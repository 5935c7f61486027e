"""`mbrig bench infer`'s per-layer-group split: groups named, shares summing to 100 %, GFLOP adding
up to the graph's count, and the CLI printing it (and leaving it out with --no-split)."""

from __future__ import annotations

import argparse

import pytest
import torch

from mbrig.tools.bench.bench_infer import count_gflop, register
from mbrig.tools.bench.infer_split import ACTIVATION, HEADS, MOVES, group_of, split_forward
from mbrig.tools.cli import main

#: several seconds or more in all: left out of `make test-fast`
pytestmark = pytest.mark.slow

torch.set_num_threads(1)


def test_group_of_names_encoder_stages_decoder_levels_heads_and_elementwise_ops():
    levels = (4, 3, 2, 1, 0)
    assert group_of("encoder.blocks.0.1", "convolution", levels) == "encoder -> 1/2"  # VGG block 1
    assert group_of("encoder.stages.3.1.conv2", "_convolution_pointwise", levels) == "encoder -> 1/32"
    assert group_of("encoder.maxpool", "max_pool2d", levels) == "encoder -> 1/4"
    assert group_of("decoder.iconvs.4.0", "convolution", levels) == "decoder full"
    assert group_of("decoder.upconvs.0.conv", "_convolution_pointwise", levels) == "decoder 1/16"
    assert group_of("decoder.heads.0.taps", "add_", levels) == HEADS
    assert group_of("decoder", "sigmoid", levels) == HEADS and group_of("decoder", "mul", levels) == HEADS
    assert group_of("decoder", "elu_", levels) == ACTIVATION and group_of("encoder", "relu_", levels) == ACTIVATION
    assert group_of("decoder", "copy_", levels) == MOVES and group_of("", "clone", levels) == MOVES


@pytest.mark.timeout(180)
@pytest.mark.parametrize("encoder", ["resnet18", "vgg"])
def test_split_shares_sum_to_100_percent_and_gflop_to_the_graphs_count(encoder):
    from mbrig.train.config import ModelConfig
    from mbrig.train.fast_inference import fast_inference_net
    from mbrig.train.models import build_model

    torch.manual_seed(0)
    plain = build_model(ModelConfig(kind="multi", encoder=encoder)).inference_module().eval()
    x = torch.rand(1, 3, 128, 128) if encoder == "vgg" else torch.rand(1, 3, 64, 64)
    top = "1/128" if encoder == "vgg" else "1/32"
    for graph in (plain, fast_inference_net(plain)):
        split = split_forward(graph, x, passes=1)
        names = [g.name for g in split.groups]
        for want in ("encoder -> 1/2", f"encoder -> {top}", "decoder full", HEADS, ACTIVATION, MOVES):
            assert want in names
        total = split.op_seconds
        assert total > 0 and split.wall_s >= total
        assert sum(g.seconds / total for g in split.groups) == pytest.approx(1.0, abs=1e-9)
        assert sum(g.gflop for g in split.groups) == pytest.approx(count_gflop(graph, x), rel=1e-9)
        assert all(g.gflop == 0 for g in split.groups if g.name in (ACTIVATION, MOVES))


def test_split_is_on_by_default_and_no_split_turns_it_off():
    parser = argparse.ArgumentParser()
    register(parser)
    assert parser.parse_args([]).split is True and parser.parse_args(["--no-split"]).split is False


@pytest.mark.timeout(120)
def test_bench_infer_prints_the_split_of_both_graphs(capsys):
    rc = main(["bench", "infer", "--encoders", "resnet18", "--size", "64x64", "--train-size", "64x64",
               "--iters", "1", "--warmup", "0", "--backends", "eager,fast", "--threads", "1"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "eager graph by layer group" in out and "fast graph by layer group" in out
    assert "limit probe, each convolution's best GFLOP/s" in out
    rows = [line.split() for line in out.splitlines() if line.startswith("    decoder full")]
    assert len(rows) == 2 and all(r[-1].endswith("%") for r in rows)  # GFLOP/s as % of the limit
    assert out.rstrip().splitlines()[-1].startswith("SUMMARY infer:")


@pytest.mark.parametrize("argv, needle", [
    (["--size", "64x128"], "--size 64x128: both sides must be divisible by 128 for the vgg encoder"),
    (["--encoders", "resnet18", "--train-size", "100x128"],
     "--train-size 100x128: both sides must be divisible by 32 for the resnet18 encoder"),
])
def test_a_size_the_encoder_cannot_take_is_one_line_and_exit_2(argv, needle, capsys):
    assert main(["bench", "infer", "--iters", "1", "--no-split", *argv]) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
