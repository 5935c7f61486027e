"""Where a training step's time goes, its FLOPs, and its time against the conv limit (for ``mbrig bench train``).

:func:`step_flops` counts a step's FLOPs (forward + backward, convolutions and matrix products, 2 per
multiply-add) with ``torch.utils.flop_counter``. :func:`time_split` runs one step in sections cut at
the encoder/decoder and decoder/loss boundaries (the boundary tensors become leaves, the backward
passes run section by section), each timed with synchronisation: encoder, decoders, loss (forward +
backward each) and the optimiser; the loss is split further into warps and SSIM (the same calls
timed alone on the same shapes) and the other terms (the rest). :func:`time_steps` times whole
steps in turns with the conv probe (A B A B), so load from other processes falls on both alike.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.utils.flop_counter import FlopCounterMode

from mbrig.tools.bench.bench_infer import conv3x3_probe
from mbrig.train.config import LossConfig, ModelConfig
from mbrig.train.losses import compute_loss, training_loss
from mbrig.train.models import build_model
from mbrig.train.recipe import Recipe, upsample_disp
from mbrig.train.ssim import ssim_dissimilarity
from mbrig.train.warp import sample_horizontal

__all__ = ["StepCase", "analyse_step", "SECTIONS", "step_flops", "time_split", "time_steps", "make_step"]

log = logging.getLogger(__name__)

SECTIONS: tuple[str, ...] = ("encoder", "decoders", "warps", "ssim", "other loss", "optimiser")


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def make_step(model: nn.Module, opt: torch.optim.Optimizer, cfg: ModelConfig, loss_cfg: LossConfig,
              batch: Mapping[str, Tensor], amp: bool = False, recipe: Recipe | None = None) -> Callable[[], float]:
    """One optimiser step on ``batch`` (with ``recipe``'s loss) as a function (returns the loss)."""

    scaler = torch.amp.GradScaler("cuda", enabled=amp)

    def step() -> float:
        loss, logs = training_loss(model, cfg, loss_cfg, batch, amp, recipe=recipe)
        opt.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        scaler.step(opt)
        scaler.update()
        return logs["loss"]
    return step


def step_flops(step: Callable[[], float]) -> float:
    """GFLOP of one call of ``step`` (forward + backward + optimiser; the optimiser adds none)."""

    with FlopCounterMode(display=False) as fc:
        step()
    return fc.get_total_flops() / 1e9


def _decoders(model: nn.Module) -> Callable[[list[Tensor]], dict[str, list[Tensor]]]:
    def decode(feats: list[Tensor]) -> dict[str, list[Tensor]]:
        if hasattr(model, "decoder_wide"):
            wide = model.decoder_wide(feats)
            return {"d_s": model.decoder_small(feats), "d_l": [d[:, 0:1] for d in wide],
                    "d_r": [d[:, 1:2] for d in wide], "d_m": model.decoder_multi(feats)}
        disps = model.decoder(feats)
        return {"d_l": [d[:, 0:1] for d in disps], "d_r": [d[:, 1:2] for d in disps]}
    return decode


def _leaves(tensors: list[Tensor]) -> list[Tensor]:
    return [t.detach().requires_grad_(True) for t in tensors]


def _warp_ssim_alone(out: Mapping[str, list[Tensor]], batch: Mapping[str, Tensor],
                     device: torch.device, recipe: Recipe | None = None) -> tuple[float, float]:
    """Seconds of the loss's warps and SSIM (forward + backward) run alone on the step's shapes
    (every scale at full resolution with the recipe's ``full_res_loss``)."""

    rec = recipe if recipe is not None else Recipe()
    n_warps = (5 if rec.min_pairs else 4) if "d_s" in out else 2
    full = out["d_l"][0].shape
    t_warp = t_ssim = 0.0
    for d in out["d_l"]:
        if rec.full_res_loss:
            d = upsample_disp(d, (full[2], full[3]))
        b, _, h, w = d.shape
        img = torch.rand(b, 3, h, w, device=device)
        disp = d.detach().float().requires_grad_(True)
        _sync(device)
        t0 = time.perf_counter()
        for _ in range(n_warps):
            sample_horizontal(img, -disp).sum().backward()
        _sync(device)
        t1 = time.perf_counter()
        est = img.clone().requires_grad_(True)
        for _ in range(n_warps):
            ssim_dissimilarity(est, img).sum().backward()
        ssim_dissimilarity(disp, disp.detach() * 1.01).sum().backward()  # the distillation / left-right pair
        _sync(device)
        t_warp, t_ssim = t_warp + t1 - t0, t_ssim + time.perf_counter() - t1
    return t_warp, t_ssim


def time_split(model: nn.Module, opt: torch.optim.Optimizer, cfg: ModelConfig, loss_cfg: LossConfig,
               batch: Mapping[str, Tensor], device: torch.device, recipe: Recipe | None = None) -> dict[str, float]:
    """Seconds per section (:data:`SECTIONS`) of one training step on ``batch``."""

    decode = _decoders(model)
    opt.zero_grad(set_to_none=True)
    marks = [time.perf_counter()]

    def mark() -> None:
        _sync(device)
        marks.append(time.perf_counter())

    feats = model.encoder(batch["L"])
    mark()
    feats_in = _leaves(feats)
    out = decode(feats_in)
    mark()
    keys = list(out)
    flat = [d for k in keys for d in out[k]]
    flat_in = _leaves(flat)
    it = iter(flat_in)
    out_in = {k: [next(it) for _ in out[k]] for k in keys}
    loss, _ = compute_loss(cfg, loss_cfg, out_in, batch, recipe)
    loss.backward()
    mark()
    torch.autograd.backward(flat, [t.grad for t in flat_in])
    mark()
    torch.autograd.backward(feats, [t.grad for t in feats_in])
    mark()
    opt.step()
    mark()
    enc = (marks[1] - marks[0]) + (marks[5] - marks[4])
    dec = (marks[2] - marks[1]) + (marks[4] - marks[3])
    loss_s = marks[3] - marks[2]
    warp_s, ssim_s = _warp_ssim_alone(out, batch, device, recipe)
    return {"encoder": enc, "decoders": dec, "warps": warp_s, "ssim": ssim_s,
            "other loss": max(loss_s - warp_s - ssim_s, 0.0), "optimiser": marks[6] - marks[5]}


def time_steps(steps: Mapping[str, Callable[[], float]], n: int, device: torch.device) -> dict[str, list[float]]:
    """Wall seconds of ``n`` calls of each step function, in turns (after one untimed call each)."""
    for fn in steps.values():
        fn()
    times: dict[str, list[float]] = {k: [] for k in steps}
    for _ in range(n):
        for name, fn in steps.items():
            _sync(device)
            t0 = time.perf_counter()
            fn()
            _sync(device)
            times[name].append(time.perf_counter() - t0)
    return times


def _probe_limit(device: torch.device) -> tuple[dict[str, Callable[[], object]], dict[str, float]]:
    with torch.inference_mode():
        fns, gflop = conv3x3_probe(device)
    return {k: (lambda f=f: _no_grad(f)) for k, f in fns.items()}, gflop


def _no_grad(fn: Callable[[], object]) -> object:
    with torch.inference_mode():
        return fn()


def _model(kind: str, encoder: str, device: torch.device, channels_last: bool
           ) -> tuple[nn.Module, torch.optim.Optimizer]:
    torch.manual_seed(0)
    model = build_model(ModelConfig(kind=kind, encoder=encoder)).to(device).train()
    if channels_last:
        model = model.to(memory_format=torch.channels_last)
    return model, torch.optim.Adam(model.parameters(), lr=1e-4)


@dataclass(frozen=True)
class StepCase:
    """One training step to analyse: the model ``kind`` and ``encoder``, the input ``hw`` (H, W)
    and ``batch_size``, mixed precision (``amp``, CUDA only), channels-last memory and the recipe."""

    kind: str
    encoder: str
    hw: tuple[int, int]
    batch_size: int
    amp: bool = False
    channels_last: bool = False
    recipe: Recipe | None = None


def analyse_step(case: StepCase, device: torch.device, steps: int) -> float:
    """Print the FLOPs, the step time (in turns with the conv probe), the fraction of the conv limit
    and the time split of the training step on a random (B,3,H,W) batch; return the median step
    time (s)."""
    kind, encoder, hw, batch_size = case.kind, case.encoder, case.hw, case.batch_size
    amp, channels_last, recipe = case.amp, case.channels_last, case.recipe
    loss_cfg = LossConfig()
    cfg = ModelConfig(kind=kind, encoder=encoder)
    g = torch.Generator().manual_seed(0)
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    batch = {k: torch.rand(batch_size, 3, *hw, generator=g).to(device).contiguous(memory_format=fmt)
             for k in ("L", "R1", "R2")}
    model, opt = _model(kind, encoder, device, channels_last)
    fn = make_step(model, opt, cfg, loss_cfg, batch, amp and device.type == "cuda", recipe)
    flops = step_flops(fn)
    probe, probe_gflop = _probe_limit(device)
    times = time_steps({"step": fn, **probe}, max(steps, 2), device)
    limit = max(probe_gflop[k] / min(times[k]) for k in probe)
    med = sorted(times["step"])[len(times["step"]) // 2]
    best = min(times["step"])
    print(f"  {kind} {hw[0]}x{hw[1]} step analysis (random batch of {batch_size}, in turns with the conv probe; "
          f"conv limit {limit:.1f} GFLOP/s measured now):")
    print(f"    step: {flops:7.1f} GFLOP (fwd+bwd), median {med:6.2f} s (best {best:.2f}) = "
          f"{batch_size / med:6.2f} images/s, {flops / best:6.1f} GFLOP/s = {100 * flops / best / limit:5.1f} % of the limit")
    with torch.autocast(device.type, enabled=amp and device.type == "cuda"):
        split = time_split(model, opt, cfg, loss_cfg, batch, device, recipe)
    total = sum(split.values())
    parts = ", ".join(f"{k} {100 * v / total:.0f} %" for k, v in split.items())
    print(f"    split of {total:.2f} s (fwd+bwd per section): {parts}")
    return med
