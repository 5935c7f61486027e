"""``mbrig bench NAME``: run one benchmark."""

from __future__ import annotations

import argparse

from mbrig.errors import UsageError
from mbrig.tools import bench
from mbrig.tools.cli import OneLineParser

DESCRIPTION = (
    "Benchmarks measure a ratio against a baseline run in the same process and print what "
    "they measured; targets are goals, never assertions. `mbrig bench NAME --help` shows a "
    "benchmark's options."
)


def _epilog() -> str:
    lines = ["benchmarks:"]
    lines += [f"  {name:<10} {bench.summary(name)}" for name in bench.available()]
    lines += ["", "example:", "  mbrig bench stage", "  mbrig bench render --help"]
    return "\n".join(lines) + "\n"


EPILOG = _epilog()


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("bench", nargs="?", metavar="NAME", help="the benchmark: " + ", ".join(bench.available()))
    parser.add_argument("bench_args", nargs=argparse.REMAINDER, metavar="...", help="the benchmark's own options")


def bench_parser(name: str) -> argparse.ArgumentParser:
    """The parser of benchmark ``name`` (imports its module)."""
    if name not in bench.available():
        raise UsageError(f"no benchmark {name!r}; choose one of {', '.join(bench.available())}")

    mod = bench.load(name)
    p = OneLineParser(
        prog=f"mbrig bench {name}",
        description=getattr(mod, "DESCRIPTION", None) or mod.HELP,
        epilog=getattr(mod, "EPILOG", None),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    mod.register(p)
    p.set_defaults(_bench_run=mod.run)
    return p


def run(args: argparse.Namespace) -> int:
    if not args.bench:
        raise UsageError(f"name a benchmark: one of {', '.join(bench.available())} (see `mbrig bench --help`)")
    bargs = bench_parser(args.bench).parse_args(args.bench_args)
    for key in ("debug", "verbose"):
        setattr(bargs, key, getattr(args, key, False))
    return int(bargs._bench_run(bargs) or 0)
