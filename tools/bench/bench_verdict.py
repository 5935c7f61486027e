"""``mbrig bench verdict``: the verdict on the paper's claim from the per-scene results of one or more
``mbrig bench depth`` folders (or their ``eval/scenes.csv`` files, e.g. the copies in docs/bench).

Folders scored on the same test scenes with different training seeds combine into one verdict: a
set of seeds can be trained over several sessions (``--train-seeds 0,1`` in one, ``--train-seeds 2``
in another, on the same ``--seed`` and budget, so on the same rendered scenes and split) and judged
together. The ratios are ratios of means over seeds x test scenes, with 95 % paired bootstrap
intervals that resample both (:mod:`mbrig.train.paired_bootstrap`); each of the paper's three goals
gets the word met, not met or undecided (the interval straddles the goal). See
:mod:`mbrig.tools.bench.depth_verdict` for the comparisons.
"""

from __future__ import annotations

import argparse
import logging

from mbrig.errors import UsageError
from mbrig.fileio import atomic_write_text
from mbrig.tools.bench.depth_verdict import (
    COPRIMARY,
    compute_verdict,
    load_table,
    preset_difference,
    summary_words,
    verdict_markdown,
)

__all__ = ["HELP", "DESCRIPTION", "EPILOG", "register", "run"]

log = logging.getLogger(__name__)

HELP = "the verdict with intervals from per-scene results of bench depth runs (several seeds combine)"
DESCRIPTION = __doc__
EPILOG = """\
examples:
  mbrig bench verdict out/bench-depth
  mbrig bench verdict docs/bench/so-seeds01/scenes.csv out/so-seed2 --out verdict.md
  mbrig bench verdict out/cluttered --against docs/bench/verdict-small-objects-cpu/scenes.csv.gz
"""


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("results", nargs="+", metavar="PATH",
                        help="a bench depth folder (its eval/scenes.csv) or a per-scene CSV file")
    parser.add_argument("--boot", type=int, default=10000, help="bootstrap replicates (default 10000)")
    parser.add_argument("--out", metavar="FILE", default=None, help="also write the verdict as markdown to FILE")
    parser.add_argument("--against", nargs="+", metavar="PATH", default=None,
                        help="per-scene results of another benchmark on other scenes (another preset): also the "
                             "difference of the two full-range ratios multi / best single, with its interval")


def run(args: argparse.Namespace) -> int:
    if args.boot < 100:
        raise UsageError(f"--boot {args.boot}: give at least 100 replicates (10000 is the default)")
    table = load_table(args.results)
    verdict = compute_verdict(table, n_boot=args.boot)
    md = verdict_markdown(verdict)
    print(f"verdict from {', '.join(table.sources)}")
    print("")
    print(md)
    if args.out:
        text = "# The verdict\n\nFrom " + ", ".join(table.sources) + "\n\n" + md
        print(f"wrote {atomic_write_text(args.out, text)}")
    if args.against:
        other = load_table(args.against)
        lines = ["", f"against {', '.join(other.sources)} (other scenes, each resampled on its own): full-range "
                     "multi / best single here, there, and here minus there", "",
                 "| metric | here | there | here - there |", "|---|---:|---:|---:|"]
        for metric in COPRIMARY:
            here, there, diff = preset_difference(table, other, metric, n_boot=args.boot)
            lines.append(f"| {metric} | {here.text()} | {there.text()} | {diff.text()} |")
        print("\n".join(lines))
    print(f"SUMMARY verdict: full range multi / best single {summary_words(verdict)}")
    return 0
