"""The trainer in parts, each called alone on a tiny synthetic set: prepare_run, new_state,
train_epoch, validate, save_state / load_state and the one checkpoint payload builder; a
checkpoint laid out as the previous trainer wrote it still loads; the CLI's config flags."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import pytest
import torch

from mbrig.train.checkpoint import FORMAT, VERSION, load_checkpoint, read_checkpoint
from mbrig.train.config import ConfigError, ModelConfig, config_from_dict
from mbrig.train.distributed import DistInfo
from mbrig.train.errors import CheckpointError
from mbrig.train.runlog import RunLogs
from mbrig.train.train_config import DataConfig, OptimConfig, TrainConfig
from mbrig.train.train_state import checkpoint_payload, load_state, new_state, save_state
from mbrig.train.run_options import EpochControl
from mbrig.train.trainer import prepare_run, train_epoch, validate

#: several seconds or more in all: left out of `make test-fast`
pytestmark = pytest.mark.slow

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]
INFO = DistInfo(0, 1, 0, torch.device("cpu"))


def _cfg(**kw) -> TrainConfig:
    base = dict(model=ModelConfig(kind="single", pair="wide", encoder="resnet18"),
                data=DataConfig(height=64, width=128, workers=0),
                optim=OptimConfig(epochs=2, batch_size=2), threads=1, log_every_steps=1)
    base.update(kw)
    return TrainConfig(**base)


def _equal_states(a, b) -> bool:
    sa, sb = a.model.state_dict(), b.model.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def test_prepare_run_reads_the_sessions_once_and_counts_steps(layered_set6):
    run = prepare_run(_cfg(), [layered_set6], INFO)
    assert [len(run.split[k]) for k in ("train", "val", "test")] == [4, 1, 1]
    assert run.steps_per_epoch == 2 and run.total_steps == 4
    assert run.rig.baselines_mm is not None and run.rig_meta["train_size"] == [128, 64]
    assert run.data_meta["n_train"] == 4 and run.data_meta["fingerprint"]
    given = dataclasses.replace(run.rig, source="given")  # a rig read by the caller is used as is
    assert prepare_run(_cfg(), [layered_set6], INFO, rig=given).rig.source == "given"


def test_train_epoch_alone_advances_the_state_and_validate_gives_a_loss(layered_set6):
    cfg = _cfg()
    run = prepare_run(cfg, [layered_set6], INFO)
    state = new_state(cfg, run.total_steps, INFO.device)
    before = {k: v.clone() for k, v in state.model.state_dict().items()}
    logs = RunLogs(None, cfg)
    assert train_epoch(state.model, state, run, cfg, INFO, EpochControl(logs=logs)) == "finished"
    assert (state.epoch, state.step_in_epoch, state.step, state.images_seen) == (1, 0, 2, 4)
    assert state.last_loss is not None and logs.steps == 2
    assert any(not torch.equal(before[k], v) for k, v in state.model.state_dict().items())
    loss = validate(state.model, run.val_ds, cfg, INFO)
    assert loss == loss and loss > 0 and state.model.training
    # max_steps stops inside the next epoch without a run folder to write to
    assert train_epoch(state.model, state, run, cfg, INFO, EpochControl(max_steps=3)) == "stopped"
    assert (state.epoch, state.step_in_epoch, state.step) == (1, 1, 3)


def test_save_and_load_state_resume_bit_exactly(layered_set6, tmp_path):
    cfg = _cfg()
    run = prepare_run(cfg, [layered_set6], INFO)
    straight = new_state(cfg, run.total_steps, INFO.device)
    train_epoch(straight.model, straight, run, cfg, INFO, EpochControl(max_steps=1))
    save_state(tmp_path / "last.pt", cfg, straight, run.rig_meta, run.data_meta, INFO)
    train_epoch(straight.model, straight, run, cfg, INFO)

    resumed = new_state(cfg, run.total_steps, INFO.device)
    ckpt = read_checkpoint(tmp_path / "last.pt")
    load_state(resumed, ckpt)
    assert (resumed.epoch, resumed.step_in_epoch, resumed.step) == (0, 1, 1) and resumed.last_loss is None
    train_epoch(resumed.model, resumed, run, cfg, INFO)
    assert resumed.step == straight.step == 2 and _equal_states(resumed, straight)
    other = new_state(cfg, run.total_steps + 1, INFO.device)
    with pytest.raises(CheckpointError, match="steps per epoch changed"):
        load_state(other, ckpt)


def test_the_training_time_goes_on_from_the_checkpoint_or_is_unknown_without_it(layered_set6):
    """last.pt carries the run's training seconds so far; a state loaded from it counts on from
    them; one loaded from a checkpoint written before they were recorded says None (unknown), and
    so do the checkpoints it writes."""
    cfg = _cfg()
    run = prepare_run(cfg, [layered_set6], INFO)
    state = new_state(cfg, run.total_steps, INFO.device)
    state.call_start -= 100.0  # (as if the call had begun 100 s ago)
    payload = checkpoint_payload(cfg, state, run.rig_meta, run.data_meta)
    assert 100.0 <= payload["train_seconds"] < 110.0
    resumed = load_state(new_state(cfg, run.total_steps, INFO.device), payload)
    assert resumed.seconds_before == payload["train_seconds"]
    assert payload["train_seconds"] <= resumed.seconds_total() < payload["train_seconds"] + 10.0
    older = {k: v for k, v in payload.items() if k != "train_seconds"}
    unknown = load_state(new_state(cfg, run.total_steps, INFO.device), older)
    assert unknown.seconds_total() is None
    assert checkpoint_payload(cfg, unknown, run.rig_meta, run.data_meta, kind="model")["train_seconds"] is None


def test_a_cosine_run_trains_at_the_cosine_rates_and_resumes_with_them(layered_set6, tmp_path):
    """--lr-decay cosine reaches the optimiser: 4 steps at 1, (1 + 1/4)/2 + ..., and a resumed state
    keeps the decay from its checkpoint."""
    import math

    from mbrig.train.recipe import Recipe

    cfg = _cfg(recipe=Recipe(lr_decay="cosine"))
    run = prepare_run(cfg, [layered_set6], INFO)
    state = new_state(cfg, run.total_steps, INFO.device)
    rates = []
    for _ in range(run.total_steps):
        rates.append(state.optimizer.param_groups[0]["lr"])
        train_epoch(state.model, state, run, cfg, INFO, EpochControl(max_steps=state.step + 1))
    want = [1e-4 * (0.25 + 0.75 * 0.5 * (1 + math.cos(math.pi * k / 4))) for k in range(4)]
    assert rates == pytest.approx(want, rel=1e-9) and rates[1] < 1e-4  # the step schedule would still be at 1e-4
    save_state(tmp_path / "last.pt", cfg, state, run.rig_meta, run.data_meta, INFO)
    resumed = new_state(cfg, run.total_steps, INFO.device)
    load_state(resumed, read_checkpoint(tmp_path / "last.pt"))
    assert resumed.optimizer.param_groups[0]["lr"] == pytest.approx(2.5e-5)  # the final factor after the last step
    assert resumed.scheduler.lr_lambdas[0].decay == "cosine"


def test_one_payload_builder_for_both_kinds(layered_set6):
    cfg = _cfg()
    run = prepare_run(cfg, [layered_set6], INFO)
    state = new_state(cfg, run.total_steps, INFO.device)
    state.step, state.step_in_epoch, state.val_loss = 3, 1, 0.5
    last = checkpoint_payload(cfg, state, run.rig_meta, run.data_meta, kind="train")
    model = checkpoint_payload(cfg, state, run.rig_meta, run.data_meta, kind="model")
    assert {"optimizer", "scheduler", "scaler", "rng"} <= set(last) and last["step_in_epoch"] == 1
    assert model["weights"] == "inference" and model["step_in_epoch"] == 0 and model["val_loss"] == 0.5
    assert not {"optimizer", "scheduler", "rng"} & set(model)
    shared = ("config", "epoch", "step", "total_steps", "images_seen", "loss", "rig", "data")
    assert all(last[k] == model[k] for k in shared)


def _previous_main_payload(cfg_dict: dict, model: torch.nn.Module, total_steps: int) -> dict:
    """last.pt exactly as the trainer before the split wrote it (git show HEAD~1:train/trainer.py)."""
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    from mbrig.train.checkpoint import capture_rng_state

    return {"format": FORMAT, "version": VERSION, "created": "2026-01-01T00:00:00+00:00", "torch_version": "2",
            "mbrig_version": "0", "kind": "train", "config": cfg_dict, "model": model.state_dict(),
            "optimizer": opt.state_dict(),
            "scheduler": {"base_lrs": [1e-4], "last_epoch": 0, "_step_count": 1, "_get_lr_called_within_step": False,
                          "_last_lr": [1e-4], "lr_lambdas": [{"total_steps": total_steps, "milestones": [0.6, 0.8],
                                                              "factors": [0.5, 0.25]}]},
            "scaler": {}, "rng": capture_rng_state(), "epoch": 0, "step": 0, "step_in_epoch": 0,
            "total_steps": total_steps, "images_seen": 0, "loss": None,
            "rig": {"baselines_mm": [2.0, 10.0], "K_rect": None, "rect_size": None, "focal_px": None,
                    "focal_px_train": None, "train_size": [128, 64], "source": "x"},
            "data": {"fingerprint": "f", "sessions": [], "n_train": 4, "n_val": 1, "n_test": 1}}


def _restricted(new: dict, old: dict) -> dict:
    """``new`` cut down to the keys of ``old``, recursively."""
    return {k: _restricted(new[k], v) if isinstance(v, dict) else new[k] for k, v in old.items()}


def test_a_checkpoint_of_the_previous_main_still_loads(layered_set6, tmp_path):
    # the config dict as the previous TrainConfig.to_dict wrote it, spelled out by hand
    old_cfg = {"model": {"kind": "single", "pair": "wide", "encoder": "resnet18", "baseline_ratio": 5.0,
                         "max_disp_small": 0.08, "max_disp_wide": 0.3},
               "loss": {"ssim_weight": 0.85, "smooth_weight": 0.1, "num_scales": 4, "occlusion_threshold_px": 1.0,
                        "lr_weight": 1.0, "smooth_y": False},
               "data": {"height": 64, "width": 128, "color_aug_prob": 0.5, "gamma_range": [0.8, 1.2],
                        "brightness_range": [0.5, 2.0], "color_range": [0.8, 1.2], "workers": 0, "split_seed": 0,
                        "val_fraction": 0.1, "test_fraction": 0.1},
               "optim": {"epochs": 2, "batch_size": 2, "lr": 0.0001, "betas": [0.9, 0.999], "eps": 1e-08,
                         "lr_milestones": [0.6, 0.8], "lr_factors": [0.5, 0.25]},
               "seed": 0, "device": "auto", "amp": False, "channels_last": False, "checkpoint_every_steps": 0,
               "log_every_steps": 1, "threads": 1}
    cfg = _cfg()
    assert TrainConfig.from_dict(old_cfg) == cfg
    # fields added since (e.g. the training graph) are written too, at their defaults; every old key keeps its value
    assert _restricted(cfg.to_dict(), old_cfg) == old_cfg
    run = prepare_run(cfg, [layered_set6], INFO)
    state = new_state(cfg, run.total_steps, INFO.device)
    torch.save(_previous_main_payload(old_cfg, state.model, run.total_steps), tmp_path / "last.pt")
    fresh = new_state(cfg, run.total_steps, INFO.device)
    load_state(fresh, read_checkpoint(tmp_path / "last.pt"))
    assert _equal_states(fresh, state) and fresh.scheduler.lr_lambdas[0].total_steps == run.total_steps
    model, loaded_cfg, meta = load_checkpoint(tmp_path / "last.pt")
    assert loaded_cfg == cfg and meta["rig"]["baselines_mm"] == [2.0, 10.0]


def test_one_config_reader_for_every_part():
    cfg = _cfg(seed=3)
    assert config_from_dict(TrainConfig, json.loads(json.dumps(cfg.to_dict()))) == cfg
    assert config_from_dict(DataConfig, {"gamma_range": [0.9, 1.1]}).gamma_range == (0.9, 1.1)
    for bad, match in [({"optim": {"batch": 2}}, "optim config has unknown key.*'batch'"),
                       ({"seed": "3"}, "training config key 'seed' must be an integer"),
                       ({"data": {"gamma_range": 1.0}}, "must be a list of 2"),
                       ({"model": {"kind": 1}}, "model config key 'kind' must be a string")]:
        with pytest.raises(ConfigError, match=match):
            TrainConfig.from_dict(bad)


def test_a_retired_key_of_an_older_mbrig_loads_and_an_unknown_one_does_not():
    # "graph" (which implementation of the training step ran) was written by every run before 2026-12-25;
    # the committed benchmark configs in docs/bench still hold it
    cfg = _cfg(seed=3)
    old = json.loads((ROOT / "docs" / "bench" / "small-objects-cpu-10k-fast-multi" / "train_config.json").read_text())
    assert old["graph"] == "fast"
    loaded = TrainConfig.from_dict(old).to_dict()
    assert "graph" not in loaded and set(old) - set(loaded) == {"graph"}
    for key, value in old.items():  # every setting it wrote is kept (newer recipe switches take their defaults)
        if key != "graph":
            assert loaded[key] == value if not isinstance(value, dict) else value.items() <= loaded[key].items(), key
    assert TrainConfig.from_dict({**cfg.to_dict(), "graph": "plain"}) == cfg
    with pytest.raises(ConfigError, match="unknown key.*'graphs'"):
        TrainConfig.from_dict({**cfg.to_dict(), "graphs": "plain"})
    with pytest.raises(ConfigError, match="unknown key.*'graph'"):  # retired in the training config only
        OptimConfig.from_dict({"graph": "fast"})


def test_cli_flags_map_onto_fields_and_the_dataclasses_hold_the_defaults(capsys):
    from mbrig.tools import cmd_train

    parser = argparse.ArgumentParser()
    cmd_train.register(parser)
    args = parser.parse_args(["--size", "64x128", "--batch", "3", "--val-fraction", "0.85", "--test-fraction", "0.1",
                              "--max-disp", "0.02,0.1", "--amp"])
    cfg = cmd_train._replace_fields(TrainConfig(), cmd_train._given_fields(args))
    assert (cfg.data.height, cfg.data.width, cfg.optim.batch_size, cfg.amp) == (64, 128, 3, True)
    assert (cfg.model.max_disp_small, cfg.model.max_disp_wide, cfg.data.val_fraction) == (0.02, 0.1, 0.85)
    assert cfg.optim.epochs == OptimConfig().epochs and cfg.seed == TrainConfig().seed
    assert all(getattr(parser.parse_args([]), d) is None for d in args._config_fields)
    help_text = " ".join(parser.format_help().split())
    for text in ("(default 100)", "(default 8)", "(default 256x512)", "(default 0.0001)", "(default multi)",
                 "(default 10)", "(default 0.5)", "(default off)"):
        assert text in help_text, text


def test_recipe_switch_flags_set_one_field_on_top_of_the_recipe(capsys):
    from mbrig.tools import cmd_train
    from mbrig.train.recipe import Recipe

    parser = argparse.ArgumentParser()
    cmd_train.register(parser)

    def recipe_of(*argv: str) -> Recipe:
        return cmd_train._replace_fields(TrainConfig(), cmd_train._given_fields(parser.parse_args(list(argv)))).recipe

    assert recipe_of() == Recipe()
    assert recipe_of("--recipe", "fast") == Recipe.fast()
    assert recipe_of("--recipe", "fast", "--min-pairs", "off") == dataclasses.replace(Recipe.fast(), min_pairs=False)
    assert recipe_of("--full-res-loss", "on", "--lr-mult", "3") == Recipe(full_res_loss=True, lr_mult=3.0)
    assert recipe_of("--min-pairs", "off", "--recipe", "fast", "--warmup-steps", "0") == \
        dataclasses.replace(Recipe.fast(), min_pairs=False, warmup_steps=0)  # the order of the flags does not matter
    with pytest.raises(SystemExit):
        parser.parse_args(["--full-res-loss", "yes"])
    assert "--full-res-loss" in capsys.readouterr().err
    assert recipe_of("--recipe", "fast", "--mix-per-scale", "on").mix_per_scale
    assert recipe_of("--recipe", "fast", "--lr-decay", "cosine") == \
        dataclasses.replace(Recipe.fast(), lr_decay="cosine")
    with pytest.raises(SystemExit):
        parser.parse_args(["--lr-decay", "linear"])
    assert "--lr-decay" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="lr_mult"):
        recipe_of("--lr-mult", "-1")
    with pytest.raises(ConfigError, match="full_res_loss"):
        recipe_of("--mix-per-scale", "on")  # the paper recipe has no full-resolution loss to mix
