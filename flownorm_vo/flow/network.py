"""The shrunken PWC-Net of FlowNorm (flownorm.md §5, reference.md §4.3 option A), pure torch.

Structure (PWC-Net, Sun et al. 2018): a feature-pyramid encoder shared by both images,
warping of image-2 features by the upsampled flow of the coarser level, a correlation cost
volume (radius 3 → 49 channels, mean over feature channels, LeakyReLU 0.1), DenseNet-style
flow decoders coarse to fine, an optional small dilated context network on the finest
decoder. Shrunk as the paper says: grey 1×240×320 input, no 1/64 level, five encoder
blocks with the first at stride 1 (levels 1..5 at strides 1, 2, 4, 8, 16), four decoders
at strides 16, 8, 4, 2, output at 1/2 resolution (120×160 for 240×320).

Convention: flow from image 1 (keyframe) to image 2 (new frame), ``p2 = p1 + F(p1)``,
(u, v) channel order. Network outputs are in PWC-Net units: pixels of the *network input*
divided by :data:`FLOW_SCALE` (= 20) at every level; the decoder at stride ``s`` (level l:
s = 2^(l−1)) warps image-2 features by ``flow · 20 / s`` feature-grid pixels.

Channel counts are ours (the paper gives none): chosen by measuring CPU time, see
docs/flow_network.md. Everything here is configuration through :class:`NetworkConfig`,
stored beside the weights so a checkpoint rebuilds its own layout.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from numba import njit
from torch import nn

__all__ = [
    "FLOW_SCALE",
    "FlowNet",
    "NetworkConfig",
    "compose",
    "correlation",
    "correlation_kernel",
    "count_flops",
    "sample_field",
    "warp",
]

FLOW_SCALE = 20.0  # PWC-Net: network flow = input-pixel flow / 20


@dataclass
class NetworkConfig:
    """Layout of the shrunken PWC-Net.

    input_size: (H, W) network input, divisible by 16 (the coarsest stride).
    encoder_channels: channels of encoder levels 1..5 (strides 1, 2, 4, 8, 16).
    encoder_convs: 3×3 convs per encoder level (first one strided except level 1).
    decoder_channels: dense conv widths of each decoder, per decoder level (5, 4, 3, 2).
    context_channels: widths of the dilated context net on level 2 (last entry must be 2);
        empty disables it. context_dilations: one dilation per context conv.
    radius: correlation radius (3 → 7×7 = 49 cost channels).
    half_warp: warp image-2 features by half the upsampled flow, as the decoder did before
        2026-12-17 (it took level l's stride for 2^l instead of 2^(l−1)); the weights
        trained then carry no such key and load with it on (``load_network``), so they run
        as trained. New layouts warp by the flow.
    """

    input_size: tuple[int, int] = (240, 320)
    encoder_channels: tuple[int, ...] = (8, 12, 24, 40, 64)
    encoder_convs: tuple[int, ...] = (1, 2, 2, 2, 2)
    decoder_channels: dict[int, tuple[int, ...]] = field(
        default_factory=lambda: {
            5: (48, 32, 24, 16),
            4: (32, 24, 16),
            3: (24, 16, 8),
            2: (8,),
        }
    )
    context_channels: tuple[int, ...] = ()
    context_dilations: tuple[int, ...] = ()
    radius: int = 3
    half_warp: bool = False

    def __post_init__(self) -> None:
        self.input_size = (int(self.input_size[0]), int(self.input_size[1]))
        self.encoder_channels = tuple(int(c) for c in self.encoder_channels)
        self.encoder_convs = tuple(int(c) for c in self.encoder_convs)
        self.decoder_channels = {
            int(k): tuple(int(c) for c in v) for k, v in self.decoder_channels.items()
        }
        self.context_channels = tuple(int(c) for c in self.context_channels)
        self.context_dilations = tuple(int(c) for c in self.context_dilations)
        h, w = self.input_size
        if h % 16 or w % 16 or h <= 0 or w <= 0:
            raise ValueError(f"input_size must be positive multiples of 16, got {self.input_size}")
        if len(self.encoder_channels) != 5 or len(self.encoder_convs) != 5:
            raise ValueError("encoder_channels and encoder_convs need 5 entries (levels 1..5)")
        if sorted(self.decoder_channels) != [2, 3, 4, 5]:
            raise ValueError("decoder_channels needs entries for levels 5, 4, 3, 2")
        if self.context_channels and (
            self.context_channels[-1] != 2
            or len(self.context_dilations) != len(self.context_channels)
        ):
            raise ValueError("context net: last width must be 2, one dilation per conv")
        if not 1 <= self.radius <= 6:
            raise ValueError(f"radius must be in 1..6, got {self.radius}")

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (YAML/JSON/torch.save safe)."""
        d = asdict(self)
        d["input_size"] = list(self.input_size)
        d["decoder_channels"] = {str(k): list(v) for k, v in self.decoder_channels.items()}
        for key in ("encoder_channels", "encoder_convs", "context_channels",
                    "context_dilations"):
            d[key] = list(d[key])
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> NetworkConfig:
        """Inverse of :meth:`to_dict` (unknown keys raise TypeError)."""
        d = dict(d)
        if "decoder_channels" in d:
            d["decoder_channels"] = {int(k): tuple(v) for k, v in d["decoder_channels"].items()}
        for key in ("input_size", "encoder_channels", "encoder_convs", "context_channels",
                    "context_dilations"):
            if key in d:
                d[key] = tuple(d[key])
        return cls(**d)


def _conv(cin: int, cout: int, stride: int = 1, dilation: int = 1, act: bool = True
          ) -> nn.Module:
    conv = nn.Conv2d(cin, cout, 3, stride=stride, padding=dilation, dilation=dilation)
    return nn.Sequential(conv, nn.LeakyReLU(0.1)) if act else conv


class _Correlation(torch.autograd.Function):
    """Raw cost volume Σ_c f1·f2(x+d) / C with a hand-written backward.

    Autograd through 49 slices of a padded tensor allocates and zero-fills a full
    gradient per slice; this backward accumulates into one padded buffer in place
    (measured: about half the training step time saved on CPU).
    """

    @staticmethod
    def forward(ctx: Any, f1: torch.Tensor, f2: torch.Tensor, radius: int) -> torch.Tensor:
        b, c, h, w = f1.shape
        k = 2 * radius + 1
        f2p = F.pad(f2, (radius, radius, radius, radius))
        out = f1.new_empty((b, k * k, h, w))
        for dy in range(k):
            for dx in range(k):
                torch.sum(f1 * f2p[:, :, dy:dy + h, dx:dx + w], 1, out=out[:, dy * k + dx])
        ctx.save_for_backward(f1, f2p)
        ctx.radius = radius
        return out.mul_(1.0 / c)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[Any, ...]:
        f1, f2p = ctx.saved_tensors
        r = ctx.radius
        _, c, h, w = f1.shape
        k = 2 * r + 1
        grad = grad * (1.0 / c)
        g1 = torch.zeros_like(f1)
        g2p = torch.zeros_like(f2p)
        for dy in range(k):
            for dx in range(k):
                gd = grad[:, dy * k + dx:dy * k + dx + 1]
                g1.addcmul_(gd, f2p[:, :, dy:dy + h, dx:dx + w])
                g2p[:, :, dy:dy + h, dx:dx + w].addcmul_(gd, f1)
        return g1, g2p[:, :, r:r + h, r:r + w], None


@njit(cache=True, nogil=True)
def correlation_kernel(f1: np.ndarray, f2p: np.ndarray, radius: int, out: np.ndarray) -> None:
    """Inference cost volume of one image pair, LeakyReLU(0.1) included; numba.

    f1: (C, H, W) float32 contiguous; f2p: (C, H+2r, W+2r) float32, f2 zero-padded by r;
    out: (K², H, W) float32, K = 2r+1, channel dy·K + dx (offsets dy − r, dx − r).
    The x loop is innermost over contiguous rows (vectorised, no temporaries): measured
    15x faster than the torch slice loop for 12 channels at 120×160, bit-identical.
    """
    c, h, w = f1.shape
    k = 2 * radius + 1
    acc = np.empty(w, np.float32)
    inv = np.float32(1.0 / c)
    slope = np.float32(0.1)
    for y in range(h):
        for dy in range(k):
            for dx in range(k):
                for x in range(w):
                    acc[x] = 0.0
                for ch in range(c):
                    for x in range(w):
                        acc[x] += f1[ch, y, x] * f2p[ch, y + dy, x + dx]
                d = dy * k + dx
                for x in range(w):
                    v = acc[x] * inv
                    out[d, y, x] = v if v >= 0 else slope * v


def correlation(f1: torch.Tensor, f2: torch.Tensor, radius: int) -> torch.Tensor:
    """Cost volume: mean over channels of f1(x)·f2(x + d) for d in [−r, r]², LeakyReLU(0.1).

    f1, f2: (B, C, H, W). Returns (B, (2r+1)², H, W); channel (dy + r)·(2r+1) + (dx + r)
    (PWC-Net order). Outside f2 counts as zero. Training: pure torch with a hand-written
    backward; inference on float32 CPU tensors: :func:`correlation_kernel` (numba).
    """
    if torch.is_grad_enabled() and (f1.requires_grad or f2.requires_grad):
        return F.leaky_relu(_Correlation.apply(f1, f2, radius), 0.1)
    b, c, h, w = f1.shape
    k = 2 * radius + 1
    f2p = F.pad(f2, (radius, radius, radius, radius))
    if f1.dtype == torch.float32 and f2.dtype == torch.float32 and f1.device.type == "cpu":
        a = f1.contiguous().numpy()
        p = f2p.contiguous().numpy()
        out_np = np.empty((b, k * k, h, w), np.float32)
        for i in range(b):
            correlation_kernel(a[i], p[i], radius, out_np[i])
        return torch.from_numpy(out_np)
    out = f1.new_empty((b, k * k, h, w))
    for dy in range(k):
        for dx in range(k):
            torch.sum(f1 * f2p[:, :, dy:dy + h, dx:dx + w], 1, out=out[:, dy * k + dx])
    return F.leaky_relu(out * (1.0 / c), 0.1)


def _grid(feat: torch.Tensor, flow_px: torch.Tensor) -> torch.Tensor:
    """grid_sample grid (align_corners=True) of the positions x + flow(x)."""
    _, _, h, w = feat.shape
    ys = torch.arange(h, dtype=feat.dtype, device=feat.device).view(1, h, 1)
    xs = torch.arange(w, dtype=feat.dtype, device=feat.device).view(1, 1, w)
    gx = (xs + flow_px[:, 0]) * (2.0 / max(w - 1, 1)) - 1.0
    gy = (ys + flow_px[:, 1]) * (2.0 / max(h - 1, 1)) - 1.0
    return torch.stack((gx, gy), dim=3)


def sample_field(field: torch.Tensor, flow_px: torch.Tensor) -> torch.Tensor:
    """``field`` (B,C,H,W) sampled at x + flow(x) (B,2,H,W, grid pixels), bilinear, border
    extension: a flow field is continued, not zeroed, outside its grid."""
    return F.grid_sample(field, _grid(field, flow_px), mode="bilinear",
                         padding_mode="border", align_corners=True)


def compose(residual: torch.Tensor, start: torch.Tensor, scale: float) -> torch.Tensor:
    """``F(p) = r(p) + S(p + r(p))``: the flow of a residual ``r`` found after the target was
    warped back by the start flow ``S`` (the composition of flow/prior.py and flow/dis.py).

    residual, start: (B,2,H,W) in the same units; ``scale`` turns them into grid pixels
    (FLOW_SCALE / stride for network units, 1 for pixels).
    """
    return residual + sample_field(start, residual * scale)


def warp(feat: torch.Tensor, flow_px: torch.Tensor) -> torch.Tensor:
    """Backward-warp ``feat`` (B,C,H,W) by ``flow_px`` (B,2,H,W) in feature-grid pixels.

    out(x) = feat(x + flow(x)), bilinear; samples that touch the outside (PWC-Net's
    validity mask < 0.9999) are zeroed.
    """
    b, _, h, w = feat.shape
    grid = _grid(feat, flow_px)
    ones = feat.new_ones((b, 1, h, w))
    sampled = F.grid_sample(torch.cat((feat, ones), 1), grid, mode="bilinear",
                            padding_mode="zeros", align_corners=True)
    mask = (sampled[:, -1:] > 0.9999).to(feat.dtype)
    return sampled[:, :-1] * mask


class _Decoder(nn.Module):
    """Dense flow decoder: each conv's output is concatenated to its input; then a
    3×3 flow predictor. Returns (flow (B,2,H,W), dense features)."""

    def __init__(self, cin: int, widths: tuple[int, ...]) -> None:
        super().__init__()
        self.convs = nn.ModuleList()
        c = cin
        for wd in widths:
            self.convs.append(_conv(c, wd))
            c += wd
        self.out_channels = c
        self.predict = _conv(c, 2, act=False)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        for conv in self.convs:
            x = torch.cat((conv(x), x), 1)
        return self.predict(x), x


class FlowNet(nn.Module):
    """Shrunken PWC-Net; see the module docstring for the layout and units.

    ``encode(x)`` → list of encoder features for levels 2..5 (level 1 only feeds level 2);
    ``decode(feats1, feats2)`` → list of flows at levels 5, 4, 3, 2 (coarse→fine, the last
    one refined by the context net), each (B, 2, H/s, W/s) in input pixels / 20.
    Input x: (B, 1, H, W) normalised grey (see ``network_source.preprocess``).
    """

    def __init__(self, config: NetworkConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or NetworkConfig()
        enc = []
        cin = 1
        for lvl, (c, n) in enumerate(zip(cfg.encoder_channels, cfg.encoder_convs), start=1):
            layers = [_conv(cin, c, stride=1 if lvl == 1 else 2)]
            layers += [_conv(c, c) for _ in range(n - 1)]
            enc.append(nn.Sequential(*layers))
            cin = c
        self.encoder = nn.ModuleList(enc)
        ncorr = (2 * cfg.radius + 1) ** 2
        self.decoders = nn.ModuleDict()
        self.upflow = nn.ModuleDict()
        self.upfeat = nn.ModuleDict()
        for lvl in (5, 4, 3, 2):
            cin = ncorr if lvl == 5 else ncorr + cfg.encoder_channels[lvl - 1] + 4
            dec = _Decoder(cin, cfg.decoder_channels[lvl])
            self.decoders[str(lvl)] = dec
            if lvl > 2:
                self.upflow[str(lvl)] = nn.ConvTranspose2d(2, 2, 4, 2, 1)
                self.upfeat[str(lvl)] = nn.ConvTranspose2d(dec.out_channels, 2, 4, 2, 1)
        self.context: nn.Module | None = None
        if cfg.context_channels:
            layers = []
            c = self.decoders["2"].out_channels
            last = len(cfg.context_channels) - 1
            for i, (wd, dil) in enumerate(zip(cfg.context_channels, cfg.context_dilations)):
                layers.append(_conv(c, wd, dilation=dil, act=i != last))
                c = wd
            self.context = nn.Sequential(*layers)
        self._init_weights()

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
                nn.init.kaiming_normal_(m.weight, a=0.1, nonlinearity="leaky_relu")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
        # small initial flow predictions: training starts near zero flow
        for dec in self.decoders.values():
            nn.init.normal_(dec.predict.weight, std=1e-3)

    def encode(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Encoder features of levels 2..5 for a (B, 1, H, W) normalised grey batch."""
        h, w = x.shape[-2:]
        if h % 16 or w % 16:
            raise ValueError(f"network input must be a multiple of 16, got {h}x{w}")
        feats = []
        for lvl, block in enumerate(self.encoder, start=1):
            x = block(x)
            if lvl >= 2:
                feats.append(x)
        return feats

    def decode(self, feats1: list[torch.Tensor], feats2: list[torch.Tensor],
               start: torch.Tensor | None = None) -> list[torch.Tensor]:
        """Flows image 1 → image 2 at levels 5, 4, 3, 2 (input pixels / 20).

        ``start`` (B, 2, H/2, W/2): a start flow on the level-2 grid in the same units
        (the motion prior). Image-2 features of every level are then warped back by it
        once, the decoders find the residual ``r`` and each level returns the composition
        ``r(p) + S(p + r(p))`` (:func:`compose`); image 2 is still encoded once. None: from
        zero flow (the same as a zero start, without the warps).
        """
        cfg = self.config
        r = cfg.radius
        flows: list[torch.Tensor] = []
        flow = feat = None
        dense = None
        for lvl in (5, 4, 3, 2):
            f1, f2 = feats1[lvl - 2], feats2[lvl - 2]
            stride = 2 ** (lvl - 1)  # level l has stride 2^(l-1): level 2 is 1/2
            start_l = None
            if start is not None:
                start_l = start if lvl == 2 else F.avg_pool2d(start, 2 ** (lvl - 2))
                f2 = warp(f2, start_l * (FLOW_SCALE / stride))
            if flow is None:
                x = correlation(f1, f2, r)
            else:
                f2w = warp(f2, flow * (FLOW_SCALE / (2 * stride if cfg.half_warp else stride)))
                x = torch.cat((correlation(f1, f2w, r), f1, flow, feat), 1)
            pred, dense = self.decoders[str(lvl)](x)
            if flow is not None:
                pred = pred + flow  # residual refinement of the upsampled flow
            if lvl == 2 and self.context is not None:
                pred = pred + self.context(dense)
            flows.append(pred if start_l is None
                         else compose(pred, start_l, FLOW_SCALE / stride))
            if lvl > 2:
                flow = self.upflow[str(lvl)](pred)
                feat = self.upfeat[str(lvl)](dense)
        return flows

    def forward(self, x1: torch.Tensor, x2: torch.Tensor, start: torch.Tensor | None = None
                ) -> list[torch.Tensor]:
        """Flows image 1 → image 2 at levels 5..2 (from ``start``, see :meth:`decode`); both
        images encoded in one batch."""
        feats = self.encode(torch.cat((x1, x2), 0))
        b = x1.shape[0]
        return self.decode([f[:b] for f in feats], [f[b:] for f in feats], start)


def count_flops(model: FlowNet) -> dict[str, float]:
    """Multiply-add FLOPs (×2) of one encoder pass and one decoder pass at input_size.

    Counts convolutions, transposed convolutions and the correlation (one multiply-add
    per channel per displacement); ignores activations, concatenations and warping.
    Returns {"encoder": flops, "decoder": flops, "params": parameter count}.
    """
    cfg = model.config
    h, w = cfg.input_size
    totals = {"encoder": 0.0, "decoder": 0.0}
    current = ["encoder"]

    def hook(mod: nn.Module, inp: tuple[torch.Tensor, ...], out: torch.Tensor) -> None:
        k = mod.weight.shape[2] * mod.weight.shape[3]
        if isinstance(mod, nn.ConvTranspose2d):
            macs = inp[0].numel() * mod.out_channels * k
        else:
            macs = out.numel() * mod.in_channels * k
        totals[current[0]] += 2.0 * macs

    handles = [m.register_forward_hook(hook) for m in model.modules()
               if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d))]
    try:
        with torch.inference_mode():
            x = torch.zeros((1, 1, h, w))
            f = model.encode(x)
            current[0] = "decoder"
            model.decode(f, f)
    finally:
        for hd in handles:
            hd.remove()
    ncorr = (2 * cfg.radius + 1) ** 2
    for lvl in (5, 4, 3, 2):
        s = 2 ** (lvl - 1)
        totals["decoder"] += 2.0 * ncorr * cfg.encoder_channels[lvl - 1] * (h // s) * (w // s)
    totals["params"] = float(sum(p.numel() for p in model.parameters()))
    return totals
