"""The inference graph rewritten for speed: the same function, less work and memory traffic.

:func:`fast_inference_net` turns an :class:`~mbrig.train.models.InferenceNet` (encoder + one
decoder -> the left disparity) into a :class:`FastInferenceNet` with the same weights and the
same output (to float rounding, about 1e-6 relative), by exact rewrites:

1. **Sub-pixel upconvs.** The decoder's "nearest x2 upsampling, then 3x3 conv" gives, at each
   of the four output phases (row parity a, column parity b), a 2x2 conv of the low-resolution
   input whose taps are sums of the 3x3 kernel's rows and columns. The four are one conv with
   4 C_out filters (2x2, zero padding 1) on the (h, w) input; its (h+1, w+1) outputs, cropped
   by phase, interleave into the (2h, 2w) result. 16/36 of the multiply-adds, and no
   upsampled tensor is made. The zero padding matches: row -1 of the upsampled image is row -1
   of the low-resolution one.
2. **BatchNorm folded** into the preceding conv (eval statistics), for the ResNet encoder, and
   its ReLUs and residual adds fused into the convs.
3. **Pre-packed oneDNN convolutions** (:class:`PackedConv2d`): in eager CPU inference each
   conv's weight is reordered once per input shape, not on every call, as Inductor does.
4. **Channels-last (NHWC) memory** throughout: oneDNN runs the decoder's odd channel counts
   (17, 65, 129, 385: a skip and a disparity concatenated) at full speed in NHWC, not in NCHW;
   each level's upconv phases, skip and upsampled disparity are written straight into one
   buffer, the next conv's input.
5. **One-channel heads** (:class:`TapsHead`) as a 1x1 conv to the 9 kernel taps and shifted
   sums; only the returned channel of the last disparity head is computed.

The FLOPs executed at 256x512 fall from 29.8 to 26.4 GFLOP (VGG) and from 21.7 to 18.5
(ResNet-18); ``mbrig bench infer`` measures both graphs. While tracing, exporting or compiling
(and inside :func:`plain_ops`) the graph uses standard ops only, so TorchScript and ONNX files
of it need no mbrig. :func:`compile_inference` adds ``torch.compile`` (Inductor, with
freezing); it needs a C++ compiler and compiles once per input size.
"""

from __future__ import annotations

import contextlib
import copy
import logging
import threading
from collections.abc import Callable, Iterator

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mbrig.train.errors import TrainError
from mbrig.train.models import InferenceNet
from mbrig.train.networks import DISP_LEVELS, DisparityDecoder, ResNet18Encoder, VGGEncoder, check_image_input

__all__ = [
    "subpixel_upconv_weight",
    "interleave_phases",
    "SubpixelUpconv",
    "FastDisparityDecoder",
    "FastInferenceNet",
    "fast_inference_net",
    "fold_batchnorm",
    "compile_inference",
    "plain_ops",
    "PackedConv2d",
    "TapsHead",
    "CompileError",
]

log = logging.getLogger(__name__)

# Output phases (row parity a, column parity b) in the order of the sub-pixel conv's filter groups.
_PHASES: tuple[tuple[int, int], ...] = ((0, 0), (0, 1), (1, 0), (1, 1))


# Input shapes a PackedConv2d keeps a packed weight for (each costs one copy of the weight).
_MAX_PACKED_SHAPES = 4


class CompileError(TrainError):
    """``torch.compile`` could not build the inference graph (no C++ compiler, say)."""


_PLAIN_OPS = threading.local()


@contextlib.contextmanager
def plain_ops() -> Iterator[None]:
    """Within this block the fast graph runs only standard ops (``F.conv2d``, ``torch.cat``,
    pixel shuffle), as while tracing: for FLOP counters and checks of the eager-only paths."""
    before = getattr(_PLAIN_OPS, "on", False)
    _PLAIN_OPS.on = True
    try:
        yield
    finally:
        _PLAIN_OPS.on = before


def _traceable() -> bool:
    """True while a graph is being recorded (TorchScript trace, ONNX export, torch.compile) or
    inside :func:`plain_ops`: then only plain, exportable ops are used."""
    return bool(torch.compiler.is_compiling() or torch.jit.is_tracing() or torch.onnx.is_in_onnx_export()
                or getattr(_PLAIN_OPS, "on", False))


# Whether this torch build has oneDNN's pre-packed convolution (checked once, not per conv call).
_HAVE_ONEDNN = torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_convolution_pointwise")


def _onednn_ok(x: Tensor) -> bool:
    return (_HAVE_ONEDNN and not _traceable() and x.device.type == "cpu" and x.dtype == torch.float32
            and not x.requires_grad)


class PackedConv2d(nn.Module):
    """A frozen conv (+ optional fused ReLU, + optional fused residual add before it).

    forward(x (B, C_in, H, W)[, residual (B, C_out, H', W')]) -> (B, C_out, H', W'). In eager CPU
    float32 inference it runs oneDNN with the weight reordered once per input shape (as Inductor
    does) instead of on every call, and fuses the ReLU and the add; elsewhere (tracing, export,
    compile, other devices) it is ``F.conv2d`` and plain ops. The weight must not change after
    construction (build a new graph from a changed model).
    """

    def __init__(self, conv: nn.Conv2d, relu: bool = False) -> None:
        super().__init__()
        self.in_channels, self.out_channels = conv.in_channels, conv.out_channels
        self.kernel_size = conv.kernel_size
        self.stride, self.padding, self.dilation, self.groups = conv.stride, conv.padding, conv.dilation, conv.groups
        if isinstance(self.padding, str):
            raise ValueError("PackedConv2d needs numeric padding")
        self.weight = nn.Parameter(conv.weight.detach().clone(), requires_grad=False)
        self.bias = nn.Parameter(conv.bias.detach().clone(), requires_grad=False) if conv.bias is not None else None
        self.relu = relu
        self._packed: dict[tuple[int, ...], Tensor] = {}
        self._onednn_failed = False

    def _apply(self, fn, recurse=True):  # type: ignore[no-untyped-def]  # .to(), .float(): repack
        self._packed = {}
        return super()._apply(fn, recurse)

    def _packed_weight(self, x: Tensor) -> Tensor:
        key = tuple(x.shape)
        w = self._packed.get(key)
        if w is None:
            w = torch.ops.mkldnn._reorder_convolution_weight(
                self.weight.contiguous(memory_format=torch.channels_last), list(self.padding), list(self.stride),
                list(self.dilation), self.groups, list(x.shape))
            if len(self._packed) >= _MAX_PACKED_SHAPES:  # many input shapes: keep memory bounded
                self._packed.pop(next(iter(self._packed)))
            self._packed[key] = w
        return w

    def forward(self, x: Tensor, residual: Tensor | None = None) -> Tensor:
        if not self._onednn_failed and _onednn_ok(x):
            args = (list(self.padding), list(self.stride), list(self.dilation), self.groups)
            try:
                w = self._packed_weight(x)
                if residual is None:
                    return torch.ops.mkldnn._convolution_pointwise(
                        x, w, self.bias, *args, "relu" if self.relu else "none", [], "")
                return torch.ops.mkldnn._convolution_pointwise.binary(
                    x, residual, w, self.bias, *args, "add", None, "relu" if self.relu else None, [], "")
            except RuntimeError as exc:  # an unusual torch build: fall back for good
                log.info("oneDNN pre-packed convolution unavailable (%s); using F.conv2d", str(exc).splitlines()[0][:100])
                self._onednn_failed = True
        y = F.conv2d(x, self.weight, self.bias, self.stride, self.padding, self.dilation, self.groups)
        if residual is not None:
            y = y + residual
        return F.relu(y) if self.relu else y


def _taps(k: Tensor, parity: int) -> Tensor:
    """Collapse the last axis (3 taps) of ``k`` to the 2 low-resolution taps of one parity.

    Parity 0 reads low-res offsets (-1, 0): taps (k0, k1 + k2); parity 1 reads (0, +1):
    taps (k0 + k1, k2).
    """
    k0, k1, k2 = k.unbind(-1)
    pair = (k0, k1 + k2) if parity == 0 else (k0 + k1, k2)
    return torch.stack(pair, dim=-1)


def subpixel_upconv_weight(weight: Tensor) -> Tensor:
    """(C_out, C_in, 3, 3) kernel of a conv after nearest x2 upsampling ->
    (4 C_out, C_in, 2, 2) kernel of the equivalent conv at low resolution (zero padding 1).

    Filter group ``g`` (rows g*C_out .. (g+1)*C_out - 1) gives output phase ``_PHASES[g]``: its
    (h+1, w+1) output, cropped to rows a..a+h-1 and columns b..b+w-1, is the upsampled conv's
    output at rows 2i+a, columns 2j+b.
    """
    if weight.dim() != 4 or weight.shape[-2:] != (3, 3):
        raise ValueError(f"expected a (C_out, C_in, 3, 3) kernel, got {tuple(weight.shape)}")
    groups = []
    for a, b in _PHASES:
        rows = _taps(weight.transpose(-1, -2), a).transpose(-1, -2)  # (C_out, C_in, 2, 3)
        groups.append(_taps(rows, b))  # (C_out, C_in, 2, 2)
    return torch.cat(groups, dim=0)


def interleave_phases(y: Tensor, out_channels: int) -> Tensor:
    """(B, 4 C, h+1, w+1) sub-pixel conv output -> (B, C, 2h, 2w): crop each phase, interleave.

    Written as stack + pixel shuffle so that it traces to ONNX (Slice, Concat, DepthToSpace).
    """
    h, w = y.shape[2] - 1, y.shape[3] - 1
    c = out_channels
    phases = [y[:, g * c:(g + 1) * c, a:a + h, b:b + w] for g, (a, b) in enumerate(_PHASES)]
    stacked = torch.stack(phases, dim=2).flatten(1, 2)  # (B, C*4, h, w), channel c*4 + 2a + b
    return F.pixel_shuffle(stacked, 2)


def _write_phases_elu(dst: Tensor, y: Tensor, out_channels: int) -> None:
    """Eager form of ``interleave_phases(elu(y))``: ELU on ``y`` (B, 4C, h+1, w+1) in place,
    then its four phases copied straight into ``dst`` (B, C, 2h, 2w), a channel slice of a
    concatenation buffer (no pixel-shuffle and concatenation passes). ELU on the contiguous
    tensor, not while copying into the strided phases: that is 5x slower at full resolution."""
    F.elu(y, inplace=True)
    b_, _, h2, w2 = dst.shape
    h, w, c = h2 // 2, w2 // 2, out_channels
    view = dst.view(b_, c, h, 2, w, 2)
    for g, (a, b) in enumerate(_PHASES):
        view[:, :, :, a, :, b].copy_(y[:, g * c:(g + 1) * c, a:a + h, b:b + w])


def _write_upsampled(dst: Tensor, src: Tensor) -> None:
    """Nearest x2 upsampling of ``src`` (B, C, h, w) written into ``dst`` (B, C, 2h, 2w)."""
    b_, c, h, w = src.shape
    view = dst.view(b_, c, h, 2, w, 2)
    for a, b in _PHASES:
        view[:, :, :, a, :, b].copy_(src)


class SubpixelUpconv(nn.Module):
    """ELU(conv3x3(nearest_x2(x))) computed at low resolution.

    ``phases(x)``: (B, C_in, h, w) -> (B, 4 C_out, h+1, w+1), the conv before ELU, to be cropped
    and interleaved; ``forward(x)``: (B, C_in, h, w) -> (B, C_out, 2h, 2w), equal to the original
    upconv's output (ELU included).
    Built from the original 3x3 conv (stride 1, padding 1); shares nothing with it.
    """

    def __init__(self, conv: nn.Conv2d) -> None:
        super().__init__()
        if conv.kernel_size != (3, 3) or conv.stride != (1, 1) or conv.padding != (1, 1) \
                or conv.dilation != (1, 1) or conv.groups != 1:
            raise ValueError("SubpixelUpconv needs a 3x3 conv with stride 1, padding 1, no dilation or groups")
        self.out_channels = conv.out_channels
        sub = nn.Conv2d(conv.in_channels, 4 * conv.out_channels, 2, padding=1, bias=conv.bias is not None,
                        device=conv.weight.device, dtype=conv.weight.dtype)
        with torch.no_grad():
            sub.weight.copy_(subpixel_upconv_weight(conv.weight.detach()))
            if conv.bias is not None and sub.bias is not None:
                sub.bias.copy_(conv.bias.detach().repeat(4))
        self.conv = PackedConv2d(sub)

    def phases(self, x: Tensor) -> Tensor:
        return self.conv(x)

    def forward(self, x: Tensor) -> Tensor:
        return interleave_phases(F.elu(self.conv(x)), self.out_channels)


class TapsHead(nn.Module):
    """A 3x3 conv with one output channel (a disparity head), done as a 1x1 conv to 9 channels
    (one per kernel tap, a dense matrix product) and 9 shifted sums. oneDNN runs a 3x3 conv
    with a single output channel at a few % of its dense speed; this does the same arithmetic.

    forward: (B, C, H, W) -> (B, 1, H, W), equal to the original conv (stride 1, padding 1).
    While tracing (see :func:`plain_ops`) it is the original conv.
    """

    def __init__(self, conv: nn.Conv2d) -> None:
        super().__init__()
        if conv.out_channels != 1 or conv.kernel_size != (3, 3) or conv.stride != (1, 1) \
                or conv.padding != (1, 1) or conv.dilation != (1, 1) or conv.groups != 1:
            raise ValueError("TapsHead needs a 3x3 conv to 1 channel with stride 1 and padding 1")
        self.conv = PackedConv2d(conv)
        c = conv.in_channels
        taps = nn.Conv2d(c, 9, 1, bias=False, device=conv.weight.device, dtype=conv.weight.dtype)
        with torch.no_grad():  # tap k = 3 * (dy + 1) + (dx + 1)
            taps.weight.copy_(conv.weight.detach()[0].permute(1, 2, 0).reshape(9, c, 1, 1))
        self.taps = PackedConv2d(taps)

    def forward(self, x: Tensor) -> Tensor:
        if not _onednn_ok(x):
            return self.conv(x)
        t = self.taps(x).contiguous()  # (B, 9, H, W), planes
        h, w = t.shape[2], t.shape[3]
        out = t[:, 4:5].clone()
        if self.conv.bias is not None:
            out.add_(self.conv.bias.reshape(1, 1, 1, 1))
        for k in range(9):
            dy, dx = k // 3 - 1, k % 3 - 1
            if k == 4:
                continue
            y0, y1, x0, x1 = max(0, -dy), h - max(0, dy), max(0, -dx), w - max(0, dx)
            if y1 > y0 and x1 > x0:  # out[y, x] += t_k[y + dy, x + dx] where that is inside
                out[:, :, y0:y1, x0:x1].add_(t[:, k:k + 1, y0 + dy:y1 + dy, x0 + dx:x1 + dx])
        return out


def fold_batchnorm(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> nn.Conv2d:
    """A conv equal to ``bn(conv(x))`` with ``bn`` in eval mode (its running statistics)."""
    scale = bn.weight.detach() / torch.sqrt(bn.running_var + bn.eps)
    fused = nn.Conv2d(conv.in_channels, conv.out_channels, conv.kernel_size, stride=conv.stride,
                      padding=conv.padding, dilation=conv.dilation, groups=conv.groups, bias=True,
                      device=conv.weight.device, dtype=conv.weight.dtype)
    with torch.no_grad():
        fused.weight.copy_(conv.weight.detach() * scale.reshape(-1, 1, 1, 1))
        bias = conv.bias.detach() if conv.bias is not None else torch.zeros_like(bn.running_mean)
        fused.bias.copy_((bias - bn.running_mean) * scale + bn.bias.detach())
    return fused


class _FastBasicBlock(nn.Module):
    """ResNet basic block with BatchNorm folded, ReLUs and the residual add fused into the convs."""

    def __init__(self, block: nn.Module) -> None:
        super().__init__()
        self.conv1 = PackedConv2d(fold_batchnorm(block.conv1, block.bn1), relu=True)
        self.conv2 = PackedConv2d(fold_batchnorm(block.conv2, block.bn2), relu=True)
        sc = block.shortcut
        self.shortcut: nn.Module = (PackedConv2d(fold_batchnorm(sc[0], sc[1])) if isinstance(sc, nn.Sequential)
                                    else nn.Identity())

    def forward(self, x: Tensor) -> Tensor:
        return self.conv2(self.conv1(x), self.shortcut(x))


class _FastResNet18(nn.Module):
    """ResNet18Encoder with BatchNorm folded; the same features."""

    def __init__(self, enc: ResNet18Encoder) -> None:
        super().__init__()
        self.conv1 = PackedConv2d(fold_batchnorm(enc.conv1, enc.bn1), relu=True)
        self.maxpool = copy.deepcopy(enc.maxpool)
        self.stages = nn.ModuleList(nn.Sequential(*[_FastBasicBlock(b) for b in stage]) for stage in enc.stages)

    def forward(self, x: Tensor) -> list[Tensor]:
        x = self.conv1(x)
        feats = [x]
        x = self.maxpool(x)
        for stage in self.stages:
            x = stage(x)
            feats.append(x)
        return feats


class _FastVGG(nn.Module):
    """VGGEncoder with pre-packed convs; the same features."""

    def __init__(self, enc: VGGEncoder) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(nn.ModuleList(PackedConv2d(layer[0]) for layer in block) for block in enc.blocks)

    def forward(self, x: Tensor) -> list[Tensor]:
        feats = []
        for block in self.blocks:
            for conv in block:
                x = F.elu(conv(x), inplace=True)
            feats.append(x)
        return feats


class FastDisparityDecoder(nn.Module):
    """A :class:`DisparityDecoder` with sub-pixel upconvs that returns only the full-resolution
    disparity's channel ``channel``: forward(feats) -> (B, 1, H, W), values in (0, max_disp).

    In eager mode each level's upconv phases (ELU applied on the way), skip feature and upsampled
    disparity are written straight into one channels-last buffer, the iconv's input (no separate
    ELU, upsample, pixel shuffle or concatenation passes); while tracing, compiling or exporting
    it uses plain ops (pixel shuffle, cat).
    """

    def __init__(self, dec: DisparityDecoder, channel: int = 0) -> None:
        super().__init__()
        if not (0 <= channel < dec.out_channels):
            raise ValueError(f"channel {channel} is not one of the decoder's {dec.out_channels}")
        self.levels = dec.levels
        self.depth = dec.depth
        self.max_disp = dec.max_disp
        self.upconvs = nn.ModuleList(SubpixelUpconv(u[0]) for u in dec.upconvs)
        self.iconvs = nn.ModuleList(PackedConv2d(i[0]) for i in dec.iconvs)
        heads: dict[str, nn.Module] = {}
        for key, head in dec.heads.items():
            if key == "0":  # only the returned channel
                one = nn.Conv2d(head.in_channels, 1, 3, padding=1, device=head.weight.device, dtype=head.weight.dtype)
                with torch.no_grad():
                    one.weight.copy_(head.weight[channel:channel + 1])
                    one.bias.copy_(head.bias[channel:channel + 1])
                head = one
            heads[key] = TapsHead(head) if head.out_channels == 1 else PackedConv2d(head)
        self.heads = nn.ModuleDict(heads)

    def _iconv_input(self, up: Tensor, c_up: int, skip: Tensor | None, disp: Tensor | None) -> Tensor:
        if _traceable():
            parts = [interleave_phases(F.elu(up), c_up)]
            if skip is not None:
                parts.append(skip)
            if disp is not None:
                parts.append(F.interpolate(disp, scale_factor=2.0, mode="nearest"))
            return torch.cat(parts, dim=1)
        b_, h, w = up.shape[0], 2 * (up.shape[2] - 1), 2 * (up.shape[3] - 1)
        c_skip = skip.shape[1] if skip is not None else 0
        c_disp = disp.shape[1] if disp is not None else 0
        buf = torch.empty((b_, c_up + c_skip + c_disp, h, w), dtype=up.dtype, device=up.device,
                          memory_format=torch.channels_last)
        _write_phases_elu(buf[:, :c_up], up, c_up)
        if skip is not None:
            buf[:, c_up:c_up + c_skip].copy_(skip)
        if disp is not None:
            _write_upsampled(buf[:, c_up + c_skip:], disp)
        return buf

    def forward(self, feats: list[Tensor]) -> Tensor:
        x = feats[-1]
        disp: Tensor | None = None
        for level, upconv, iconv in zip(self.levels, self.upconvs, self.iconvs):
            skip = feats[level - 1] if level >= 1 else None
            x = self._iconv_input(upconv.phases(x), upconv.out_channels, skip, disp)
            x = F.elu(iconv(x), inplace=True)
            if level in DISP_LEVELS:
                disp = self.max_disp * torch.sigmoid(self.heads[str(level)](x))
        assert disp is not None
        return disp


class FastInferenceNet(nn.Module):
    """forward: (B, 3, H, W) in [0, 1] -> (B, 1, H, W) disp_frac, as the InferenceNet it was
    made from; runs in channels-last memory and returns a contiguous (NCHW) tensor."""

    def __init__(self, encoder: nn.Module, decoder: FastDisparityDecoder, multiple: int) -> None:
        super().__init__()
        self.encoder = encoder
        self.decoder = decoder
        self.input_multiple = multiple

    def forward(self, left: Tensor) -> Tensor:
        check_image_input(left, self.input_multiple, "the fast inference graph")
        x = left.contiguous(memory_format=torch.channels_last)
        return self.decoder(self.encoder(x)).contiguous()


def fast_inference_net(net: nn.Module) -> FastInferenceNet:
    """The fast graph of an ``InferenceNet`` (its weights copied; ``net`` is left as it was).

    The result is in eval mode (BatchNorm folded with the running statistics) and channels-last.
    """

    if not isinstance(net, InferenceNet):
        raise TypeError(f"fast_inference_net needs an InferenceNet, got {type(net).__name__}")
    enc = net.encoder
    fast_enc: nn.Module
    if isinstance(enc, ResNet18Encoder):
        fast_enc = _FastResNet18(enc)
    elif isinstance(enc, VGGEncoder):
        fast_enc = _FastVGG(enc)
    else:
        raise TypeError(f"no fast graph for encoder {type(enc).__name__}")
    dec = FastDisparityDecoder(net.decoder, net.channel)
    param = next(net.parameters())
    fast = FastInferenceNet(fast_enc, dec, enc.input_multiple).eval()
    return fast.to(device=param.device, dtype=param.dtype, memory_format=torch.channels_last)


def compile_inference(module: nn.Module, example: Tensor) -> Callable[[Tensor], Tensor]:
    """``torch.compile`` (Inductor, freezing) of an inference module, built and checked on
    ``example`` (B, 3, H, W). Returns a callable for inputs of that shape (another shape
    compiles again). Call under ``torch.inference_mode()``. Raises :class:`CompileError` with
    one line when compilation fails."""
    import torch._inductor.config as inductor_config

    compiled = torch.compile(module, dynamic=False)
    try:
        with torch.inference_mode(), inductor_config.patch(freezing=True):
            out = compiled(example)
            ref = module(example)
    except Exception as exc:  # the compiler stack raises many kinds; one line for the user
        first = str(exc).strip().splitlines()[0][:200] if str(exc).strip() else type(exc).__name__
        raise CompileError(f"torch.compile failed ({first}); it needs a C++ compiler (gcc or clang) on PATH: "
                           "install one, or leave out the inductor backend") from exc
    diff = (out - ref).abs().max().item()
    if not diff <= 1e-4 * max(1.0, ref.abs().max().item()):
        raise CompileError(f"torch.compile output differs from eager by {diff:.2e}; leave out the inductor backend")
    log.info("compiled the inference graph for %s (max difference to eager %.1e)", tuple(example.shape), diff)
    return compiled
