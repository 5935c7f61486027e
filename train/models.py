"""The multi-baseline network of Imran et al. and the single-baseline (Monodepth) baseline.

Both see only the reference view L: (B,3,H,W) floats in [0, 1], H and W divisible by the
encoder's multiple (128 for VGG, 32 for ResNet-18). ``forward`` returns a dict of lists over 4
scales, full resolution first; scale i is (B,1,H/2^i,W/2^i), disparity as a fraction of the
width (``disp_frac``):

* ``multi`` (:class:`MultiBaselineNet`): one shared encoder, three decoders.
  ``"d_s"``: decoder 1, small-pair left disparity, ``max_disp_small * sigmoid``;
  ``"d_l"``, ``"d_r"``: decoder 2, wide-pair left and right disparities (2 channels);
  ``"d_m"``: decoder 3, the multi-baseline left disparity (wide-pair scale), used alone at
  inference.
* ``single`` (:class:`SingleBaselineNet`): one encoder and one decoder with 2 channels,
  ``"d_l"`` and ``"d_r"`` for the chosen pair (small: range ``max_disp_small``, wide:
  ``max_disp_wide``).

``model.infer(L)`` runs only the encoder and the inference decoder and returns the left
disparity (B,1,H,W); ``model.inference_module()`` is that path as its own module (sharing the
weights) for export. Neither changes train/eval mode or gradient mode: call ``model.eval()``
and wrap in ``torch.inference_mode()`` as needed.
"""

from __future__ import annotations

import logging

from torch import Tensor, nn

from mbrig.train.config import ModelConfig
from mbrig.train.networks import DisparityDecoder, build_encoder

__all__ = [
    "MultiBaselineNet",
    "SingleBaselineNet",
    "InferenceNet",
    "build_model",
    "count_parameters",
    "OUTPUT_KEYS",
]

log = logging.getLogger(__name__)

OUTPUT_KEYS: dict[str, tuple[str, ...]] = {
    "multi": ("d_s", "d_l", "d_r", "d_m"),
    "single": ("d_l", "d_r"),
    "supervised": ("d_l", "d_r"),
}


def count_parameters(module: nn.Module) -> int:
    """Number of trainable parameters (BatchNorm running statistics are buffers, not counted)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def _split(disps: list[Tensor], channel: int) -> list[Tensor]:
    return [d[:, channel : channel + 1] for d in disps]


class InferenceNet(nn.Module):
    """Encoder + one decoder -> one channel of its full-resolution disparity.

    forward: (B,3,H,W) in [0, 1] -> (B,1,H,W) disp_frac. Shares its submodules with the model
    it came from, and starts in its train/eval mode.
    """

    def __init__(self, encoder: nn.Module, decoder: DisparityDecoder, channel: int = 0) -> None:
        super().__init__()
        if not (0 <= channel < decoder.out_channels):
            raise ValueError(f"channel {channel} is not one of the decoder's {decoder.out_channels}")
        self.encoder = encoder
        self.decoder = decoder
        self.channel = channel
        # Take the mode of the model it came from (without touching the shared submodules):
        # exporters read the top module's flag, and BatchNorm must stay in eval after eval().
        self.training = encoder.training or decoder.training

    def forward(self, left: Tensor) -> Tensor:
        disp = self.decoder(self.encoder(left))[0]
        return disp[:, self.channel : self.channel + 1]


class MultiBaselineNet(nn.Module):
    """The paper's network: shared encoder, decoders 1 (small pair), 2 (wide pair, left and
    right), 3 (multi-baseline). forward(L) -> {"d_s", "d_l", "d_r", "d_m"}: lists of 4
    (B,1,H/2^i,W/2^i) disparities (fractions of width), full resolution first."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        if cfg.kind != "multi":
            raise ValueError(f"MultiBaselineNet needs kind 'multi', got {cfg.kind!r}")
        self.cfg = cfg
        self.encoder = build_encoder(cfg.encoder)
        ch = self.encoder.channels
        self.decoder_small = DisparityDecoder(ch, 1, cfg.max_disp_small)
        self.decoder_wide = DisparityDecoder(ch, 2, cfg.max_disp_wide)
        self.decoder_multi = DisparityDecoder(ch, 1, cfg.max_disp_wide)

    def forward(self, left: Tensor) -> dict[str, list[Tensor]]:
        feats = self.encoder(left)
        wide = self.decoder_wide(feats)
        return {
            "d_s": self.decoder_small(feats),
            "d_l": _split(wide, 0),
            "d_r": _split(wide, 1),
            "d_m": self.decoder_multi(feats),
        }

    def inference_module(self) -> InferenceNet:
        """Encoder + decoder 3 (shared weights): (B,3,H,W) -> (B,1,H,W) disp_frac."""
        return InferenceNet(self.encoder, self.decoder_multi, 0)

    def infer(self, left: Tensor) -> Tensor:
        """Decoder 3's full-resolution disparity (B,1,H,W), fraction of width (wide-pair scale)."""
        return self.inference_module()(left)


class SingleBaselineNet(nn.Module):
    """Monodepth-style stereo on one pair: encoder + one 2-channel decoder.
    forward(L) -> {"d_l", "d_r"}: lists of 4 (B,1,H/2^i,W/2^i) disparities, full res first."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        if cfg.kind not in ("single", "supervised"):  # supervised: the same network, another loss
            raise ValueError(f"SingleBaselineNet needs kind 'single' or 'supervised', got {cfg.kind!r}")
        self.cfg = cfg
        self.encoder = build_encoder(cfg.encoder)
        self.decoder = DisparityDecoder(self.encoder.channels, 2, cfg.single_max_disp)

    def forward(self, left: Tensor) -> dict[str, list[Tensor]]:
        disps = self.decoder(self.encoder(left))
        return {"d_l": _split(disps, 0), "d_r": _split(disps, 1)}

    def inference_module(self) -> InferenceNet:
        """Encoder + decoder, left channel only: (B,3,H,W) -> (B,1,H,W) disp_frac."""
        return InferenceNet(self.encoder, self.decoder, 0)

    def infer(self, left: Tensor) -> Tensor:
        """The left-view disparity (B,1,H,W), fraction of width (scale of the trained pair)."""
        return self.inference_module()(left)


def build_model(cfg: ModelConfig) -> MultiBaselineNet | SingleBaselineNet:
    """The network ``cfg`` describes, randomly initialised (call ``torch.manual_seed`` first
    for reproducible weights)."""
    model: MultiBaselineNet | SingleBaselineNet
    if cfg.kind == "multi":
        model = MultiBaselineNet(cfg)
    else:
        model = SingleBaselineNet(cfg)
    log.debug("built %s model (%s encoder): %d parameters", cfg.kind, cfg.encoder, count_parameters(model))
    return model
