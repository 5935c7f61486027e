"""Where an inference graph's time goes, by layer group (for ``mbrig bench infer``).

:func:`split_forward` runs forward passes of an inference graph (the trained ``InferenceNet`` or
its fast graph) with every operator timed alone, in a pass separate from the benchmark's timing
(the timer's overhead stays out of the fps figures). CPU operators run synchronously in the calling
thread (their intra-op threads joined before they return), so timing each dispatcher call with
``time.perf_counter`` gives its time; on CUDA each is synchronised. Each operator falls into one
group by the module it runs in (forward hooks keep the module path) and by its kind:

* ``encoder -> 1/2`` ... : an encoder stage, by the resolution it outputs (VGG block k, or
  ResNet-18 conv1 / max-pool + stage 1 / stages 2-4); its convolutions (and BatchNorm, residual
  adds in the graph as trained);
* ``decoder 1/64`` ... ``decoder full``: a decoder level's upconv and iconv convolutions, by the
  resolution it outputs;
* ``disparity heads``: the heads' convolutions (the fast graph's 1x1 tap convs and shifted sums),
  sigmoid and scaling;
* ``activation (ELU/ReLU)``: the activations not fused into a convolution;
* ``concat/upsample/copies``: concatenation, nearest upsampling, pixel shuffle, the fast graph's
  writes into its concatenation buffers and the layout conversions.

GFLOP per group are counted as ``count_gflop`` counts them (``torch.utils.flop_counter``'s
formulas, the fast graph in its standard-op form, 2 per multiply-add), in one more pass.
"""

from __future__ import annotations

import contextlib
import statistics
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import flop_registry

from mbrig.train.fast_inference import plain_ops

__all__ = ["GroupTime", "Split", "HEADS", "ACTIVATION", "MOVES", "OTHER", "group_of", "split_forward",
           "format_split"]

HEADS = "disparity heads"
ACTIVATION = "activation (ELU/ReLU)"
MOVES = "concat/upsample/copies"
OTHER = "other"

_ACT_OPS = frozenset({"elu", "elu_", "relu", "relu_", "threshold", "threshold_", "clamp_min", "clamp_min_"})
_HEAD_OPS = frozenset({"sigmoid", "sigmoid_"})
_MOVE_OPS = frozenset({"cat", "copy_", "clone", "_to_copy", "contiguous", "upsample_nearest2d", "pixel_shuffle",
                       "stack", "empty", "empty_like", "empty_strided", "new_empty", "new_empty_strided",
                       "constant_pad_nd"})


@dataclass(frozen=True)
class GroupTime:
    """One layer group: its operators' time per forward (median over the passes), GFLOP, and how
    many operator calls it makes per forward (a floor of time per call shows dispatch or thread
    wake-up costs, e.g. on a machine whose cores other jobs hold)."""

    name: str
    seconds: float
    gflop: float
    ops: int = 0


@dataclass(frozen=True)
class Split:
    """A graph's time split: groups in network order; ``wall_s`` the median forward time with the
    per-op timer on (the op times plus the timer's and Python's overhead)."""

    groups: list[GroupTime]
    wall_s: float
    passes: int

    @property
    def op_seconds(self) -> float:
        return sum(g.seconds for g in self.groups)


def _res(level: int) -> str:
    return "full" if level == 0 else f"1/{2 ** level}"


def _encoder_level(parts: list[str]) -> int | None:
    """Output level of the encoder stage a module path (below ``encoder``) lies in."""
    if len(parts) >= 2 and parts[0] == "blocks" and parts[1].isdigit():  # VGG block k -> level k + 1
        return int(parts[1]) + 1
    if parts and parts[0] in ("conv1", "bn1"):  # ResNet-18 stem
        return 1
    if parts and parts[0] == "maxpool":
        return 2
    if len(parts) >= 2 and parts[0] == "stages" and parts[1].isdigit():
        return int(parts[1]) + 2
    return None


def group_of(path: str, op: str, levels: tuple[int, ...]) -> str:
    """The group of operator ``op`` (aten name, e.g. ``convolution``) run inside the module at
    ``path`` (dotted, from the inference graph's root: ``decoder.iconvs.6.0``); ``levels`` are the
    decoder's levels in the order of its upconv/iconv lists."""
    parts = path.split(".") if path else []
    if parts[:2] == ["decoder", "heads"]:
        return HEADS
    if op in _ACT_OPS:
        return ACTIVATION
    if op in _HEAD_OPS or (parts == ["decoder"] and op in ("mul", "mul_")):
        return HEADS
    if op in _MOVE_OPS:
        return MOVES
    if parts[:1] == ["encoder"]:
        level = _encoder_level(parts[1:])
        if level is not None:
            return f"encoder -> {_res(level)}"
    if parts[:1] == ["decoder"] and len(parts) >= 3 and parts[1] in ("upconvs", "iconvs") and parts[2].isdigit():
        return f"decoder {_res(levels[int(parts[2])])}"
    if len(parts) <= 1:  # views and the like in the root's or a top module's own forward
        return MOVES
    return OTHER


def _order(name: str) -> tuple[int, int]:
    def level(res: str) -> int:
        return 0 if res == "full" else int(res.split("/")[1]).bit_length() - 1
    if name.startswith("encoder -> "):
        return (0, level(name.split()[-1]))
    if name.startswith("decoder "):
        return (1, -level(name.split()[-1]))
    return (2, [HEADS, ACTIVATION, MOVES, OTHER].index(name) if name in (HEADS, ACTIVATION, MOVES, OTHER) else 9)


@contextlib.contextmanager
def _module_paths(module: nn.Module) -> Iterator[list[str]]:
    """A stack whose top is the path of the module whose forward is running (``""``: the root)."""
    stack: list[str] = [""]

    def enter(name: str) -> Callable[..., None]:
        def hook(_m: nn.Module, _args: Any) -> None:
            stack.append(name)
        return hook

    def leave(_m: nn.Module, _args: Any, _out: Any) -> None:  # returns None: the output stays as it is
        stack.pop()

    handles = []
    for name, sub in module.named_modules():
        if name:
            handles.append(sub.register_forward_pre_hook(enter(name)))
            handles.append(sub.register_forward_hook(leave))
    try:
        yield stack
    finally:
        for h in handles:
            h.remove()


class _GroupTimer(TorchDispatchMode):
    """Times each operator (``flops=False``) or counts its FLOPs (``flops=True``) into its group."""

    def __init__(self, stack: list[str], levels: tuple[int, ...], flops: bool, cuda: bool) -> None:
        super().__init__()
        self.stack, self.levels, self.flops, self.cuda = stack, levels, flops, cuda
        self.totals: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)

    def __torch_dispatch__(self, func: Any, types: Any, args: Any = (), kwargs: Any = None) -> Any:
        kwargs = kwargs or {}
        packet = func.overloadpacket
        group = group_of(self.stack[-1], packet.__name__, self.levels)
        if self.flops:

            if packet not in flop_registry:  # conv2d and the like: count the ops they decompose into
                with self:
                    r = func.decompose(*args, **kwargs)
                if r is not NotImplemented:
                    return r
            out = func(*args, **kwargs)
            self.totals[group] += (flop_registry[packet](*args, **kwargs, out_val=out) / 1e9
                                   if packet in flop_registry else 0.0)
            return out
        if self.cuda:
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        out = func(*args, **kwargs)
        if self.cuda:
            torch.cuda.synchronize()
        self.totals[group] += time.perf_counter() - t0
        self.calls[group] += 1
        return out


def split_forward(module: nn.Module, x: Tensor, passes: int = 1) -> Split:
    """Time ``module(x)`` by layer group over ``passes`` forward passes (median per group), after
    one untimed pass; then count each group's GFLOP in one more pass. ``module`` is
    an ``InferenceNet`` or a ``FastInferenceNet`` (anything with ``encoder`` and ``decoder.levels``)."""

    if passes < 1:
        raise ValueError("passes must be >= 1")
    levels = tuple(module.decoder.levels)  # type: ignore[union-attr,arg-type]
    cuda = x.device.type == "cuda"
    per_pass: list[dict[str, float]] = []
    calls: dict[str, int] = {}
    walls: list[float] = []
    with torch.inference_mode():
        module(x)  # untimed: pre-packs the fast graph's weights for this shape if not done yet
    with torch.inference_mode(), _module_paths(module) as stack:
        for _ in range(passes):
            timer = _GroupTimer(stack, levels, flops=False, cuda=cuda)
            t0 = time.perf_counter()
            with timer:
                module(x)
            walls.append(time.perf_counter() - t0)
            per_pass.append(dict(timer.totals))
            calls = dict(timer.calls)
        counter = _GroupTimer(stack, levels, flops=True, cuda=False)
        with plain_ops(), counter:
            module(x)
    names = sorted({n for p in per_pass for n in p} | set(counter.totals), key=_order)
    groups = [GroupTime(n, statistics.median(p.get(n, 0.0) for p in per_pass), counter.totals.get(n, 0.0),
                        calls.get(n, 0)) for n in names]
    return Split(groups=groups, wall_s=statistics.median(walls), passes=passes)


def format_split(graph: str, split: Split, limit: float, best_s: float | None = None) -> list[str]:
    """The split as table lines: each group's ms, share of the op time, operator calls, GFLOP,
    GFLOP/s and that as % of the conv ``limit`` (GFLOP/s); groups without FLOPs show ``-``."""
    total = split.op_seconds
    runs = "one pass" if split.passes == 1 else f"median of {split.passes} passes"
    head = (f"  {graph} graph by layer group (a separate pass, each op timed alone, {runs}): ops "
            f"{1000 * total:.1f} ms of a {1000 * split.wall_s:.1f} ms forward with the timer on")
    head += f"; timed above: {1000 * best_s:.1f} ms" if best_s is not None else ""
    lines = [head, f"    {'group':24s} {'ms':>8s} {'share':>7s} {'ops':>4s} {'GFLOP':>7s} {'GFLOP/s':>8s} "
                   f"{'% limit':>8s}"]
    for g in split.groups:
        share = g.seconds / total if total > 0 else 0.0
        if g.gflop > 0 and g.seconds > 0:
            rate = g.gflop / g.seconds
            frac = f"{100 * rate / limit:7.1f}%" if limit > 0 else f"{'-':>8s}"
            tail = f"{g.gflop:7.2f} {rate:8.1f} {frac}"
        else:
            tail = f"{'-':>7s} {'-':>8s} {'-':>8s}"
        lines.append(f"    {g.name:24s} {1000 * g.seconds:8.2f} {100 * share:6.1f}% {g.ops:4d} {tail}")
    return lines
