"""`mbrig bench train` runs the trainer and the step analysis, with the recipe's loss, and says so."""

from __future__ import annotations

import re

import pytest

from mbrig.tools.cli import main

#: several seconds or more in all: left out of `make test-fast`
pytestmark = pytest.mark.slow


def test_bench_train_fast_recipe_prints_the_step_its_split_and_the_limit(capsys):
    rc = main(["bench", "train", "--models", "single", "--encoder", "resnet18", "--sizes", "64x64", "--batch", "1",
               "--steps", "1", "--scenes", "1", "--source-size", "64x128", "--workers", "0", "--recipe", "fast"])
    out = capsys.readouterr().out
    assert rc == 0
    assert "recipe fast" in out
    step = re.search(r"step: +([\d.]+) GFLOP \(fwd\+bwd\), median +[\d.]+ s .* = +([\d.]+) % of the limit", out)
    assert step is not None and float(step.group(1)) > 0 and 0 < float(step.group(2)) < 1000, out
    split = re.search(r"    split of [\d.]+ s \(fwd\+bwd per section\): (.*)", out)
    assert split is not None, out
    shares = [int(v) for v in re.findall(r"(\d+) %", split.group(1))]
    assert len(shares) == 6 and 97 <= sum(shares) <= 103  # six sections, rounded to whole percent
    summary = [line for line in out.splitlines() if line.startswith("SUMMARY train:")]
    assert len(summary) == 1 and re.search(r"single 64x64 [\d.]+ img/s on cpu", summary[0]), summary


def test_bench_train_takes_the_recipe_switches_and_names_them(capsys):
    rc = main(["bench", "train", "--models", "multi", "--encoder", "resnet18", "--sizes", "64x64", "--batch", "1",
               "--steps", "1", "--scenes", "1", "--source-size", "64x128", "--workers", "0",
               "--no-split", "--coarse-scales", "1"])
    out = capsys.readouterr().out
    assert rc == 0 and "recipe paper --coarse-scales 1," in out
    assert main(["bench", "train", "--coarse-scales", "9"]) == 2
    err = capsys.readouterr().err
    assert "coarse_scales 9" in err and len(err.strip().splitlines()) == 1
