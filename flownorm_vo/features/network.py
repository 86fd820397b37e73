"""Learned feature pyramid for feature-metric alignment (docs/featuremetric.md, "Learned
features").

A small U-Net: a 4-level encoder (stride 1, 2, 4, 8) and a top-down decoder that emits a
C-channel map at every level. The geometry follows the image pyramid's DSO convention
(coarse pixel i sits at the centre of its 2^l block, ``level_intrinsics``): downsampling is
a 4×4 stride-2 convolution with padding 1 (output i covers inputs 2i−1..2i+2, centred on
2i+0.5) and upsampling is bilinear with ``align_corners=False`` (fine x ↔ coarse
(x+0.5)/2−0.5), so no level is shifted against the next.

``LearnedFeatures`` loads the shipped ``weights/features.pt`` (+ ``card.json``) and runs the
network in torch without gradients; ``extract`` returns the channels-last float32 levels of
:class:`~flownorm_vo.features.base.FeatureExtractor`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from flownorm_vo.checkpoints import load_weights
from flownorm_vo.errors import InputError
from flownorm_vo.features.base import FeatureExtractor

__all__ = [
    "DEFAULT_WEIGHTS",
    "FeatureNet",
    "FeatureNetConfig",
    "LearnedFeatures",
    "load_feature_net",
    "normalise_image",
]

DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "features.pt"
_SUGGESTION = ("run `python -m flownorm_vo.features.train configs/train_features.yaml` "
               "or use intensity alignment")
N_LEVELS = 4


@dataclass
class FeatureNetConfig:
    """Channel layout of :class:`FeatureNet` (stored beside the weights)."""

    channels: int = 8                               # C, output channels of every level
    encoder: tuple[int, ...] = (8, 16, 32, 48)      # encoder = decoder width of levels 0..3

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form (lists) for checkpoints and the card."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FeatureNetConfig:
        """Inverse of :meth:`to_dict`; unknown keys are an error."""
        names = {f.name for f in fields(cls)}
        bad = set(d) - names
        if bad:
            raise ValueError(f"unknown FeatureNetConfig keys {sorted(bad)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def normalise_image(x: torch.Tensor) -> torch.Tensor:
    """Per-image zero mean, unit std of (B, 1, H, W) 0..255 images (exposure invariance)."""
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    std = x.std(dim=(1, 2, 3), keepdim=True)
    return (x - mean) / (std + 1.0)


def _conv(cin: int, cout: int) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 3, padding=1)


class FeatureNet(nn.Module):
    """Image (B, 1, H, W) 0..255 → [(B, C, H>>l, W>>l) for l = 0..3]; H, W divisible by 8.

    Encoder: level 0 one 3×3 conv; levels 1..3 a 4×4 stride-2 conv and a 3×3 conv.
    Decoder (top-down, FPN-like): y_3 = conv(e_3); y_l = conv(e_l + up(proj(y_{l+1}))),
    the projection a 1×1 conv at the coarse level (cheap) and the fusion an addition (no
    concatenation at full resolution); a 1×1 linear head maps y_l to the C output channels.
    """

    def __init__(self, config: FeatureNetConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or FeatureNetConfig()
        e, c = cfg.encoder, cfg.channels
        if len(e) != N_LEVELS:
            raise ValueError(f"encoder needs {N_LEVELS} widths")
        self.act = nn.LeakyReLU(0.1)
        self.enc = nn.ModuleList([nn.Sequential(_conv(1, e[0]), self.act)])
        for lvl in range(1, N_LEVELS):
            self.enc.append(nn.Sequential(
                nn.Conv2d(e[lvl - 1], e[lvl], 4, stride=2, padding=1), self.act,
                _conv(e[lvl], e[lvl]), self.act))
        self.dec = nn.ModuleList([_conv(e[lvl], e[lvl]) for lvl in range(N_LEVELS)])
        self.proj = nn.ModuleList([nn.Conv2d(e[lvl + 1], e[lvl], 1)
                                   for lvl in range(N_LEVELS - 1)])
        self.head = nn.ModuleList([nn.Conv2d(e[lvl], c, 1) for lvl in range(N_LEVELS)])

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        """Feature maps of levels 0..3 (finest first)."""
        h, w = image.shape[-2:]
        if h % 8 or w % 8:
            raise ValueError(f"FeatureNet needs H and W divisible by 8, got {h}×{w}")
        x = normalise_image(image)
        skips = []
        for block in self.enc:
            x = block(x)
            skips.append(x)
        outs: list[torch.Tensor] = [image] * N_LEVELS
        y = self.act(self.dec[-1](skips[-1]))
        outs[-1] = self.head[-1](y)
        for lvl in range(N_LEVELS - 2, -1, -1):
            up = F.interpolate(self.proj[lvl](y), scale_factor=2.0, mode="bilinear",
                               align_corners=False)
            y = self.act(self.dec[lvl](skips[lvl] + up))
            outs[lvl] = self.head[lvl](y)
        return outs

    @torch.no_grad()
    def fold_scale(self, scales: list[float]) -> None:
        """Multiply level l's output by ``scales[l]``, folded into its head (a per-level
        global scale leaves that level's Gauss-Newton steps unchanged)."""
        for head, scale in zip(self.head, scales, strict=True):
            head.weight.mul_(scale)
            head.bias.mul_(scale)


def _bad(path: Path, problem: str) -> InputError:
    return InputError(path, f"{problem}; {_SUGGESTION}")


def load_feature_net(path: str | Path) -> tuple[FeatureNet, dict[str, Any]]:
    """Model (eval mode, float32) and card from ``features.pt`` (+ ``card.json`` beside it).

    A missing, corrupt or mismatching file raises InputError naming the file.
    """
    return load_weights(Path(path), lambda d: FeatureNet(FeatureNetConfig.from_dict(d)),
                        "feature network", _bad)


class LearnedFeatures(FeatureExtractor):
    """The learned C-channel feature pyramid (levels 0..3 from one network pass).

    weights: path of ``features.pt`` (default: the shipped one), or pass ``model``.
    threads: torch intra-op threads set on each call (None leaves torch's setting).
    """

    name = "learned"

    def __init__(self, weights: str | Path | None = DEFAULT_WEIGHTS,
                 model: FeatureNet | None = None, threads: int | None = 1) -> None:
        if model is None:
            if weights is None:
                raise ValueError("give weights or model")
            model, self.card = load_feature_net(weights)
        else:
            self.card = {}
        # channels-last: ~30 % faster oneDNN convolutions and the (H, W, C) output is a view
        self.model = model.eval().to(memory_format=torch.channels_last)
        self.channels = model.config.channels
        self.threads = threads

    def extract(self, image: np.ndarray, n_levels: int) -> list[np.ndarray]:
        """Levels 0..n_levels-1 (n_levels ≤ 4) of ``image`` (H, W) float32 0..255."""
        img = np.asarray(image, dtype=np.float32)
        if img.ndim != 2:
            raise ValueError(f"expected an (H, W) image, got {img.shape}")
        if not 1 <= n_levels <= N_LEVELS:
            raise ValueError(f"n_levels must be in 1..{N_LEVELS}, got {n_levels}")
        if img.shape[0] % 8 or img.shape[1] % 8:
            raise ValueError(f"image size {img.shape} must be divisible by 8")
        if self.threads is not None and torch.get_num_threads() != self.threads:
            torch.set_num_threads(self.threads)
        x = torch.from_numpy(np.ascontiguousarray(img))[None, None]  # 1 channel: NCHW = NHWC
        with torch.inference_mode():
            outs = self.model(x)
        return [np.ascontiguousarray(o[0].permute(1, 2, 0).numpy(), dtype=np.float32)
                for o in outs[:n_levels]]
