"""`mbrig bench depth`: the summary arithmetic on known tables, the split, bad options, and a
smoke run of the real pipeline (render, train two models with one budget, evaluate)."""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import json
import math
import shutil
from pathlib import Path

import pytest

from mbrig.errors import UsageError
from mbrig.tools.bench.depth_report import range_value as _range_value
from mbrig.tools.cli import main
from mbrig.tools.depth_experiment import full_range_comparison, write_split_file
from mbrig.train.evaluate import EvalResult, EvalRow
from mbrig.train.metrics import PRESET_RANGES

#: several seconds or more in all: left out of `make test-fast`
pytestmark = pytest.mark.slow


def _result(values: dict[str, tuple[float, float, float]], pp_offset: float = 0.0) -> EvalResult:
    """A table with abs_rel per model description for the three small-objects ranges."""
    ranges = PRESET_RANGES["small-objects"]
    rows = []
    for model, vals in values.items():
        for pp in (False, True):
            for r, v in zip(ranges, vals):
                rows.append(EvalRow(model.split(",")[0], model, pp, False, r, {"abs_rel": v + (pp_offset if pp else 0)}, 3))
    return EvalResult(rows, ranges, ["s/0000"], list(values))


def test_full_range_comparison_takes_the_best_single_model_over_the_widest_range():
    res = _result({"multi, resnet18": (0.20, 0.10, 0.15), "single(small), resnet18": (0.19, 0.30, 0.25),
                   "single(wide), resnet18": (0.40, 0.11, 0.20)}, pp_offset=-0.05)
    cmp = full_range_comparison(res)
    assert cmp["range"] == "0.1-2 m" and cmp["best_single_name"] == "single(wide), resnet18"
    assert cmp["multi"] == pytest.approx(0.15) and cmp["best_single"] == pytest.approx(0.20)
    assert cmp["ratio"] == pytest.approx(0.75) and cmp["lower_pct"] == pytest.approx(25.0)
    cmp_pp = full_range_comparison(res, pp=True)
    assert cmp_pp["ratio"] == pytest.approx(0.10 / 0.15)
    assert _range_value(res, "multi", "near") == ("0.1-0.5 m", pytest.approx(0.20))
    assert _range_value(res, "single(small)", "near") == ("0.1-0.5 m", pytest.approx(0.19))
    assert _range_value(res, "single(wide)", "far") == ("0.5-2 m", pytest.approx(0.11))


def test_full_range_comparison_without_a_single_model_or_with_nan_is_none():
    assert full_range_comparison(_result({"multi": (0.2, 0.1, 0.15)})) is None
    assert full_range_comparison(_result({"multi": (0.2, 0.1, 0.15), "single(wide)": (0.1, 0.1, math.nan)})) is None


def test_split_file_holds_out_the_last_scenes_and_keeps_one_for_training(tmp_path):
    train, test = write_split_file(tmp_path / "s.json", ["0002", "0000", "0001", "0003"], 1)
    assert train == ["0000", "0001", "0002"] and test == ["0003"]
    assert json.loads((tmp_path / "s.json").read_text()) == {"train": train, "val": [], "test": test}
    train, test = write_split_file(tmp_path / "s.json", ["0000", "0001"], 5)
    assert train == ["0000"] and test == ["0001"]


@pytest.mark.parametrize("argv, words", [
    (["--models", "multi"], "needs multi and at least one single"),
    (["--models", "multi,single_huge"], "unknown"),
    (["--size", "64x100"], "divisible by 32"),
    (["--scenes", "4", "--test-scenes", "4"], "1 <= test < scenes"),
    (["--mix-per-scale", "on"], "turn full_res_loss on"),
    (["--scenes", "6", "--test-scenes", "2", "--val-scenes", "4"], "at least one training scene"),
    (["--train-seeds", "0,0"], "distinct seeds"),
    (["--train-seeds", "a"], "comma-separated integers"),
    (["--jobs", "0"], "--jobs 0"),
])
def test_bad_options_are_one_line(tmp_path, capsys, argv, words):
    assert main(["bench", "depth", "--tiny", "--out", str(tmp_path / "b"), *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and words in err[0], err


def test_recipe_switches_reach_every_models_config_and_survive_the_saved_settings(tmp_path):
    import argparse
    import dataclasses
    import json

    from mbrig.tools.bench import bench_depth, depth_plan
    from mbrig.tools.depth_experiment import TrainBudget, _train_config

    parser = argparse.ArgumentParser()
    bench_depth.register(parser)
    args = parser.parse_args(["--tiny", "--recipe", "fast", "--min-pairs", "off", "--lr-mult", "2",
                              "--out", str(tmp_path / "b")])
    plan = depth_plan.settings_plan(args)
    assert dict(plan.budget.recipe_switches) == {"lr_mult": 2.0, "min_pairs": False}
    saved = TrainBudget(**json.loads(json.dumps(plan.settings()))["budget_settings"])
    assert saved == plan.budget
    assert "--recipe fast --lr-mult 2 --min-pairs off" in depth_plan.command_line(plan)
    assert "--scenes" not in depth_plan.command_line(plan)
    args.scenes, args.test_scenes = 6, 1
    assert " --scenes 6 --val-scenes 2 --test-scenes 1 " in depth_plan.command_line(depth_plan.settings_plan(args))
    assert "--models" not in depth_plan.command_line(plan)
    args.models = "multi,single_wide"
    assert " --models multi,single_wide --epochs 1 " in depth_plan.command_line(depth_plan.settings_plan(args))
    args.models = None
    data = tmp_path / "set"
    from mbrig.train.virtual_sets import write_virtual_set

    write_virtual_set(data, 1, preset="small-objects", size=(128, 64), seed=0, positions_mm=(0, 2, 10))
    from mbrig.train.recipe import Recipe

    assert [m.kind for m in plan.models] == ["multi", "single", "single", "supervised"]
    for spec in plan.models[:3]:
        recipe = _train_config(spec, saved, [data]).recipe
        assert recipe.min_pairs is False and recipe.lr_mult == 2.0 and recipe.full_res_loss is True, spec
    # the oracle trains with the fast recipe's rate whatever the models' recipe, unless told to follow them
    assert _train_config(plan.models[3], saved, [data]).recipe == Recipe.fast()
    same = dataclasses.replace(saved, oracle_recipe="same")
    assert _train_config(plan.models[3], same, [data]).recipe.lr_mult == 2.0
    paper = depth_plan.settings_plan(parser.parse_args(["--tiny", "--out", str(tmp_path / "b")]))
    assert _train_config(paper.models[3], paper.budget, [data]).recipe == Recipe.fast()
    assert "--oracle-recipe" not in depth_plan.command_line(paper)
    assert depth_plan.models_text(paper).endswith("supervised (oracle) (recipe fast)")
    assert "oracle" not in paper.budget.describe(6)  # the demo's budget line: it trains no oracle
    same_paper = dataclasses.replace(paper, budget=dataclasses.replace(paper.budget, oracle_recipe="same"))
    assert depth_plan.models_text(same_paper).endswith("supervised (oracle) (recipe paper)")
    args.oracle_recipe = "same"
    assert " --oracle-recipe same" in depth_plan.command_line(depth_plan.settings_plan(args))
    with pytest.raises(SystemExit):
        parser.parse_args(["--min-pairs", "maybe"])
    plain = dataclasses.replace(plan.budget, recipe_switches=())
    assert _train_config(plan.models[0], plain, [data]).recipe.min_pairs is True


def test_curve_steps_are_geometric_up_to_the_budget_with_at_least_six_points():
    from mbrig.tools.depth_curves import curve_steps

    assert curve_steps(750) == [12, 23, 47, 94, 188, 375, 562, 750]
    assert curve_steps(2500)[-3:] == [1250, 1875, 2500]
    assert curve_steps(2) == [1, 2] and curve_steps(1) == [1]
    small = curve_steps(10)
    assert len(small) >= 6 and small[-1] == 10 and small == sorted(set(small))


def test_prior_comparison_divides_each_model_by_the_best_prior():
    from mbrig.tools.depth_experiment import prior_comparison

    res = _result({"multi, resnet18": (0.2, 0.1, 0.15), "single(wide), resnet18": (0.4, 0.1, 0.30),
                   "oracle, resnet18": (0.1, 0.1, 0.06), "per-pixel median": (0.5, 0.2, 0.6),
                   "best constant": (0.5, 0.2, 0.7)})
    res.rows[:] = [dataclasses.replace(r, label="prior") if r.model in ("per-pixel median", "best constant") else r
                   for r in res.rows]
    pc = prior_comparison(res)
    assert pc["best_prior_name"] == "prior (per-pixel median)" and pc["best_prior"] == pytest.approx(0.6)
    assert pc["ratios"] == {"multi": pytest.approx(0.25), "single(wide)": pytest.approx(0.5),
                            "supervised": pytest.approx(0.1)}


@pytest.fixture(scope="module")
def tiny_bench(tmp_path_factory):
    """One tiny benchmark (6 scenes: 3 train, 1 validation, 2 test; the three models with training
    seeds 0 and 1 side by side in two worker processes, plus the references) for the tests below."""
    import torch

    torch.set_num_threads(2)
    out = tmp_path_factory.mktemp("bench") / "bench"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["bench", "depth", "--tiny", "--scenes", "6", "--val-scenes", "1", "--test-scenes", "2",
                   "--train-seeds", "0,1", "--out", str(out), "--no-progress", "--threads", "1"])
    yield out, rc, buf.getvalue()
    shutil.rmtree(out / "runs", ignore_errors=True)  # ~1 GB of checkpoints: not for pytest's kept tmp folders


JOBS = ("s0/multi", "s0/single_small", "s0/single_wide", "s1/multi", "s1/single_small", "s1/single_wide",
        "s0/supervised")



@pytest.mark.timeout(900)
def test_tiny_bench_trains_every_seed_with_one_budget_and_ends_with_the_verdict(tiny_bench):
    out, rc, text = tiny_bench
    assert rc == 0, text[-2000:]
    last = text.strip().splitlines()[-1]
    assert last.startswith("SUMMARY depth: full range 0.1-2 m abs_rel multi ") and "ratio" in last
    assert "vs best prior prior (" in last and "supervised (oracle) " in last
    # the models' distance from the best prior over both seeds' test scenes, as the verdict has it
    assert "ratio over 2 seed(s) multi " in last and "supervised (oracle) " in last and "(seed 0)" in last
    # each of the paper's three goals gets its interval and one word
    for goal in ("goal 24 % lower: ", "near multi/single(small) ", "far multi/single(wide) "):
        assert goal in last, last
    assert last.count("goal ") == 3 and "2 seed(s) x 2 test scenes" in last
    words = [w.split(")")[0] for w in last.split(": ")[1:] if w.split(")")[0] in ("met", "not met", "undecided")]
    assert len(words) == 3, last
    assert "2 training run(s) side by side, 1 thread(s) each" in text
    summary = json.loads((out / "bench_depth.json").read_text())
    assert summary["images_per_model"] == [3] * 7  # the same budget: 1 epoch of the 3 train scenes each
    assert summary["train_seeds"] == [0, 1] and summary["val_scenes"] == 1
    for name in ("eval.md", "eval.csv", "scenes.csv", "verdict.md", "metrics_table.png", "qualitative.png",
                 "bench_depth.md", "learning_curves.png", "learning_curves.csv", "learning_curves.json",
                 "learning_curves_scenes.csv", "s1/eval.md"):
        assert (out / "eval" / name).is_file(), name
    for job in JOBS:
        assert (out / "runs" / job / "model.pt").is_file(), job
    assert "+pp" in (out / "eval" / "eval.md").read_text()
    command = (out / "eval" / "bench_depth.md").read_text().split("Command: `", 1)[1].split("`", 1)[0]
    assert command.startswith("mbrig bench depth --preset small-objects --tiny") and "--threads 1" in command
    assert "--train-seeds 0,1" in command and "--val-scenes 1" in command
    assert "--no-supervised" not in command  # the oracle ran
    verdict = (out / "eval" / "verdict.md").read_text()
    assert "| 0 | " in verdict and "| 1 | " in verdict  # a row per training seed
    assert "diagnostic, median-scaled" in verdict and "beats the priors" in verdict
    multi_vs_prior = next(line for line in verdict.splitlines() if line.startswith("| multi | 0.1-2 m |"))
    assert f"ratio over 2 seed(s) multi {multi_vs_prior.split('|')[3].split()[0]}," in last


def test_the_verdict_compares_two_benchmarks_on_other_scenes(tiny_bench, capsys):
    """`bench verdict A --against B`: each table's full-range ratio and their difference; a table
    against itself differs by exactly 0 on the full sample."""
    out, _, _ = tiny_bench
    capsys.readouterr()
    assert main(["bench", "verdict", str(out), "--against", str(out / "eval" / "scenes.csv"), "--boot", "200"]) == 0
    text = capsys.readouterr().out
    rows = [line for line in text.splitlines() if line.startswith(("| abs_rel |", "| rmse_log |", "| a1 |"))]
    assert len(rows) == 3 and "here - there" in text
    cells = {row.split("|")[1].strip(): [c.strip() for c in row.strip("|").split("|")[1:]] for row in rows}
    for metric, (here, there, diff) in cells.items():
        assert here == there, metric
        if not here.startswith("nan"):  # a tiny model's δ<1.25 can be 0: no ratio
            assert diff.startswith(("0.000", "-0.000")), (metric, diff)
    assert not cells["abs_rel"][0].startswith("nan")


def test_tiny_bench_table_has_the_prior_and_supervised_rows(tiny_bench):
    out, rc, text = tiny_bench
    methods = [line.split("|")[2].strip() for line in text.splitlines() if line.startswith("| 0.1-2 m |")]
    assert "prior (per-pixel median)" in methods and "prior (best constant)" in methods
    assert any(m.startswith("supervised") for m in methods), methods
    csv_text = (out / "eval" / "eval.csv").read_text()
    assert "prior,per-pixel median" in csv_text and "supervised,\"oracle" in csv_text


def test_tiny_bench_scene_rows_average_to_the_table_for_every_seed(tiny_bench):
    out, rc, _ = tiny_bench
    rows = list(csv.DictReader(io.StringIO((out / "eval" / "scenes.csv").read_text())))
    split = json.loads((out / "split.json").read_text())
    assert {r["scene"].split("/")[-1] for r in rows} == set(split["test"])
    assert {r["seed"] for r in rows} == {"0", "1"}
    assert {r["median_scaling"] for r in rows if r["run"] == "multi"} == {"0", "1"}  # the diagnostic pass
    for seed, table in (("0", out / "eval" / "eval.csv"), ("1", out / "eval" / "s1" / "eval.csv")):
        for t in csv.DictReader(io.StringIO(table.read_text())):
            mine = [r for r in rows if r["seed"] == seed and r["run"] == t["run"] and r["model"] == t["model"]
                    and r["pp"] == t["pp"] and r["median_scaling"] == "0" and r["range_min_m"] == t["range_min_m"]
                    and r["range_max_m"] == t["range_max_m"]]
            assert len(mine) == int(t["n_images"]), (seed, t["run"])
            for m in ("abs_rel", "rmse_log", "a1"):
                assert sum(float(r[m]) for r in mine) / len(mine) == pytest.approx(float(t[m]), rel=1e-12)
            assert all(int(r["n_pixels"]) > 0 for r in mine)


def test_tiny_bench_curves_are_scored_on_the_validation_split(tiny_bench):
    from mbrig.train.evaluate import EvalConfig, evaluate_models, select_scenes
    from mbrig.train.metrics import parse_ranges
    from mbrig.train.predict import load_model

    out, rc, _ = tiny_bench
    curves = json.loads((out / "eval" / "learning_curves.json").read_text())
    assert set(curves["curves"]) == {"multi seed 0", "single(small) seed 0", "single(wide) seed 0", "multi seed 1",
                                     "single(small) seed 1", "single(wide) seed 1", "supervised (oracle) seed 0"}
    assert set(curves["references"]) == {"prior (per-pixel median)", "prior (best constant)"}
    split = json.loads((out / "split.json").read_text())
    data = next((out / "data").iterdir())
    val = select_scenes([data], "val", out / "split.json")
    for title, job in (("multi seed 1", "s1/multi"), ("single(wide) seed 0", "s0/single_wide")):
        pts = curves["curves"][title]
        assert [p["step"] for p in pts] == [1, 2] and pts[-1]["images_seen"] == 3
        assert {row[0].split("/")[-1] for row in pts[-1]["scenes"]} == set(split["val"])
        fresh = evaluate_models([load_model(out / "runs" / job)], val, EvalConfig(ranges=parse_ranges("small-objects"), figure_scenes=0))
        full = next(r for r in fresh.rows if r.depth_range.label == "0.1-2 m")
        assert pts[-1]["ranges"]["0.1-2 m"]["abs_rel"] == pytest.approx(full.metrics["abs_rel"], rel=1e-6)
    # the priors' lines are scored on the same validation scenes as the curves, not on the test split
    from mbrig.train.eval_report import fit_references

    priors = evaluate_models([], val, EvalConfig(ranges=parse_ranges("small-objects"), figure_scenes=0),
                             references=fit_references([data], out / "split.json"))
    for row in priors.rows:
        ref = curves["references"][row.method][row.depth_range.label]
        assert ref["abs_rel"] == pytest.approx(row.metrics["abs_rel"], rel=1e-9) and ref["n_images"] == len(val)


def test_resume_takes_the_saved_settings_and_never_shrinks_the_budget(tiny_bench, capsys):
    out, _, _ = tiny_bench
    assert main(["bench", "depth", "--resume", str(out), "--models", "multi,single_small"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds single_wide, supervised too" in err[0]
    assert "can only add models" in err[0]
    assert main(["bench", "depth", "--resume", str(out), "--models", "multi,single_wide,nope"]) == 2
    assert "'nope' is unknown" in capsys.readouterr().err
    assert main(["bench", "depth", "--resume", str(out), "--lr-mult", "3"]) == 2
    assert "--lr-mult cannot change" in capsys.readouterr().err
    assert main(["bench", "depth", "--resume", str(out), "--epochs", "0"]) == 2
    assert "only extend" in capsys.readouterr().err
    assert main(["bench", "depth", "--resume", str(out), "--oracle-recipe", "same"]) == 2
    assert "--oracle-recipe cannot change" in capsys.readouterr().err
    assert main(["bench", "depth", "--resume", str(out), "--train-seeds", "0"]) == 2
    assert "can only add seeds" in capsys.readouterr().err


def test_a_benchmark_saved_before_the_oracle_recipe_field_resumes_with_the_models_recipe(tiny_bench, tmp_path):
    import argparse
    import json

    from mbrig.tools.bench import bench_depth, depth_plan

    saved = json.loads((tiny_bench[0] / depth_plan.MARKER).read_text())
    assert saved["settings"]["budget_settings"].pop("oracle_recipe") == "fast"
    old = tmp_path / "old"
    old.mkdir()
    (old / depth_plan.MARKER).write_text(json.dumps(saved))
    parser = argparse.ArgumentParser()
    bench_depth.register(parser)
    plan = depth_plan.resume_plan(parser.parse_args(["--resume", str(old)]))
    assert plan.budget.oracle_recipe == "same" and plan.budget.recipe_for("supervised") == ("paper", ())


@pytest.mark.timeout(300)
def test_snapshot_train_flags_rebuild_the_benchmarks_own_train_configs(tiny_bench):
    """docs/bench/experiments/snapshot_train.py trains one model outside the benchmark: the `mbrig
    train` flags it derives from bench_depth.json give each run's saved TrainConfig back, the oracle's
    own recipe included, and its dry run stops at the benchmark's curve points."""
    import importlib.util
    from pathlib import Path

    from mbrig.tools.cli import build_parser
    from mbrig.tools.cmd_train import _build_config, _read_rig
    from mbrig.tools.depth_curves import run_epochs

    script = Path(__file__).resolve().parents[1] / "docs" / "bench" / "experiments" / "snapshot_train.py"
    spec = importlib.util.spec_from_file_location("snapshot_train", script)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out, rc, _ = tiny_bench
    assert rc == 0
    for run, model, pair in (("multi", "multi", None), ("single_wide", "single", "wide"),
                             ("supervised", "supervised", None)):
        flags, total = mod.train_flags(out, model, pair)
        args = build_parser("train").parse_args(["train", *flags, "--out", str(out / "unused")])
        cfg = _build_config(args, _read_rig(args.data))
        saved = json.loads((out / "runs" / "s0" / run / "train_config.json").read_text())
        assert cfg.to_dict() == saved, run
        assert total == run_epochs(out / "runs" / "s0" / run)[2] == 2  # 1 epoch of 3 training scenes, batch 2
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert mod.main(["--bench", str(out), "--model", "multi", "--run", str(out / "unused"),
                         "--snapshots", str(out / "unused-snap" / "mu"), "--dry-run"]) == 0
    lines = buf.getvalue().splitlines()
    assert [line.split("--max-steps ")[1].split()[0] for line in lines] == ["1", "2"]  # the curve's points
    assert "--out" in lines[0] and all("--resume" in line for line in lines[1:])
    assert " --seed 0 " in lines[0]  # the benchmark's seed
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):  # a second run on the same data: only the training seed differs
        assert mod.main(["--bench", str(out), "--model", "multi", "--run", str(out / "unused"), "--train-seed", "7",
                         "--snapshots", str(out / "unused-snap" / "mu"), "--dry-run"]) == 0
    seeded = buf.getvalue().splitlines()[0]
    assert " --seed 7 " in seeded and seeded.replace(" --seed 7 ", " --seed 0 ") == lines[0]
    assert not (out / "unused").exists()


@pytest.mark.timeout(900)  # two scorings of 7 runs: 1-2 min alone, over 300 s beside two benchmark workers
def test_resume_adds_the_oracle_to_a_benchmark_saved_without_it(tiny_bench, capfd):
    """A benchmark run with --no-supervised (its saved models without the oracle) gets the oracle's
    row by ``--resume OUT --models ...,supervised``: the settings keep it, the table has its row and
    the finished runs are not trained again (their lines, which the worker processes print, give
    the training time their summary.json recorded)."""
    out, _, _ = tiny_bench
    marker = out / "bench_depth.json"
    saved = json.loads(marker.read_text())
    saved["settings"]["models"] = [m for m in saved["settings"]["models"] if m["kind"] != "supervised"]
    marker.write_text(json.dumps(saved))
    stamps = {job: (out / "runs" / job / "model.pt").stat().st_mtime_ns for job in JOBS}
    summaries = {job: (out / "runs" / job / "summary.json").read_bytes() for job in JOBS}
    capfd.readouterr()
    assert main(["bench", "depth", "--resume", str(out), "--score-only", "--no-progress"]) == 0
    assert not any(line.startswith("| 0.1-2 m | supervised") for line in capfd.readouterr().out.splitlines())
    assert main(["bench", "depth", "--resume", str(out), "--no-progress", "--threads", "1",
                 "--models", "multi,single_small,single_wide,supervised"]) == 0
    text = capfd.readouterr().out
    assert "models: multi, single(small), single(wide), supervised (oracle)" in text
    assert any(line.startswith("| 0.1-2 m | supervised") for line in text.splitlines())
    for job in JOBS:  # the finished runs' lines give the training time summary.json recorded
        took = f"its training took {json.loads(summaries[job])['seconds_total']:.0f} s over its calls"
        assert any(line.startswith(f"[{job}]") and "finished before this call" in line and took in line
                   for line in text.splitlines()), job
    assert [m["kind"] for m in json.loads(marker.read_text())["models"]][-1] == "supervised"
    assert {job: (out / "runs" / job / "model.pt").stat().st_mtime_ns for job in JOBS} == stamps
    assert {job: (out / "runs" / job / "summary.json").read_bytes() for job in JOBS} == summaries  # time, loss kept


def test_extending_a_run_continues_at_the_final_rate(tiny_bench):
    """The last test of the fixture's folder: it trains single(wide) on to 2 epochs."""
    from mbrig.tools.depth_curves import extend_run, run_epochs

    run_dir = out = tiny_bench[0] / "runs" / "s0" / "single_wide"
    assert extend_run(run_dir, 2) and run_epochs(run_dir) == (2, 2, 4)
    from mbrig.train.trainer import resume

    summary = resume(out, progress=False)
    assert summary.status == "finished" and summary.steps == 4 and summary.images_seen == 6
    lrs = [float(r["learning_rate"]) for r in csv.DictReader((run_dir / "log.csv").open())]
    assert lrs == [pytest.approx(1e-4), pytest.approx(1e-4), pytest.approx(2.5e-5), pytest.approx(2.5e-5)]


def test_score_only_scores_the_finished_seeds_and_names_the_rest(tiny_bench, capsys):
    out, _, _ = tiny_bench
    summary = out / "runs" / "s1" / "single_wide" / "summary.json"
    hidden = summary.with_name("summary.json.hidden")
    summary.rename(hidden)  # as if s1/single_wide were still training
    try:
        assert main(["bench", "depth", "--resume", str(out), "--score-only", "--no-progress"]) == 0
    finally:
        hidden.rename(summary)
    text = capsys.readouterr().out
    assert "not finished: s1/multi, s1/single_small, s1/single_wide" in text
    last = text.strip().splitlines()[-1]
    assert last.startswith("SUMMARY depth:") and "1 seed(s) x 2 test scenes" in last
    assert not (out / "runs" / "s1" / "single_wide" / "last.pt").stat().st_size == 0  # nothing retrained or removed
    saved = json.loads((out / "bench_depth.json").read_text())
    assert saved["train_seeds"] == [0, 1] and saved["scored_seeds"] == [0]  # the settings stay the whole plan's
    assert [m["kind"] for m in saved["models"]][-1] == "supervised"
    assert main(["bench", "depth", "--score-only", "--tiny", "--out", str(out)]) == 2
    assert "give --resume OUT" in capsys.readouterr().err


def test_a_resume_adds_models_after_the_saved_ones_and_the_oracle_last():
    import argparse

    from mbrig.tools.bench import bench_depth, depth_plan
    from mbrig.tools.depth_experiment import MODELS_ALL, MONODEPTH2_WIDE, SUPERVISED

    saved = list(MODELS_ALL)
    assert depth_plan._added_models(saved, None, Path("x")) == saved
    assert depth_plan._added_models(saved, "single_wide,supervised,multi,single_small", Path("x")) == [*saved, SUPERVISED]
    assert depth_plan._added_models([*saved, SUPERVISED], "monodepth2_wide,multi,single_small,single_wide,supervised",
                                    Path("x")) == [*saved, MONODEPTH2_WIDE, SUPERVISED]
    with pytest.raises(UsageError, match="holds supervised too"):  # leaving the oracle out is not adding
        depth_plan._added_models([*saved, SUPERVISED], "multi,single_small,single_wide", Path("x"))
    parser = argparse.ArgumentParser()
    bench_depth.register(parser)
    args = parser.parse_args(["--models", "multi,single_wide,supervised", "--no-supervised"])
    with pytest.raises(UsageError, match="give one of them"):
        depth_plan.settings_plan(args)
    plan = depth_plan.settings_plan(parser.parse_args(["--models", "supervised,multi,single_wide,single_wide"]))
    assert plan.models == [MODELS_ALL[0], MODELS_ALL[2], SUPERVISED]


def test_a_finished_benchmark_is_replaced_only_with_overwrite(tiny_bench, capsys):
    out, _, _ = tiny_bench
    before = (out / "eval" / "eval.md").read_bytes()
    assert main(["bench", "depth", "--tiny", "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds a benchmark" in err[0] and f"--resume {out}" in err[0] and "--overwrite" in err[0]
    assert (out / "eval" / "eval.md").read_bytes() == before and (out / "runs" / "s0" / "multi" / "model.pt").is_file()
