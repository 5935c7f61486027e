"""Experiment (not product code; docs/training.md, "What else was tried for the 2x"): ways to
speed up the multi ResNet-18 128x256 training step on the CPU, each computing the same thing, timed
in turns against mbrig's fast step in the same process. The fused and threads probes were rerun on the final code;
the compile probe ran before the fast step's shifted-sum SSIM (which changes the loss part only).

    python train_step_probes.py fused      # the three decoders in lockstep: the first upconv (shared
                                           #   input) as one conv, the skip part of each iconv as one conv
                                           #   for all three decoders, split from the decoder's own input
    python train_step_probes.py threads    # 1 vs 2 torch threads, and the decoders in 3 Python threads
    python train_step_probes.py compile    # torch.compile (inductor) of forward + loss, then backward
    python train_step_probes.py channels_last  # whole steps, fast and plain, NCHW and channels-last, in turns
    python train_step_probes.py ops        # one fast step under torch.profiler: convolutions against the rest,
                                           #   and the largest other ops by shape
    python train_step_probes.py coarse     # --coarse-scales 2: plain step; fast forward + plain loss (what the
                                           #   fast graph ran before it computed coarse_scales); the fast step
Options: --threads N (default 2), --rounds R (default 8). Prints median and best seconds per variant.
"""
from __future__ import annotations

import argparse
import copy
import threading
import time
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch.profiler import ProfilerActivity, profile

from mbrig.tools.bench.train_split import make_step
from mbrig.train.config import LossConfig, ModelConfig
from mbrig.train.fast_inference import interleave_phases, subpixel_upconv_weight
from mbrig.train.fast_train import _multi, _upconv, decoder_forward, fast_compute_loss, model_forward
from mbrig.train.losses import compute_loss
from mbrig.train.models import build_model
from mbrig.train.networks import DECODER_CHANNELS, DISP_LEVELS, DisparityDecoder
from mbrig.train.recipe import Recipe


def decoders_lockstep(decs: list[DisparityDecoder], feats: list[torch.Tensor]) -> list[list[torch.Tensor]]:
    """What ``[decoder_forward(d, feats) for d in decs]`` returns, with shared-input convs merged."""
    n, xs = len(decs), None
    disps: list[dict[int, torch.Tensor]] = [{} for _ in decs]
    for li, level in enumerate(decs[0].levels):
        ch = DECODER_CHANNELS[level]
        ups = [d.upconvs[li][0] for d in decs]
        if xs is None:  # the deepest upconv: every decoder reads feats[-1]
            w = torch.cat([subpixel_upconv_weight(c.weight) for c in ups])
            b = torch.cat([c.bias.repeat(4) for c in ups])
            xs = [interleave_phases(p, ch) for p in F.elu(F.conv2d(feats[-1], w, b, padding=1)).chunk(n, 1)]
        else:
            xs = [_upconv(x, c) for x, c in zip(xs, ups)]
        icv = [d.iconvs[li][0] for d in decs]
        skip_out = None
        cs = feats[level - 1].shape[1] if level >= 1 else 0
        if level >= 1:  # the skip feature is the same for all decoders: one conv, 3x the filters
            w = torch.cat([c.weight[:, ch:ch + cs] for c in icv])
            skip_out = F.conv2d(feats[level - 1], w, torch.cat([c.bias for c in icv]), padding=1).chunk(n, 1)
        new = []
        for k, (dec, x, c) in enumerate(zip(decs, xs, icv)):
            inp, wt = x, c.weight[:, :ch]
            if level + 1 in disps[k]:
                up = F.interpolate(disps[k][level + 1], scale_factor=2.0, mode="nearest")
                inp, wt = torch.cat([x, up], 1), torch.cat([wt, c.weight[:, ch + cs:]], 1)
            y = F.conv2d(inp, wt, c.bias if skip_out is None else None, padding=1)
            x = F.elu(y if skip_out is None else y + skip_out[k])
            new.append(x)
            if level in DISP_LEVELS:
                disps[k][level] = dec.max_disp * torch.sigmoid(dec.heads[str(level)](x))
        xs = new
    return [[d[lv] for lv in DISP_LEVELS] for d in disps]


def _in_turns(variants: dict[str, Callable[[], None]], rounds: int) -> None:
    for fn in variants.values():
        fn()
    times: dict[str, list[float]] = {k: [] for k in variants}
    for _ in range(rounds):
        for name, fn in variants.items():
            t = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t)
    for name, ts in times.items():
        print(f"  {name:24s} median {sorted(ts)[len(ts) // 2]:.3f} s, best {min(ts):.3f} s", flush=True)


def _decoder_setup() -> tuple[list[DisparityDecoder], list[torch.Tensor]]:
    torch.manual_seed(0)
    net = build_model(ModelConfig(kind="multi", encoder="resnet18"))
    feats = [f.detach().requires_grad_() for f in net.encoder(torch.rand(4, 3, 128, 256))]
    return [net.decoder_small, net.decoder_wide, net.decoder_multi], feats


def _backward(outs: list[list[torch.Tensor]]) -> None:
    sum((o * (i + 1)).mean() for out in outs for i, o in enumerate(out)).backward()


def probe_fused(rounds: int) -> None:
    decs, feats = _decoder_setup()
    ref = [decoder_forward(d, feats) for d in decs]
    new = decoders_lockstep(decs, feats)
    diff = max((a - b).abs().max().item() for x, y in zip(ref, new) for a, b in zip(x, y))
    print(f"three decoders, fwd+bwd, batch 4, 128x256 (outputs differ by at most {diff:.1e})")
    _in_turns({"fast step's decoders": lambda: _backward([decoder_forward(d, feats) for d in decs]),
               "lockstep decoders": lambda: _backward(decoders_lockstep(decs, feats))}, rounds)


def probe_threads(rounds: int) -> None:
    decs, feats = _decoder_setup()

    def one(d: DisparityDecoder) -> None:
        _backward([decoder_forward(d, feats)])

    def in_python_threads() -> None:
        ths = [threading.Thread(target=one, args=(d,)) for d in decs]
        for t in ths:
            t.start()
        for t in ths:
            t.join()

    for n in (1, 2):
        torch.set_num_threads(n)
        print(f"{n} torch thread(s):")
        _in_turns({"decoders one by one": lambda: [one(d) for d in decs],
                   "decoders in 3 threads": in_python_threads}, rounds)


def probe_compile(rounds: int) -> None:
    torch.manual_seed(0)
    mc, lc = ModelConfig(kind="multi", encoder="resnet18"), LossConfig()
    net = build_model(mc).train()
    batch = {k: torch.rand(4, 3, 128, 256) for k in ("L", "R1", "R2")}

    def loss_fn(left: torch.Tensor, r1: torch.Tensor, r2: torch.Tensor) -> torch.Tensor:
        return _multi(mc, lc, model_forward(net, left), {"L": left, "R1": r1, "R2": r2}, Recipe())[0]

    compiled = torch.compile(loss_fn)

    def step(fn: Callable[..., torch.Tensor]) -> Callable[[], None]:
        def run() -> None:
            net.zero_grad(set_to_none=True)
            fn(batch["L"], batch["R1"], batch["R2"]).backward()
        return run

    t = time.perf_counter()
    step(compiled)()
    print(f"torch.compile: compile and first step {time.perf_counter() - t:.1f} s; steps, batch 4:")
    _in_turns({"fast step, eager": step(loss_fn), "fast step, compiled": step(compiled)}, rounds)


def _multi_setup() -> tuple[ModelConfig, torch.nn.Module, dict[str, torch.Tensor]]:
    """The probes' multi ResNet-18 (seed 0, train mode) and a seeded random batch of 4 at 128x256."""
    torch.manual_seed(0)
    mc = ModelConfig(kind="multi", encoder="resnet18")
    base = build_model(mc).train()
    g = torch.Generator().manual_seed(0)
    return mc, base, {k: torch.rand(4, 3, 128, 256, generator=g) for k in ("L", "R1", "R2")}


def _steps(variants: tuple[tuple[str, str, bool], ...]) -> dict[str, Callable[[], float]]:
    """Whole training steps (multi ResNet-18, batch 4, 128x256, paper loss), one model copy each:
    (name, graph, channels_last) -> step function."""

    mc, base, batch = _multi_setup()
    steps = {}
    for name, graph, nhwc in variants:
        net = copy.deepcopy(base)
        b = batch
        if nhwc:
            net = net.to(memory_format=torch.channels_last)
            b = {k: v.contiguous(memory_format=torch.channels_last) for k, v in batch.items()}
        steps[name] = make_step(net, torch.optim.Adam(net.parameters(), lr=1e-4), graph, mc, LossConfig(), b)
    return steps


def probe_channels_last(rounds: int) -> None:
    steps = _steps((("plain", "plain", False), ("fast", "fast", False), ("fast, channels-last", "fast", True),
                    ("plain, channels-last", "plain", True)))
    print("whole steps, multi ResNet-18, batch 4, 128x256:")
    _in_turns({k: (lambda f=f: f() and None) for k, f in steps.items()}, rounds)


def probe_ops(rounds: int) -> None:
    step = _steps((("fast", "fast", False),))["fast"]
    for _ in range(max(rounds, 2)):
        step()
    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        step()
    events = prof.key_averages(group_by_input_shape=True)
    total = sum(e.self_cpu_time_total for e in events) / 1e3
    conv = sum(e.self_cpu_time_total for e in events if "conv" in e.key) / 1e3
    print(f"one fast step under the profiler: {total:.0f} ms of op self time; convolutions (forward and backward) "
          f"{conv:.0f} ms = {100 * conv / total:.0f} %, the rest {total - conv:.0f} ms")
    rest = sorted((e for e in events if "conv" not in e.key), key=lambda e: -e.self_cpu_time_total)
    print("the largest other ops, by shape:")
    for e in rest[:15]:
        print(f"  {e.self_cpu_time_total / 1e3:6.1f} ms {e.count:4d} calls  {e.key:28s} {str(e.input_shapes)[:70]}")
    by_name = sorted((e for e in prof.key_averages() if "conv" not in e.key), key=lambda e: -e.self_cpu_time_total)
    print("the largest other ops, by name (all shapes):")
    for e in by_name[:12]:
        print(f"  {e.self_cpu_time_total / 1e3:6.1f} ms {e.count:4d} calls  {e.key}")
    elu = sum(e.self_cpu_time_total for e in prof.key_averages() if e.key.startswith("aten::elu")) / 1e3
    print(f"ELU forward and backward (what a fused conv + ELU could save at most): {elu:.0f} ms = "
          f"{100 * elu / total:.1f} %")


def probe_coarse(rounds: int) -> None:
    mc, base, batch = _multi_setup()
    lc, rec = LossConfig(), Recipe(coarse_scales=2)

    def step(fast_forward: bool, loss_fn: Callable[..., tuple[torch.Tensor, dict[str, float]]]) -> Callable[[], None]:
        net = copy.deepcopy(base)
        opt = torch.optim.Adam(net.parameters(), lr=1e-4)

        def run() -> None:
            out = model_forward(net, batch["L"]) if fast_forward else net(batch["L"])
            loss, _ = loss_fn(mc, lc, out, batch, rec)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        return run

    print("whole steps with --coarse-scales 2, multi ResNet-18, batch 4, 128x256:")
    _in_turns({"plain": step(False, compute_loss), "fast forward, plain loss": step(True, compute_loss),
               "fast step": step(True, fast_compute_loss)}, rounds)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("probe", choices=("fused", "threads", "compile", "channels_last", "ops", "coarse"))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=8)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    {"fused": probe_fused, "threads": probe_threads, "compile": probe_compile, "channels_last": probe_channels_last,
     "ops": probe_ops, "coarse": probe_coarse}[args.probe](args.rounds)


if __name__ == "__main__":
    main()
