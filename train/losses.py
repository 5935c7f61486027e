"""The training losses of the multi-baseline network and of the single-baseline baseline.

Notation (scale i of a 4-level pyramid, images area-resized to H/2^i x W/2^i):

* appearance L_a(I, I') = mean(alpha (1 - SSIM(I, I')) / 2 + (1 - alpha) |I - I'|), alpha = 0.85,
  3x3 SSIM (:mod:`mbrig.train.ssim`);
* smoothness L_s(d, I) = mean(|dx d| exp(-mean_c |dx I|)), divided by 2^i; horizontal only as in
  the official code (``LossConfig.smooth_y`` adds the vertical term);
* M: the occlusion mask of decoder 2's d_l, d_r (:func:`mbrig.train.warp.occlusion_mask`).

multi, summed over scales:
  L_a(L, L'_1) + L_a(L, L'_2) + L_a(R2, R2') + mean((1 - M) L_a-map(L, L'_3)) + L_da
  + w_s (L_s(d_s, L) + L_s(d_l, L) + L_s(d_r, R2) + L_s(d_m, L)),
  with L'_1 = R1 warped by d_s, L'_2 = R2 by d_l, R2' = L by d_r, L'_3 = R2 by d_m and
  L_da = mean(M (alpha (1 - SSIM(r sg(d_s), d_m)) / 2 + (1 - alpha) |r sg(d_s) - d_m|)),
  sg = stop-gradient (no gradient reaches decoder 1 through L_da).

The recipe's ``coarse_scales`` adds the photometric, L_da and L_lr terms at that many levels below
the coarsest (views and the coarsest disparities area-resized), with no smoothness term.

single (Monodepth, pair (L, R) with R = R1 for pair small, R2 for wide), summed over scales:
  L_a(L, L') + L_a(R, R') + w_s (L_s(d_l, L) + L_s(d_r, R)) + w_lr L_lr,
  L_lr = mean|d_r(x - d_l W) - d_l| + mean|d_l(x + d_r W) - d_r| (Monodepth's left-right term).
  With the recipe's ``automask`` (monodepth2's auto-masking), each L_a(I, I') is
  mean(min(L_a-map(I, I'), L_a-map(I, J))) with J the unwarped other view (channel means first).

Losses are computed in float32 whatever the network's dtype (safe under autocast).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mbrig.train.config import LossConfig, ModelConfig
from mbrig.train.recipe import Recipe, presmooth, upsample_disp
from mbrig.train.ssim import ssim_dissimilarity
from mbrig.train.supervised import supervised_loss
from mbrig.train.warp import occlusion_mask, reconstruct_left, reconstruct_right

__all__ = [
    "scale_pyramid",
    "coarse_pyramid",
    "appearance_map",
    "appearance_loss",
    "automasked_appearance_loss",
    "smoothness_loss",
    "distill_loss",
    "lr_consistency_loss",
    "compute_loss",
    "training_loss",
    "mean_of_losses",
    "MULTI_LOG_KEYS",
    "SINGLE_LOG_KEYS",
]

MULTI_LOG_KEYS: tuple[str, ...] = (
    "loss", "ap_small", "ap_wide_left", "ap_wide_right", "ap_multi", "distill", "smooth",
    "occluded_frac",
)
SINGLE_LOG_KEYS: tuple[str, ...] = ("loss", "ap_left", "ap_right", "smooth", "lr")


def scale_pyramid(img: Tensor, num_scales: int) -> list[Tensor]:
    """[img, img at 1/2, 1/4, ...]: area-resized (box average) to (H // 2^i, W // 2^i).

    img: (B,C,H,W). Returns ``num_scales`` tensors, full resolution first.
    """
    if img.dim() != 4:
        raise ValueError(f"pyramid needs (B,C,H,W), got {tuple(img.shape)}")
    h, w = img.shape[2], img.shape[3]
    out = [img]
    for i in range(1, num_scales):
        out.append(F.interpolate(img, size=(h // 2**i, w // 2**i), mode="area"))
    return out


def appearance_map(target: Tensor, estimate: Tensor, ssim_weight: float = 0.85) -> Tensor:
    """Per-pixel photometric error alpha (1 - SSIM) / 2 + (1 - alpha) |target - estimate|.

    target, estimate: (B,C,H,W) in [0, 1]. Returns (B,C,H,W).
    """
    if target.shape != estimate.shape:
        raise ValueError(
            f"appearance needs equal shapes, got {tuple(target.shape)} and {tuple(estimate.shape)}"
        )
    l1 = (target - estimate).abs()
    if ssim_weight == 0.0:
        return l1
    return ssim_weight * ssim_dissimilarity(estimate, target) + (1.0 - ssim_weight) * l1


def appearance_loss(target: Tensor, estimate: Tensor, ssim_weight: float = 0.85) -> Tensor:
    """Mean of :func:`appearance_map`: a scalar."""
    return appearance_map(target, estimate, ssim_weight).mean()


def automasked_appearance_loss(target: Tensor, estimate: Tensor, source: Tensor, ssim_weight: float = 0.85) -> Tensor:
    """Monodepth2's auto-masked photometric loss (the recipe's ``automask``): per pixel, the lower of
    the error of the warped view (``estimate``) and of the unwarped one (``source``, the identity
    reprojection), both as :func:`appearance_map` averaged over the channels, then the mean.

    A pixel the unwarped view already explains as well as the warp (a textureless or static
    region, or one the view cannot see) adds no gradient to the disparity. monodepth2 adds noise of
    1e-5 to the identity error to break ties; here a tie is left as it is (deterministic).
    target, estimate, source: (B,C,H,W) in [0, 1]. Returns a scalar.
    """
    if source.shape != target.shape:
        raise ValueError(f"automask needs the source view's shape {tuple(target.shape)}, got {tuple(source.shape)}")
    warped = appearance_map(target, estimate, ssim_weight).mean(1, keepdim=True)
    identity = appearance_map(target, source, ssim_weight).mean(1, keepdim=True)
    return torch.minimum(warped, identity).mean()


def _pair_appearance(target: Tensor, estimate: Tensor, source: Tensor, ssim_weight: float, rec: Recipe) -> Tensor:
    """A single model's photometric term: :func:`appearance_loss`, or with the recipe's ``automask``
    :func:`automasked_appearance_loss` (``source``: the view before the warp)."""
    if rec.automask:
        return automasked_appearance_loss(target, estimate, source, ssim_weight)
    return appearance_loss(target, estimate, ssim_weight)


def smoothness_loss(disp: Tensor, img: Tensor, smooth_y: bool = False) -> Tensor:
    """Edge-aware smoothness mean(|dx d| exp(-mean_c |dx I|)) (+ the same in y if smooth_y).

    disp: (B,1,H,W); img: (B,C,H,W) of the view disp belongs to. Returns a scalar.
    """
    if disp.dim() != 4 or img.dim() != 4 or disp.shape[2:] != img.shape[2:]:
        raise ValueError(
            f"smoothness needs disp (B,1,H,W) and image (B,C,H,W) of the same H,W, got "
            f"{tuple(disp.shape)} and {tuple(img.shape)}"
        )
    dx_d = disp[:, :, :, :-1] - disp[:, :, :, 1:]
    dx_i = (img[:, :, :, :-1] - img[:, :, :, 1:]).abs().mean(1, keepdim=True)
    loss = (dx_d * torch.exp(-dx_i)).abs().mean()
    if smooth_y:
        dy_d = disp[:, :, :-1, :] - disp[:, :, 1:, :]
        dy_i = (img[:, :, :-1, :] - img[:, :, 1:, :]).abs().mean(1, keepdim=True)
        loss = loss + (dy_d * torch.exp(-dy_i)).abs().mean()
    return loss


def distill_loss(
    d_m: Tensor, d_s: Tensor, mask: Tensor, baseline_ratio: float, ssim_weight: float = 0.85
) -> Tensor:
    """L_da: on occluded pixels (mask = 1) pull d_m towards r * d_s, with no gradient to d_s.

    d_m, d_s, mask: (B,1,H,W) (d_s is the small-pair disparity, scaled by r = baseline_ratio
    to the wide pair). Returns a scalar (mean over all pixels, masked ones contributing 0).
    """
    if not (d_m.shape == d_s.shape == mask.shape):
        raise ValueError(
            f"L_da needs d_m, d_s, mask of one (B,1,H,W) shape, got {tuple(d_m.shape)}, "
            f"{tuple(d_s.shape)}, {tuple(mask.shape)}"
        )
    target = baseline_ratio * d_s.detach()
    err = appearance_map(target, d_m, ssim_weight)
    return (mask.detach() * err).mean()


def lr_consistency_loss(d_l: Tensor, d_r: Tensor) -> Tensor:
    """Monodepth's left-right disparity consistency: a scalar. d_l, d_r: (B,1,H,W)."""
    r_to_l = reconstruct_left(d_r, d_l)
    l_to_r = reconstruct_right(d_l, d_r)
    return (r_to_l - d_l).abs().mean() + (l_to_r - d_r).abs().mean()


def _scales(out: Mapping[str, Sequence[Tensor]], key: str, n: int, pyr: list[Tensor]) -> list[Tensor]:
    if key not in out:
        raise ValueError(f"model output has no {key!r} (keys: {', '.join(out)})")
    disps = out[key]
    if len(disps) < n:
        raise ValueError(f"model output {key!r} has {len(disps)} scales, the loss needs {n}")
    res = []
    for i in range(n):
        d = disps[i].float()
        b, _, h, w = pyr[i].shape
        if tuple(d.shape) != (b, 1, h, w):
            raise ValueError(
                f"model output {key!r} scale {i} must be (B,1,H,W) = ({b},1,{h},{w}), "
                f"got {tuple(d.shape)}"
            )
        res.append(d)
    return res


def _view(batch: Mapping[str, Tensor], key: str, like: Tensor | None) -> Tensor:
    if key not in batch:
        raise ValueError(f"batch has no view {key!r} (keys: {', '.join(batch)})")
    img = batch[key].float()
    if img.dim() != 4 or img.shape[1] != 3:
        raise ValueError(f"batch view {key!r} must be (B,3,H,W) in [0,1], got {tuple(img.shape)}")
    if like is not None and img.shape != like.shape:
        raise ValueError(
            f"batch view {key!r} has shape {tuple(img.shape)}, L has {tuple(like.shape)}"
        )
    return img


def _logs(terms: dict[str, Tensor]) -> dict[str, float]:
    keys = list(terms)
    values = torch.stack([terms[k].detach().float() for k in keys]).tolist()  # one sync
    return dict(zip(keys, values))


def compute_loss(
    model_cfg: ModelConfig,
    loss_cfg: LossConfig,
    out: Mapping[str, Sequence[Tensor]],
    batch: Mapping[str, Tensor],
    recipe: Recipe | None = None,
) -> tuple[Tensor, dict[str, float]]:
    """The total training loss of ``out = model(batch["L"])`` and its terms for logging.

    batch: "L", "R1", "R2" as (B,3,H,W) in [0, 1] (single needs only L and its pair's view;
    supervised needs "depth", see :mod:`mbrig.train.supervised`).
    recipe: :class:`mbrig.train.recipe.Recipe` switches (None: the paper's loss; the supervised
    oracle has no photometric term, so they do not apply to it).
    Returns (scalar loss tensor, {term: float}) with the keys MULTI_LOG_KEYS, SINGLE_LOG_KEYS or
    SUPERVISED_LOG_KEYS.
    """
    if model_cfg.kind == "supervised":  # the oracle reference: ground-truth disparity, no photometric term

        return supervised_loss(model_cfg, loss_cfg, out, batch)
    rec = recipe if recipe is not None else Recipe()
    if rec.mix_per_scale:
        return mean_of_losses([compute_loss(model_cfg, loss_cfg, out, batch, r) for r in rec.without_mix()])
    n = loss_cfg.num_scales
    alpha = loss_cfg.ssim_weight
    left = _view(batch, "L", None)
    pyr_l = scale_pyramid(left, n)
    if model_cfg.kind == "multi":
        return _multi_loss(model_cfg, loss_cfg, out, batch, pyr_l, rec)
    right = _view(batch, model_cfg.single_right_key, left)
    pyr_r = scale_pyramid(right, n)
    ph_l, ph_r = _photo_pyramid(left, pyr_l, n, rec), _photo_pyramid(right, pyr_r, n, rec)
    d_l = _scales(out, "d_l", n, pyr_l)
    d_r = _scales(out, "d_r", n, pyr_l)
    zero = left.new_zeros(())
    ap_l, ap_r, smooth, lr = zero, zero, zero, zero
    for i in range(n):
        dl, dr = _photo_disp(d_l[i], rec, left), _photo_disp(d_r[i], rec, left)
        li, ri = ph_l[i], ph_r[i]
        ap_l = ap_l + _pair_appearance(li, reconstruct_left(ri, dl), ri, alpha, rec)
        ap_r = ap_r + _pair_appearance(ri, reconstruct_right(li, dr), li, alpha, rec)
        s = smoothness_loss(d_l[i], pyr_l[i], loss_cfg.smooth_y) + smoothness_loss(
            d_r[i], pyr_r[i], loss_cfg.smooth_y
        )
        smooth = smooth + s / 2**i
        if loss_cfg.lr_weight > 0.0:
            lr = lr + lr_consistency_loss(dl, dr)
    if rec.coarse_scales:
        views_l, views_r = (coarse_pyramid(p[n - 1], n - 1, rec.coarse_scales) for p in (pyr_l, pyr_r))
        coarse_l, coarse_r = (coarse_pyramid(d[n - 1], n - 1, rec.coarse_scales) for d in (d_l, d_r))
        for li, ri, dl, dr in zip(views_l, views_r, coarse_l, coarse_r):
            ap_l = ap_l + _pair_appearance(li, reconstruct_left(ri, dl), ri, alpha, rec)
            ap_r = ap_r + _pair_appearance(ri, reconstruct_right(li, dr), li, alpha, rec)
            if loss_cfg.lr_weight > 0.0:
                lr = lr + lr_consistency_loss(dl, dr)
    total = ap_l + ap_r + loss_cfg.smooth_weight * smooth + loss_cfg.lr_weight * lr
    logs = _logs({"loss": total, "ap_left": ap_l, "ap_right": ap_r, "smooth": smooth, "lr": lr})
    return total, logs


def training_loss(net: nn.Module, model_cfg: ModelConfig, loss_cfg: LossConfig, batch: Mapping[str, Tensor],
                  amp: bool = False, recipe: Recipe | None = None) -> tuple[Tensor, dict[str, float]]:
    """The forward pass of one training step (under autocast when ``amp``) and its loss (float32,
    :func:`compute_loss`) on ``batch``: "L", "R1", "R2" (B,3,H,W) in [0, 1] ("depth" for the
    supervised oracle). ``net``: the model (or its DDP wrapper), called on ``batch["L"]``.
    Returns (scalar loss, {term: float})."""
    left = batch["L"]
    with torch.autocast(left.device.type, enabled=amp):
        outputs = net(left)
    return compute_loss(model_cfg, loss_cfg, outputs, batch, recipe=recipe)


def mean_of_losses(losses: Sequence[tuple[Tensor, dict[str, float]]]) -> tuple[Tensor, dict[str, float]]:
    """The mean of (loss, logged terms) pairs with the same keys (the recipe's ``mix_per_scale``)."""
    total = sum(loss for loss, _ in losses) / len(losses)
    keys = losses[0][1].keys()
    return total, {k: sum(logs[k] for _, logs in losses) / len(losses) for k in keys}


def _photo_pyramid(img: Tensor, pyr: list[Tensor], n: int, rec: Recipe) -> list[Tensor]:
    """The views the photometric terms compare at each scale: the pyramid (paper), or the
    full-resolution view at every scale (``full_res_loss``); blurred first with ``presmooth_px``."""
    if rec.presmooth_px > 0:
        img = presmooth(img, rec.presmooth_px)
        pyr = scale_pyramid(img, n) if not rec.full_res_loss else pyr
    return [img] * n if rec.full_res_loss else pyr


def _photo_disp(d: Tensor, rec: Recipe, full: Tensor) -> Tensor:
    """A scale's disparity as the photometric terms use it (upsampled with ``full_res_loss``)."""
    return upsample_disp(d, tuple(full.shape[-2:])) if rec.full_res_loss else d


def _multi_loss(
    model_cfg: ModelConfig,
    loss_cfg: LossConfig,
    out: Mapping[str, Sequence[Tensor]],
    batch: Mapping[str, Tensor],
    pyr_l: list[Tensor],
    rec: Recipe,
) -> tuple[Tensor, dict[str, float]]:
    n = loss_cfg.num_scales
    left = pyr_l[0]
    r1_full, r2_full = _view(batch, "R1", left), _view(batch, "R2", left)
    pyr_r1 = scale_pyramid(r1_full, n)
    pyr_r2 = scale_pyramid(r2_full, n)
    ph_l = _photo_pyramid(left, pyr_l, n, rec)
    ph_r1, ph_r2 = _photo_pyramid(r1_full, pyr_r1, n, rec), _photo_pyramid(r2_full, pyr_r2, n, rec)
    d_s = _scales(out, "d_s", n, pyr_l)
    d_l = _scales(out, "d_l", n, pyr_l)
    d_r = _scales(out, "d_r", n, pyr_l)
    d_m = _scales(out, "d_m", n, pyr_l)
    width_px = left.shape[-1]
    sy = loss_cfg.smooth_y
    zero = left.new_zeros(())
    ap_s, ap_wl, ap_wr, ap_m, da, smooth = zero, zero, zero, zero, zero, zero
    occluded = zero
    for i in range(n):
        ds, dl, dr, dm = (_photo_disp(d[i], rec, left) for d in (d_s, d_l, d_r, d_m))
        terms = _multi_photometric(ph_l[i], ph_r1[i], ph_r2[i], (ds, dl, dr, dm), model_cfg, loss_cfg, rec, width_px)
        ap_s, ap_wl, ap_wr, ap_m, da = (a + t for a, t in zip((ap_s, ap_wl, ap_wr, ap_m, da), terms[:5]))
        if i == 0:
            occluded = terms[5].mean()
        s = (
            smoothness_loss(d_s[i], pyr_l[i], sy)
            + smoothness_loss(d_l[i], pyr_l[i], sy)
            + smoothness_loss(d_r[i], pyr_r2[i], sy)
            + smoothness_loss(d_m[i], pyr_l[i], sy)
        )
        smooth = smooth + s / 2**i
    if rec.coarse_scales:
        views = [coarse_pyramid(p[n - 1], n - 1, rec.coarse_scales) for p in (pyr_l, pyr_r1, pyr_r2)]
        coarse_d = [coarse_pyramid(d[n - 1], n - 1, rec.coarse_scales) for d in (d_s, d_l, d_r, d_m)]
        for k in range(rec.coarse_scales):
            terms = _multi_photometric(*(v[k] for v in views), tuple(d[k] for d in coarse_d), model_cfg, loss_cfg,
                                       rec, width_px)
            ap_s, ap_wl, ap_wr, ap_m, da = (a + t for a, t in zip((ap_s, ap_wl, ap_wr, ap_m, da), terms[:5]))
    total = ap_s + ap_wl + ap_wr + ap_m + da + loss_cfg.smooth_weight * smooth
    logs = _logs(
        {
            "loss": total,
            "ap_small": ap_s,
            "ap_wide_left": ap_wl,
            "ap_wide_right": ap_wr,
            "ap_multi": ap_m,
            "distill": da,
            "smooth": smooth,
            "occluded_frac": occluded,
        }
    )
    return total, logs


def _multi_photometric(li: Tensor, r1: Tensor, r2: Tensor, disps: tuple[Tensor, Tensor, Tensor, Tensor],
                       model_cfg: ModelConfig, loss_cfg: LossConfig, rec: Recipe,
                       width_px: int) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """One scale's photometric and distillation terms of multi: (ap_s, ap_wl, ap_wr, ap_m, L_da, M).

    li, r1, r2: (B,3,h,w) views of the scale; disps: d_s, d_l, d_r, d_m, each (B,1,h,w) in
    fractions of the width; width_px: the full-resolution width (the occlusion threshold's unit).
    """
    ds, dl, dr, dm = disps
    alpha = loss_cfg.ssim_weight
    ap_s = appearance_loss(li, reconstruct_left(r1, ds), alpha)
    ap_wl = appearance_loss(li, reconstruct_left(r2, dl), alpha)
    ap_wr = appearance_loss(r2, reconstruct_right(li, dr), alpha)
    mask = occlusion_mask(dl, dr, width_px, loss_cfg.occlusion_threshold_px)
    err_m = appearance_map(li, reconstruct_left(r2, dm), alpha)
    if rec.min_pairs:  # per pixel, the pair that sees it: R2 by d_m or R1 by d_m / r
        err_1 = appearance_map(li, reconstruct_left(r1, dm / model_cfg.baseline_ratio), alpha)
        ap_m = torch.minimum(err_m.mean(1, keepdim=True), err_1.mean(1, keepdim=True)).mean()
    else:
        ap_m = ((1.0 - mask) * err_m).mean()
    da = distill_loss(dm, ds, mask, model_cfg.baseline_ratio, alpha)
    return ap_s, ap_wl, ap_wr, ap_m, da, mask


def coarse_pyramid(img: Tensor, level: int, count: int) -> list[Tensor]:
    """The recipe's ``coarse_scales``: ``img`` (B,C,h,w), at pyramid level ``level``, area-resized
    to the ``count`` levels below it, (h // 2^k, w // 2^k) for k = 1..count. Raises ValueError when
    a level would be under 2 px high or wide."""
    h, w = img.shape[-2:]
    out = []
    for k in range(1, count + 1):
        size = (h // 2**k, w // 2**k)
        if min(size) < 2:
            raise ValueError(f"recipe coarse_scales {count}: the pyramid's level {level + k} would be "
                             f"{size[0]}x{size[1]} px (level {level} is {h}x{w}); use fewer coarse scales or a larger size")
        out.append(F.interpolate(img, size=size, mode="area"))
    return out
