"""``mbrig bench infer``: single-image inference speed of the inference graph (encoder + decoder 3).

For each encoder (VGG as the paper, ResNet-18 option) and size (256x512 and the training size)
it measures frames/s of batch-1 inference of

* ``eager``: the graph as trained (``InferenceNet``), eager torch, NCHW: the baseline;
* ``channels_last``: the same in NHWC memory (opt-in);
* ``fast``: the fast graph of :mod:`mbrig.train.fast_inference` (the same function to float
  rounding: sub-pixel upconvs, folded BatchNorm, pre-packed oneDNN convolutions, NHWC), eager;
  this is what ``mbrig predict`` and ``mbrig eval`` run;
* ``torchscript``: the fast graph traced and frozen, as ``mbrig export --torchscript`` writes it;
* ``onnx``: the fast graph in ONNX Runtime, as ``mbrig export --onnx`` writes it (when installed);
* ``inductor``: the fast graph through ``torch.compile`` with freezing (opt-in; needs a C++ compiler);

and the achieved GFLOP/s as a fraction of this machine's dense 3x3 convolution throughput
measured in the same run (the limit: the best of a few large 3x3 convolutions run alone, each
both as ``F.conv2d`` in NCHW and as a pre-packed oneDNN convolution in NHWC). FLOPs are counted
by ``torch.utils.flop_counter`` (2 per multiply-add; convolutions and matrix products only):
*executed* FLOPs are those the graph runs (the fast graph runs fewer); *network* FLOPs are those
of the graph as trained. The fraction of the limit is given for both: executed (how well the
machine is used) and network (the trained network's work per second).

With ``--split`` (the default) it then prints, for the eager and the fast graph, where their time
goes by layer group (encoder stages, decoder levels by resolution, disparity heads, activations,
concatenation and copies), each group's time share, GFLOP and GFLOP/s as a fraction of the limit,
and each limit-probe convolution's GFLOP/s; see :mod:`mbrig.tools.bench.infer_split`. The split is
a separate pass, after the timing: its per-operator timer does not touch the fps figures.

Targets (goals, not assertions), on a 2-core CPU: VGG >= 2 fps at 256x512 (the paper's Core i5
figure) and >= 85 % of the convolution limit; ResNet-18 >= 8 fps.
"""

from __future__ import annotations

import argparse
import copy
import logging
import os
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from torch.utils.flop_counter import FlopCounterMode

from mbrig.errors import UsageError
from mbrig.imagesize import ImageSize
from mbrig.tools.bench.infer_split import format_split, split_forward
from mbrig.train.config import ModelConfig, input_multiple
from mbrig.train.export import trace_torchscript, write_onnx
from mbrig.train.fast_inference import CompileError, PackedConv2d, compile_inference, fast_inference_net, plain_ops
from mbrig.train.models import build_model
from mbrig.train.predict import load_model

if TYPE_CHECKING:
    from mbrig.tools.bench.infer_split import Split

__all__ = ["HELP", "DESCRIPTION", "EPILOG", "register", "run", "conv3x3_probe", "count_gflop"]

log = logging.getLogger(__name__)

HELP = "single-image inference fps and GFLOP/s vs this machine's 3x3 conv limit (eager, TorchScript, ONNX Runtime)"
DESCRIPTION = __doc__
EPILOG = """\
example:
  mbrig bench infer                                  # VGG and ResNet-18 at 256x512, all backends
  mbrig bench infer --encoders vgg --iters 10 --train-size 256x512
  mbrig bench infer --checkpoint runs/multi --device cuda
  mbrig bench infer --encoders vgg --backends eager,fast --no-split   # timing only, no per-layer-group split
"""

TARGETS = {"vgg": {"fps": 2.0, "frac": 0.85}, "resnet18": {"fps": 8.0}}
BACKENDS = ("eager", "channels_last", "fast", "torchscript", "onnx", "inductor")
DEFAULT_BACKENDS = "eager,fast,torchscript,onnx"


def register(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--encoders", default="vgg,resnet18", help="comma list of vgg, resnet18 (default both)")
    parser.add_argument("--backends", default=DEFAULT_BACKENDS,
                        help="comma list of eager (the graph as trained), channels_last (the same, NHWC), fast "
                             "(the fast graph, eager), torchscript, onnx, inductor (these three run the fast graph) "
                             f"(default {DEFAULT_BACKENDS})")
    parser.add_argument("--size", default="256x512", metavar="HxW", help="the reference size (default 256x512)")
    parser.add_argument("--train-size", metavar="HxW", help="the model's training size (default: the checkpoint's, else 256x512)")
    parser.add_argument("--checkpoint", metavar="RUN", help="time this run's model (its encoder and training size) instead")
    parser.add_argument("--iters", type=int, default=5, help="timed runs per case (best and median; default 5)")
    parser.add_argument("--warmup", type=int, default=1, help="untimed runs first (default 1)")
    parser.add_argument("--threads", type=int, default=0, help="CPU threads (default: torch's, i.e. the machine's cores)")
    parser.add_argument("--device", default="auto", help="auto (CUDA when present), cpu or cuda")
    parser.add_argument("--split", action=argparse.BooleanOptionalAction, default=True,
                        help="after the timing, print where the eager and fast graphs' time goes by layer group "
                             "(encoder stages, decoder levels, heads, activations, copies) and each group's %% of "
                             "the conv limit, in a separate pass (default on)")


def _parse_hw(text: str, flag: str) -> ImageSize:
    try:
        return ImageSize.parse(text)
    except ValueError:
        raise UsageError(f"{flag} {text!r}: give HxW, e.g. 256x512") from None


def _check_divisible(encoder: str, hw: tuple[int, int], flag: str) -> None:
    """A UsageError (one line) when ``hw`` cannot go through ``encoder``."""

    m = input_multiple(encoder)
    if not ImageSize(*hw).divisible_by(m):
        raise UsageError(f"{flag} {hw[0]}x{hw[1]}: both sides must be divisible by {m} for the {encoder} encoder, "
                         "e.g. 256x512")


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _time_round_robin(fns: dict[str, Callable[[], object]], iters: int, warmup: int,
                      device: torch.device) -> dict[str, tuple[float, float]]:
    """(best, median) seconds of each function, timed in turns so that load from other processes
    on a shared machine falls on all of them alike."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    _sync(device)
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(iters):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            _sync(device)
            times[name].append(time.perf_counter() - t0)
    return {k: (min(v), statistics.median(v)) for k, v in times.items()}


def conv3x3_probe(device: torch.device) -> tuple[dict[str, Callable[[], object]], dict[str, float]]:
    """Dense 3x3 convolutions shaped like the network's layers: functions to time and their GFLOP.
    Each runs as ``F.conv2d`` on NCHW tensors and, on CPU, also as a pre-packed oneDNN
    convolution on NHWC tensors (the fast graph's kernel). The limit is the best GFLOP/s any of
    them reaches (timed beside the model, in turns)."""

    shapes = [(64, 64, 128, 256), (128, 128, 64, 128), (256, 256, 32, 64), (512, 512, 16, 32)]
    fns: dict[str, Callable[[], object]] = {}
    gflop: dict[str, float] = {}
    for cin, cout, h, w in shapes:
        conv = torch.nn.Conv2d(cin, cout, 3, padding=1).to(device).eval()
        x = torch.rand(1, cin, h, w, device=device)
        name = f"conv3x3 {cin}->{cout} at {h}x{w}"
        fns[name] = (lambda c=conv, t=x: c(t))
        gflop[name] = 2.0 * cin * cout * 9 * h * w / 1e9
        if device.type == "cpu":
            packed = PackedConv2d(conv)
            x_cl = x.contiguous(memory_format=torch.channels_last)
            fns[name + " (packed, NHWC)"] = (lambda c=packed, t=x_cl: c(t))
            gflop[name + " (packed, NHWC)"] = gflop[name]
    return fns, gflop


def count_gflop(module: torch.nn.Module, x: torch.Tensor) -> float:
    """GFLOP of one forward pass (2 per multiply-add), by torch's FLOP counter (the fast graph is
    counted with its standard ops, which do the same arithmetic as its oneDNN calls)."""

    with torch.inference_mode(), plain_ops(), FlopCounterMode(display=False) as fc:
        module(x)
    return fc.get_total_flops() / 1e9


def _backends(plain: torch.nn.Module, fast: torch.nn.Module, x: torch.Tensor, wanted: list[str], tmp: Path,
              threads: int, device: torch.device) -> dict[str, Callable[[], object]]:
    out: dict[str, Callable[[], object]] = {}
    if "eager" in wanted:
        out["eager"] = lambda: plain(x)
    if "channels_last" in wanted:

        m_cl = copy.deepcopy(plain).to(memory_format=torch.channels_last)
        x_cl = x.contiguous(memory_format=torch.channels_last)
        out["channels_last"] = lambda: m_cl(x_cl)
    if "fast" in wanted:
        out["fast"] = lambda: fast(x)
    if "torchscript" in wanted:

        ts = trace_torchscript(fast, x)
        out["torchscript"] = lambda: ts(x)
    if "onnx" in wanted:
        try:
            import onnxruntime as ort
        except ImportError:
            print("  onnx: skipped (pip install 'mbrig[onnx]')")
        else:

            path = tmp / f"m{x.shape[2]}x{x.shape[3]}.onnx"
            write_onnx(fast.cpu(), x.cpu(), path)
            fast.to(device)
            opts = ort.SessionOptions()
            opts.intra_op_num_threads = threads
            opts.add_session_config_entry("session.intra_op.allow_spinning", "0")  # fair turns with torch
            providers = ["CUDAExecutionProvider", "CPUExecutionProvider"] if device.type == "cuda" else ["CPUExecutionProvider"]
            sess = ort.InferenceSession(str(path), sess_options=opts, providers=providers)
            feed = {"image": x.cpu().numpy()}
            out["onnx"] = lambda: sess.run(["disp"], feed)
    if "inductor" in wanted:

        t0 = time.perf_counter()
        try:
            compiled = compile_inference(fast, x)
        except CompileError as exc:
            print(f"  inductor: skipped ({exc})")
        else:
            print(f"  inductor: compiled in {time.perf_counter() - t0:.0f} s")
            out["inductor"] = lambda: compiled(x)
    return out


def run(args: argparse.Namespace) -> int:
    threads_before = torch.get_num_threads()
    try:
        return _run(args)
    finally:
        torch.set_num_threads(threads_before)  # in-process callers keep their setting


Row = tuple[str, float, float]  # backend, best s, median s
SplitRow = tuple[str, "Split", float | None]  # graph, its split, its best timed forward (s) when timed


def _splits(plain: torch.nn.Module, fast: torch.nn.Module, x: torch.Tensor, wanted: list[str],
            rows: list[Row], passes: int) -> list[SplitRow]:
    """The per-layer-group split of the eager graph and of the fast graph (those of them among the
    backends; the fast one when neither is), in passes of their own after the timing."""

    best = {name: b for name, b, _ in rows}
    graphs = [g for g in ("eager", "fast") if g in wanted] or ["fast"]
    return [(g, split_forward(plain if g == "eager" else fast, x, passes), best.get(g)) for g in graphs]


def _report(label: str, enc: str, hw: tuple[int, int], net_gflop: float, fast_gflop: float, rows: list[Row],
            limit: float, splits: list[SplitRow]) -> str:
    print(f"{label}: network {net_gflop:.2f} GFLOP per image as trained; the fast graph executes "
          f"{fast_gflop:.2f} (a multiply-add counts 2)")
    tgt = TARGETS.get(enc, {})
    if hw == (256, 512) and tgt:
        goal = f">= {tgt['fps']:g} fps" + (f", >= {100 * tgt['frac']:.0f} % of the conv limit" if "frac" in tgt else "")
        print(f"  target ({enc} at 256x512, 2-core CPU): {goal}")
    print(f"  {'backend':13s} {'graph':6s} {'best ms':>8s} {'(median)':>9s} {'fps':>7s} {'exec GFLOP/s':>13s} "
          f"{'% limit':>8s} {'network %':>10s}")
    parts = []
    for name, best, med in rows:
        graph = "plain" if name in ("eager", "channels_last") else "fast"
        executed = net_gflop if graph == "plain" else fast_gflop
        frac, net_frac = executed / best / limit, net_gflop / best / limit
        print(f"  {name:13s} {graph:6s} {best * 1000:8.1f} {f'({med * 1000:.1f})':>9s} {1 / best:7.2f} "
              f"{executed / best:13.1f} {100 * frac:7.1f}% {100 * net_frac:9.1f}%")
        parts.append(f"{name} {1 / best:.2f} fps ({100 * frac:.0f}% exec, {100 * net_frac:.0f}% network)")
    if splits:

        for graph, split, best_s in splits:
            print("\n".join(format_split(graph, split, limit, best_s)))
    return f"{enc} {hw[0]}x{hw[1]} " + ", ".join(parts)


def _run(args: argparse.Namespace) -> int:
    if args.threads:
        torch.set_num_threads(args.threads)
    threads = torch.get_num_threads()
    if args.iters < 1 or args.warmup < 0:
        raise UsageError("--iters must be >= 1 and --warmup >= 0")
    dev_name = ("cuda" if torch.cuda.is_available() else "cpu") if args.device == "auto" else args.device
    if dev_name.startswith("cuda") and not torch.cuda.is_available():
        raise UsageError("--device cuda: no CUDA device here")
    device = torch.device(dev_name)
    wanted = [b.strip() for b in args.backends.split(",") if b.strip()]
    bad = set(wanted) - set(BACKENDS)
    if bad:
        raise UsageError(f"--backends: unknown {sorted(bad)}; use {', '.join(BACKENDS)}")
    ref_size = _parse_hw(args.size, "--size")

    cases: list[tuple[str, torch.nn.Module, tuple[int, int]]] = []
    if args.checkpoint:

        loaded = load_model(args.checkpoint, device=device, graph="plain")
        train_size = _parse_hw(args.train_size, "--train-size") if args.train_size else (loaded.input_size or ref_size)
        cases.append((loaded.encoder, loaded.module, train_size))
    else:
        train_size = _parse_hw(args.train_size, "--train-size") if args.train_size else (256, 512)
        for enc in [e.strip() for e in args.encoders.split(",") if e.strip()]:
            torch.manual_seed(0)
            model = build_model(ModelConfig(kind="multi", encoder=enc))
            cases.append((enc, model.inference_module().to(device).eval(), train_size))

    for enc, _, tsize in cases:
        _check_divisible(enc, ref_size, "--size")
        _check_divisible(enc, tsize, "--train-size")
    load0 = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    cores = os.cpu_count() or 1
    probe_fns, probe_gflop = conv3x3_probe(device)
    print(f"device: {device}, {threads} CPU threads; load average {load0:.1f} on {cores} cores"
          + (" (a busy machine: figures are lower than on an idle one)" if load0 > 0.5 * cores else ""))
    print(f"timing: best of {args.iters} runs per case (median in brackets); backends and dense 3x3 "
          "convolutions timed in turns")
    results: list[tuple[str, str, tuple[int, int], float, float, list[Row], list[SplitRow]]] = []
    limit, limit_name = 0.0, ""
    probe_best: dict[str, float] = {}
    with tempfile.TemporaryDirectory(prefix="mbrig-bench-infer-") as tmpdir, torch.inference_mode():
        for enc, plain, tsize in cases:
            fast = fast_inference_net(plain)
            sizes = [ref_size] + ([tsize] if tsize != ref_size else [])
            for hw in sizes:
                x = torch.rand(1, 3, hw[0], hw[1], device=device)
                net_gflop, fast_gflop = count_gflop(plain, x), count_gflop(fast, x)
                label = f"{enc} {hw[0]}x{hw[1]}" + (" (training size)" if hw == tsize else "")
                with torch.inference_mode(False):
                    fns = _backends(plain, fast, x, wanted, Path(tmpdir), threads, device)
                timed = _time_round_robin({**fns, **probe_fns}, args.iters, args.warmup, device)
                for name in probe_fns:
                    g = probe_gflop[name] / timed[name][0]
                    probe_best[name] = max(probe_best.get(name, 0.0), g)
                    if g > limit:
                        limit, limit_name = g, name
                rows = [(name, *timed[name]) for name in fns]
                splits = _splits(plain, fast, x, wanted, rows, min(args.iters, 3)) if args.split else []
                results.append((label, enc, hw, net_gflop, fast_gflop, rows, splits))
    print(f"dense 3x3 convolution limit: {limit:.1f} GFLOP/s (best: {limit_name})")
    if args.split:
        print("  limit probe, each convolution's best GFLOP/s: "
              + "; ".join(f"{name} {g:.1f} ({100 * g / limit:.0f} %)" for name, g in probe_best.items()))
    summary = [_report(*r[:6], limit, r[6]) for r in results]
    print("% limit: executed GFLOP/s over the limit; network %: the trained graph's GFLOP per image times fps "
          "over the limit (above 100 %: less work than the network as written, e.g. sub-pixel upconvs)")
    print(f"SUMMARY infer: {'; '.join(summary)}; conv limit {limit:.1f} GFLOP/s, {device}, {threads} threads")
    return 0
