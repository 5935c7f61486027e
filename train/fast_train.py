"""The fast training step: the same loss and gradients as the plain path, in fewer, larger ops.

``TrainConfig.graph = "fast"`` (the default) makes :func:`mbrig.train.trainer.train_step` call
:func:`model_forward` and :func:`fast_compute_loss` instead of ``model(L)`` and
:func:`mbrig.train.losses.compute_loss`; ``"plain"`` keeps those (the baseline). Both use the
model's own parameters, so checkpoints, the optimiser and resuming are the same.

What is different (each exact up to float rounding; tests/test_train_fast_step.py checks loss and
gradients within 1e-4 relative):

* decoders: each upconv (nearest x2 upsampling, then a 3x3 conv) runs as a 2x2 conv to 4 phases
  at low resolution (:func:`mbrig.train.fast_inference.subpixel_upconv_weight`, rebuilt from the
  trained 3x3 kernel at every step so its gradient flows back to it): 16 instead of 36
  multiply-adds per input channel and output pixel, forward and backward;
* pyramids: L, R1 and R2 are area-resized in one call;
* warps: at each scale the four warps of the multi loss (R1 by d_s, R2 by d_l, L by d_r, R2 by
  d_m) are one gather over the stacked views;
* appearance: the four image pairs and the distillation pair are one SSIM
  (:func:`mbrig.train.ssim.ssim_dissimilarity_fused`: one box filter over x, y, x², y², xy)
  on a (13 B, 1, h, w) stack (SSIM is per channel);
* smoothness: the four disparities of a scale are one op against their views' edge weights,
  computed once per view;
* the recipe's ``full_res_loss`` (:mod:`mbrig.train.recipe`): every scale's disparity, upsampled,
  is compared at full resolution, one stack per scale; ``min_pairs`` adds the R1-by-d_m/r warp
  to that stack;
* the recipe's ``coarse_scales``: the views' and disparities' coarsest level area-resized in one
  call each, and each extra level's terms computed as a scale's are;
* SSIM's 3x3 means are shifted sums with a hand-written backward on maps of 4096 pixels or more
  (:func:`mbrig.train.ssim.ssim_dissimilarity_fused`), 5x faster than ``avg_pool2d`` there.

A loss config this module does not know (a field other than the ones it reads set away from its
default, e.g. a recipe option added later) falls back to the plain loss (:func:`supports`), and so
does a recipe with ``presmooth_px``.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Mapping, Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mbrig.train.config import LossConfig, ModelConfig
from mbrig.train.fast_inference import interleave_phases, subpixel_upconv_weight
from mbrig.train.losses import coarse_pyramid, compute_loss, mean_of_losses
from mbrig.train.networks import DisparityDecoder
from mbrig.train.recipe import Recipe, upsample_disp
from mbrig.train.ssim import ssim_dissimilarity_fused
from mbrig.train.warp import occlusion_mask, sample_horizontal

__all__ = ["GRAPHS", "supports", "decoder_forward", "model_forward", "fast_compute_loss", "training_loss"]

log = logging.getLogger(__name__)

GRAPHS: tuple[str, ...] = ("fast", "plain")
_KNOWN_LOSS_FIELDS = frozenset(
    {"ssim_weight", "smooth_weight", "num_scales", "occlusion_threshold_px", "lr_weight", "smooth_y"})


# Recipe fields the fast loss computes (full_res_loss, min_pairs, coarse_scales) or that do not touch the loss.
_KNOWN_RECIPE_FIELDS = frozenset({"full_res_loss", "mix_per_scale", "min_pairs", "coarse_scales", "init_depth_m",
                                  "warmup_steps", "lr_mult", "lr_decay"})


def _only_known_changed(cfg: Any, known: frozenset[str]) -> bool:
    """True when every field of the dataclass ``cfg`` outside ``known`` has its default value."""
    default = type(cfg)()
    return all(f.name in known or getattr(cfg, f.name) == getattr(default, f.name) for f in dataclasses.fields(cfg))


def supports(loss_cfg: LossConfig, recipe: Recipe | None = None) -> bool:
    """True when every loss-config and recipe (None: the paper's) field this module does not
    compute has its default value (e.g. the recipe's ``presmooth_px`` takes the plain loss)."""
    return _only_known_changed(loss_cfg, _KNOWN_LOSS_FIELDS) and (
        recipe is None or _only_known_changed(recipe, _KNOWN_RECIPE_FIELDS))


def _upconv(x: Tensor, conv: nn.Conv2d) -> Tensor:
    """ELU(conv3x3(nearest_x2(x))) as a sub-pixel 2x2 conv: (B,C_in,h,w) -> (B,C_out,2h,2w)."""
    w = subpixel_upconv_weight(conv.weight)
    b = conv.bias.repeat(4) if conv.bias is not None else None
    return interleave_phases(F.elu(F.conv2d(x, w, b, padding=1)), conv.out_channels)


def decoder_forward(dec: DisparityDecoder, feats: list[Tensor]) -> list[Tensor]:
    """``dec(feats)`` with sub-pixel upconvs: the list of 4 (B,C,H/2^i,W/2^i) disparities."""
    return dec(feats, upsample=lambda x, upconv: _upconv(x, upconv[0]))


def model_forward(model: nn.Module, left: Tensor) -> dict[str, list[Tensor]]:
    """What ``model(left)`` returns (a MultiBaselineNet or SingleBaselineNet, possibly inside
    DistributedDataParallel, where the plain call is kept so that DDP sees its forward)."""
    if isinstance(model, nn.parallel.DistributedDataParallel):
        return model(left)
    feats = model.encoder(left)
    if hasattr(model, "decoder_wide"):
        wide = decoder_forward(model.decoder_wide, feats)
        return {"d_s": decoder_forward(model.decoder_small, feats), "d_l": [d[:, 0:1] for d in wide],
                "d_r": [d[:, 1:2] for d in wide], "d_m": decoder_forward(model.decoder_multi, feats)}
    disps = decoder_forward(model.decoder, feats)
    return {"d_l": [d[:, 0:1] for d in disps], "d_r": [d[:, 1:2] for d in disps]}


def _pyramids(batch: Mapping[str, Tensor], keys: Sequence[str], n: int) -> list[list[Tensor]]:
    """Area pyramids of the views ``keys`` (each (B,3,H,W)), resized together: [view][scale]."""
    for k in keys:
        if k not in batch:
            raise ValueError(f"batch has no view {k!r} (keys: {', '.join(batch)})")
    stacked = torch.cat([batch[k].float() for k in keys], dim=0)
    if stacked.dim() != 4 or stacked.shape[1] != 3:
        raise ValueError(f"batch views must be (B,3,H,W) in [0,1], got {tuple(batch[keys[0]].shape)}")
    h, w = stacked.shape[2], stacked.shape[3]
    levels = [stacked] + [F.interpolate(stacked, size=(h // 2**i, w // 2**i), mode="area") for i in range(1, n)]
    return [list(t) for t in zip(*(lv.chunk(len(keys), dim=0) for lv in levels))]


def _disps(out: Mapping[str, Sequence[Tensor]], key: str, n: int, like: list[Tensor]) -> list[Tensor]:
    if key not in out or len(out[key]) < n:
        raise ValueError(f"model output needs {n} scales of {key!r} (keys: {', '.join(out)})")
    res = [out[key][i].float() for i in range(n)]
    for i, d in enumerate(res):
        b, _, h, w = like[i].shape
        if tuple(d.shape) != (b, 1, h, w):
            raise ValueError(f"model output {key!r} scale {i} must be ({b},1,{h},{w}), got {tuple(d.shape)}")
    return res


def _edge_weight(img: Tensor) -> Tensor:
    """exp(-mean_c |dx I|): (B,3,h,w) -> (B,1,h,w-1), constant to the loss (images have no grad)."""
    return torch.exp(-(img[:, :, :, :-1] - img[:, :, :, 1:]).abs().mean(1, keepdim=True))


def _smooth(disps: Tensor, weights: Tensor, imgs: Tensor | None, batch: int) -> Tensor:
    """Sum over the K stacked terms of mean(|dx d| w) (+ the y term when ``imgs`` is given).

    disps: (K B, 1, h, w); weights: (K B, 1, h, w-1); imgs: (K B, 3, h, w) for smooth_y.
    """
    k = disps.shape[0] // batch
    dx = disps[:, :, :, :-1] - disps[:, :, :, 1:]
    total = (dx * weights).abs().reshape(k, -1).mean(1).sum()
    if imgs is not None:
        dy = disps[:, :, :-1, :] - disps[:, :, 1:, :]
        wy = torch.exp(-(imgs[:, :, :-1, :] - imgs[:, :, 1:, :]).abs().mean(1, keepdim=True))
        total = total + (dy * wy).abs().reshape(k, -1).mean(1).sum()
    return total


def _appearance(targets: Tensor, estimates: Tensor, alpha: float) -> Tensor:
    """Per-pixel alpha (1 - SSIM) / 2 + (1 - alpha) |t - e| of (N,C,h,w) stacks, per channel."""
    l1 = (targets - estimates).abs()
    if alpha == 0.0:
        return l1
    return alpha * ssim_dissimilarity_fused(estimates, targets) + (1.0 - alpha) * l1


def _photometric(li: Tensor, r1: Tensor, r2: Tensor, d: list[Tensor], loss_cfg: LossConfig,
                 model_cfg: ModelConfig, width_px: int, min_pairs: bool) -> tuple[Tensor, Tensor]:
    """The multi loss's photometric terms at one scale: views li, r1, r2 (B, 3, h, w) (the
    full-resolution ones with ``full_res_loss``), d = [d_s, d_l, d_r, d_m], each (B, 1, h, w).
    Returns (terms (5,) = ap_s, ap_wl, ap_wr, ap_m, distill; the occluded fraction)."""
    nb = li.shape[0]
    d_s, d_l, d_r, d_m = d
    mask = occlusion_mask(d_l, d_r, width_px, loss_cfg.occlusion_threshold_px)
    sources, offsets, targets = [r1, r2, li, r2], [-d_s, -d_l, d_r, -d_m], [li, li, r2, li]
    if min_pairs:  # per pixel, the pair that sees it: R2 by d_m or R1 by d_m / r
        sources, offsets, targets = sources + [r1], offsets + [-d_m / model_cfg.baseline_ratio], targets + [li]
    k = len(sources)
    est = sample_horizontal(torch.cat(sources), torch.cat(offsets))
    h, w = li.shape[2], li.shape[3]
    ap = _appearance(torch.cat([torch.cat(targets).reshape(-1, 1, h, w), model_cfg.baseline_ratio * d_s.detach()]),
                     torch.cat([est.reshape(-1, 1, h, w), d_m]), loss_cfg.ssim_weight)
    ap_img = ap[:3 * k * nb].reshape(k, nb, 3, h, w)
    plain3 = ap_img[:3].reshape(3, -1).mean(1)
    if min_pairs:
        ap_m = torch.minimum(ap_img[3].mean(1, keepdim=True), ap_img[4].mean(1, keepdim=True)).mean()
    else:
        ap_m = (ap_img[3] * (1.0 - mask)).mean()
    distill = (mask * ap[3 * k * nb:]).mean()
    return torch.cat([plain3, ap_m.reshape(1), distill.reshape(1)]), mask.mean()


def _multi_smooth(li: Tensor, r2: Tensor, d: list[Tensor], smooth_y: bool) -> Tensor:
    """The four smoothness terms of one scale (views (B,3,h,w), d = [d_s, d_l, d_r, d_m])."""
    w_l, w_r2 = _edge_weight(li), _edge_weight(r2)
    imgs = torch.cat([li, li, r2, li]) if smooth_y else None
    return _smooth(torch.cat(d), torch.cat([w_l, w_l, w_r2, w_l]), imgs, li.shape[0])


def _at_scale(pyramids: Sequence[list[Tensor]], disps: Sequence[list[Tensor]], i: int,
              rec: Recipe) -> tuple[list[Tensor], list[Tensor]]:
    """Scale ``i``'s views and disparities as the photometric terms compare them: the pyramid
    level, or (``full_res_loss``) the full-resolution views and the disparities upsampled to them."""
    if not rec.full_res_loss:
        return [p[i] for p in pyramids], [d[i] for d in disps]
    size = (pyramids[0][0].shape[2], pyramids[0][0].shape[3])
    return [p[0] for p in pyramids], [upsample_disp(d[i], size) for d in disps]


def _coarse(pyramids: Sequence[list[Tensor]], disps: Sequence[list[Tensor]], n: int,
            count: int) -> list[tuple[list[Tensor], list[Tensor]]]:
    """The recipe's ``coarse_scales``: the views' and the disparities' coarsest level (``n - 1``),
    area-resized together (views in one call, disparities in another) to the ``count`` levels
    below it: per level, (views, disparities). Raises ValueError when a level is under 2 px."""

    views = coarse_pyramid(torch.cat([p[n - 1] for p in pyramids]), n - 1, count)
    ds = coarse_pyramid(torch.cat([d[n - 1] for d in disps]), n - 1, count)
    return [(list(v.chunk(len(pyramids))), list(d.chunk(len(disps)))) for v, d in zip(views, ds)]


def _multi(model_cfg: ModelConfig, loss_cfg: LossConfig, out: Mapping[str, Sequence[Tensor]],
           batch: Mapping[str, Tensor], rec: Recipe) -> tuple[Tensor, dict[str, Tensor]]:
    n = loss_cfg.num_scales
    pl, p1, p2 = _pyramids(batch, ("L", "R1", "R2"), n)
    ds = [_disps(out, k, n, pl) for k in ("d_s", "d_l", "d_r", "d_m")]
    width = pl[0].shape[-1]
    parts = []
    for i in range(n):  # one stack per scale: one of all four full-resolution scales was slower than plain
        views, di = _at_scale((pl, p1, p2), ds, i, rec)
        parts.append(_photometric(*views, di, loss_cfg, model_cfg, width, rec.min_pairs))
    if rec.coarse_scales:  # the photometric and distillation terms only: no smoothness there
        for views, di in _coarse((pl, p1, p2), ds, n, rec.coarse_scales):
            parts.append(_photometric(*views, di, loss_cfg, model_cfg, width, rec.min_pairs))
    terms, occluded = torch.stack([t for t, _ in parts]).sum(0), parts[0][1]
    smooth = sum(_multi_smooth(pl[i], p2[i], [d[i] for d in ds], loss_cfg.smooth_y) / 2**i for i in range(n))
    assert isinstance(smooth, Tensor)
    total = terms.sum() + loss_cfg.smooth_weight * smooth
    names = ("ap_small", "ap_wide_left", "ap_wide_right", "ap_multi", "distill")
    return total, {"loss": total, **dict(zip(names, terms.unbind())), "smooth": smooth, "occluded_frac": occluded}


def _single_photometric(li: Tensor, ri: Tensor, d_l: Tensor, d_r: Tensor, loss_cfg: LossConfig) -> Tensor:
    """(3,) = ap_left, ap_right, lr of one scale: views (B, 3, h, w), disparities (B, 1, h, w)."""
    est = sample_horizontal(torch.cat([ri, li]), torch.cat([-d_l, d_r]))
    ap = _appearance(torch.cat([li, ri]), est, loss_cfg.ssim_weight).reshape(2, -1).mean(1)
    lr = li.new_zeros(1)
    if loss_cfg.lr_weight > 0.0:
        warped = sample_horizontal(torch.cat([d_r, d_l]), torch.cat([-d_l, d_r]))
        lr = (warped - torch.cat([d_l, d_r])).abs().reshape(2, -1).mean(1).sum().reshape(1)
    return torch.cat([ap, lr])


def _single(model_cfg: ModelConfig, loss_cfg: LossConfig, out: Mapping[str, Sequence[Tensor]],
            batch: Mapping[str, Tensor], rec: Recipe) -> tuple[Tensor, dict[str, Tensor]]:
    n = loss_cfg.num_scales
    pl, pr = _pyramids(batch, ("L", model_cfg.single_right_key), n)
    d_l, d_r = _disps(out, "d_l", n, pl), _disps(out, "d_r", n, pl)
    parts = []
    for i in range(n):
        (li, ri), (dl, dr) = _at_scale((pl, pr), (d_l, d_r), i, rec)
        parts.append(_single_photometric(li, ri, dl, dr, loss_cfg))
    if rec.coarse_scales:  # the photometric and left-right terms only: no smoothness there
        for (li, ri), (dl, dr) in _coarse((pl, pr), (d_l, d_r), n, rec.coarse_scales):
            parts.append(_single_photometric(li, ri, dl, dr, loss_cfg))
    terms = torch.stack(parts).sum(0)
    smooth = sum(_smooth(torch.cat([d_l[i], d_r[i]]), torch.cat([_edge_weight(pl[i]), _edge_weight(pr[i])]),
                         torch.cat([pl[i], pr[i]]) if loss_cfg.smooth_y else None, pl[i].shape[0]) / 2**i
                 for i in range(n))
    assert isinstance(smooth, Tensor)
    ap_l, ap_r, lr = terms.unbind()
    total = ap_l + ap_r + loss_cfg.smooth_weight * smooth + loss_cfg.lr_weight * lr
    return total, {"loss": total, "ap_left": ap_l, "ap_right": ap_r, "smooth": smooth, "lr": lr}


def fast_compute_loss(model_cfg: ModelConfig, loss_cfg: LossConfig, out: Mapping[str, Sequence[Tensor]],
                      batch: Mapping[str, Tensor], recipe: Recipe | None = None) -> tuple[Tensor, dict[str, float]]:
    """:func:`mbrig.train.losses.compute_loss` in batched ops: (scalar loss, {term: float}), the
    same keys. batch: "L", "R1", "R2" (B,3,H,W) in [0, 1]; out: the model's output dict; recipe:
    the switches (None: the paper's), which :func:`supports` must accept."""
    rec = recipe if recipe is not None else Recipe()
    if not supports(loss_cfg, rec):
        raise ValueError("the fast loss does not compute this loss config or recipe; use compute_loss")
    if rec.mix_per_scale:

        return mean_of_losses([fast_compute_loss(model_cfg, loss_cfg, out, batch, r) for r in rec.without_mix()])
    fn = _multi if model_cfg.kind == "multi" else _single
    total, terms = fn(model_cfg, loss_cfg, out, batch, rec)
    keys = list(terms)
    values = torch.stack([terms[k].detach().float() for k in keys]).tolist()  # one host sync
    return total, dict(zip(keys, values))


def training_loss(graph: str, net: nn.Module, model_cfg: ModelConfig, loss_cfg: LossConfig,
                  batch: Mapping[str, Tensor], amp: bool = False, recipe: Any = None) -> tuple[Tensor, dict[str, float]]:
    """Forward (under autocast when ``amp``) and loss (float32) of one training step on ``batch``
    by ``graph`` ("fast" or "plain"). ``recipe``: :class:`mbrig.train.recipe.Recipe` switches; the
    fast loss computes the ones that change the loss (``full_res_loss``, ``min_pairs``, ``coarse_scales``) but not
    ``presmooth_px``, which takes the plain loss (after the fast forward). Returns (scalar loss,
    {term: float})."""
    if graph not in GRAPHS:
        raise ValueError(f"graph {graph!r}: use one of {', '.join(GRAPHS)}")
    left = batch["L"]
    with torch.autocast(left.device.type, enabled=amp):
        outputs = net(left) if graph == "plain" else model_forward(net, left)
    if graph == "plain" or not supports(loss_cfg, recipe) or model_cfg.kind == "supervised":

        return compute_loss(model_cfg, loss_cfg, outputs, batch, recipe=recipe)
    return fast_compute_loss(model_cfg, loss_cfg, outputs, batch, recipe)
