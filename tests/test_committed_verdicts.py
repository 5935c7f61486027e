"""The verdict figures the docs quote come from the per-scene rows committed beside them:
`mbrig bench verdict` on each docs/bench/verdict-PRESET-cpu/scenes.csv.gz gives that folder's
verdict.md tables line for line (and the cluttered-against-small-objects difference its file),
and the README's verdict and docs/bench/verdict.md's "In short" table quote those figures and words."""

from __future__ import annotations

from pathlib import Path

import pytest

from mbrig.tools.cli import main

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "docs" / "bench"
PRESETS = ("small-objects", "cluttered", "street")
GOALS = ("full range: multi / best single", "near: multi / single(small)", "far: multi / single(wide)")


def _tables(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith("| ")]


def _verdict(capsys: pytest.CaptureFixture[str], *args: str) -> str:
    capsys.readouterr()
    assert main(["bench", "verdict", *args]) == 0
    return capsys.readouterr().out


def _cell(preset: str, comparison: str, metric: str = "abs_rel") -> tuple[str, str]:
    """(ratio [interval], word) of a comparison row of the folder's verdict.md."""
    for line in _tables((BENCH / f"verdict-{preset}-cpu" / "verdict.md").read_text(encoding="utf-8")):
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if cells[0].startswith(comparison) and cells[2] == metric:
            return cells[3], cells[5].strip("*")
    raise AssertionError(f"{preset}: no {comparison} {metric} row")


@pytest.mark.parametrize("preset", PRESETS)
def test_the_committed_per_scene_rows_give_the_committed_verdict(preset, capsys):
    folder = BENCH / f"verdict-{preset}-cpu"
    out = _verdict(capsys, str(folder / "scenes.csv.gz"))
    assert _tables(out) == _tables((folder / "verdict.md").read_text(encoding="utf-8"))


def test_the_committed_preset_difference_is_reproduced(capsys):
    out = _verdict(capsys, str(BENCH / "verdict-cluttered-cpu" / "scenes.csv.gz"),
                   "--against", str(BENCH / "verdict-small-objects-cpu" / "scenes.csv.gz"))
    saved = (BENCH / "verdict-cluttered-cpu" / "verdict-against-small-objects.md").read_text(encoding="utf-8")
    assert _tables(out) == _tables(saved)


def test_the_readme_and_the_in_short_table_quote_the_committed_verdicts():
    short = (BENCH / "verdict.md").read_text(encoding="utf-8")
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    for preset in PRESETS:
        row = next(line for line in short.splitlines() if line.startswith(f"| {preset} ("))
        for goal in GOALS:
            ratio, word = _cell(preset, goal)
            assert f"{ratio}, {word}" in row, (preset, goal)
    ratio, word = _cell("street", "full range: multi / monodepth2-style")
    assert f"{ratio}, {word}" in next(line for line in short.splitlines() if line.startswith("| street ("))
    for goal in GOALS:  # the README's table: small-objects
        ratio, word = _cell("small-objects", goal)
        assert f"| {ratio} | {word} |" in readme, goal
    assert _cell("cluttered", GOALS[0])[0] in readme
    against = (BENCH / "verdict-cluttered-cpu" / "verdict-against-small-objects.md").read_text(encoding="utf-8")
    diff = next(line for line in against.splitlines() if line.startswith("| abs_rel |")).strip("| ").split("|")[-1].strip()
    assert diff in readme and diff in short
