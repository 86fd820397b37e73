"""The shrunken PWC-Net as a flow source: preprocessing, weights, split encode/decode.

``encode(image)`` runs the encoder once per frame (the FlowWorker caches keyframe
features); ``decode(host_features, target_features)`` runs the decoder and returns a
:class:`FlowField` host → target on the network's output grid (120×160 for the 240×320
input), vectors in pixels of that grid, σ from the weights card in the same pixels.
With ``output="image"`` the field is resized to the caller's image size instead (vectors
and σ scaled with it). Weights are read from a local path only, never downloaded.

Convention: host = image 1 = keyframe, target = image 2 = new frame; ``p° = p + F(p)``.
"""

from __future__ import annotations

import contextlib
import copy
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from flownorm_vo.checkpoints import load_weights
from flownorm_vo.errors import InputError
from flownorm_vo.flow.base import FlowField, resize_flow
from flownorm_vo.flow.dis import search_starts, to_uint8
from flownorm_vo.flow.network import FLOW_SCALE, FlowNet, NetworkConfig
from flownorm_vo.flow.prior import MotionPrior

__all__ = [
    "DEFAULT_WEIGHTS",
    "NetworkFeatures",
    "NetworkFlowSource",
    "load_network",
    "normalise_batch",
    "postprocess_flow",
    "preprocess",
]

DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "flownet.pt"
_SUGGESTION = "run `flownorm-vo train-flow configs/train_flow.yaml` or use --flow dis"


def normalise_batch(x: torch.Tensor) -> torch.Tensor:
    """Per-image zero mean, unit std: (B, 1, H, W) grey 0..255 → network input.

    Per-image statistics make the input independent of exposure and gain.
    """
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    std = x.std(dim=(1, 2, 3), keepdim=True)
    return (x - mean) / (std + 1.0)


def preprocess(image: np.ndarray, input_size: tuple[int, int] = (240, 320)) -> torch.Tensor:
    """Caller image → network input (1, 1, H, W) float32: grey, resized, normalised.

    image: (H0, W0) grey or (H0, W0, 3) RGB, any real dtype on the 0..255 scale
    (irradiance floats welcome). input_size = (H, W). Area averaging when shrinking,
    bilinear otherwise (OpenCV pixel-centre convention, like ``resize_flow``).
    """
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] in (3, 4):
        img = img[..., :3].astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)
    if img.ndim != 2 or min(img.shape) < 2:
        raise ValueError(f"expected an (H, W) or (H, W, 3) image, got {np.shape(image)}")
    img = np.nan_to_num(img.astype(np.float32, copy=False), nan=0.0)
    h, w = input_size
    if img.shape != (h, w):
        interp = cv2.INTER_AREA if (img.shape[0] > h and img.shape[1] > w) else cv2.INTER_LINEAR
        img = cv2.resize(img, (w, h), interpolation=interp)
    return normalise_batch(torch.from_numpy(np.ascontiguousarray(img))[None, None])


def postprocess_flow(net_flow: torch.Tensor, input_size: tuple[int, int],
                     out_size: tuple[int, int] | None = None) -> np.ndarray:
    """Network output (1, 2, h, w) in input px / 20 → (H', W', 2) float32 flow.

    out_size = (W', H') of the wanted grid; None keeps the output grid (h, w). Vectors
    are in pixels of the returned grid: u scaled by W'/W_in, v by H'/H_in overall.
    """
    h_in, w_in = input_size
    f = net_flow[0].detach().float().numpy().transpose(1, 2, 0) * FLOW_SCALE  # input px
    hf, wf = f.shape[:2]
    f[..., 0] *= wf / w_in
    f[..., 1] *= hf / h_in  # now in output-grid px
    f = np.ascontiguousarray(f, dtype=np.float32)
    if out_size is None:
        return f
    return resize_flow(f, int(out_size[0]), int(out_size[1]))


@dataclass
class NetworkFeatures:
    """Encoder output of one frame: features of levels 2..5, the caller's image size and
    the frame as 8-bit grey on the output grid (for the warp error of the start search)."""

    levels: list[torch.Tensor]
    image_size: tuple[int, int]  # (W0, H0) of the caller's image
    grey: np.ndarray  # (H_in/2, W_in/2) uint8


def bf16_supported() -> bool:
    """True when oneDNN has native bf16 convolutions on this CPU (AVX512-BF16 / AMX)."""
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def _bad(path: Path, problem: str) -> InputError:
    return InputError(path, f"{problem}; {_SUGGESTION}")


def load_network(path: str | Path) -> tuple[FlowNet, dict[str, Any]]:
    """Model and card from a weights file (``flownet.pt`` + ``card.json`` beside it).

    A missing or unreadable file, or a state dict that does not fit its layout, raises
    InputError naming the file and how to get weights. The card's σ is required.
    """
    p = Path(path)
    # layouts saved before half_warp existed were trained with it (NetworkConfig)
    model, card = load_weights(p, lambda d: FlowNet(NetworkConfig.from_dict(
        {"half_warp": True, **d})), "flow network", _bad)
    if "sigma" not in card:
        raise _bad(p, "weights carry no σ (card.json 'sigma' missing)")
    return model, card


class NetworkFlowSource:
    """Flow source backed by the shrunken PWC-Net.

    weights: path of ``flownet.pt`` (default: the shipped one); or pass ``model`` and
    ``sigma`` directly (tests, freshly trained models).
    threads: torch intra-op threads for inference (set on first use; 1 keeps the
        tracker's core free). output: "native" (output grid) or "image" (caller size).
    precision: "fp32", "bf16" (convolutions under CPU bf16 autocast; the correlation,
        warping and flow stay fp32) or "auto" (bf16 where oneDNN supports it natively).
        Measured on this machine's AMX CPU: decoder 35 → 27 ms, mean flow change
        0.05 px (docs/flow_network.md); σ is measured with the same setting.
    use_prior: whether ``decode`` uses a motion prior it is given; None: for loaded weights
        the card's ``trained_with_prior`` (absent: False — the 2026-12-14 weights never saw
        a start and get worse from one, docs/flow_network.md), for a given model True.
    shift_search, search_above, min_response, zero_fallback: with a motion prior, what
        replaces DIS's search (:func:`~flownorm_vo.flow.dis.search_starts`, the same code):
        when the flow from the prior leaves a warp error above ``search_above`` (grey
        levels on the output grid), the prior moved by the phase-correlation shift and
        then zero flow are tried, and the lowest warp error wins.
    """

    def __init__(self, weights: str | Path | None = DEFAULT_WEIGHTS, threads: int = 1,
                 output: str = "native", model: FlowNet | None = None,
                 sigma: float | None = None, name: str = "network",
                 precision: str = "auto", use_prior: bool | None = None,
                 shift_search: bool = True,
                 search_above: float = 6.0, min_response: float = 0.05,
                 zero_fallback: bool = True) -> None:
        if output not in ("native", "image"):
            raise ValueError(f"output must be 'native' or 'image', got {output!r}")
        if precision not in ("auto", "fp32", "bf16"):
            raise ValueError(f"precision must be 'auto', 'fp32' or 'bf16', got {precision!r}")
        self.precision = ("bf16" if bf16_supported() else "fp32") if precision == "auto" \
            else precision
        loaded = model is None
        if model is None:
            if weights is None:
                raise ValueError("give weights or model")
            model, card = load_network(weights)
            sigma = float(card["sigma"]) if sigma is None else sigma
            self.card = card
        else:
            self.card = {}
        if use_prior is None:  # loaded weights: their card says; a given model: yes
            use_prior = bool(self.card.get("trained_with_prior", False)) if loaded else True
        self.use_prior = bool(use_prior)
        if sigma is None or not sigma > 0:
            raise ValueError(f"sigma must be > 0, got {sigma}")
        self.model = model.eval()
        # bf16: a bf16 copy of the weights, so autocast does not recast them every call
        self._infer = (copy.deepcopy(self.model).to(torch.bfloat16)
                       if self.precision == "bf16" else self.model)
        self.sigma = float(sigma)
        self.name = name
        self.output = output
        self.threads = int(threads)
        self.input_size = model.config.input_size
        self.shift_search = bool(shift_search)
        self.search_above = float(search_above)
        self.min_response = float(min_response)
        self.zero_fallback = bool(zero_fallback)
        self._lock = threading.Lock()
        self._hann: np.ndarray | None = None

    def _setup_threads(self) -> None:
        if self.threads > 0 and torch.get_num_threads() != self.threads:
            torch.set_num_threads(self.threads)

    def _autocast(self) -> contextlib.AbstractContextManager[Any]:
        if self.precision == "bf16":
            return torch.autocast("cpu", dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def encode(self, image: np.ndarray) -> NetworkFeatures:
        """Encoder features of one frame ((H0, W0) float irradiance 0..255)."""
        x = preprocess(image, self.input_size)
        self._setup_threads()
        with self._lock, torch.inference_mode(), self._autocast():
            levels = [f.float() for f in self._infer.encode(x)]
        h, w = self.input_size
        img = np.asarray(image, np.float32)
        if img.ndim == 3:
            img = img[..., :3] @ np.array([0.299, 0.587, 0.114], np.float32)
        grey = to_uint8(cv2.resize(img, (w // 2, h // 2), interpolation=cv2.INTER_AREA))
        return NetworkFeatures(levels, (int(np.shape(image)[1]), int(np.shape(image)[0])), grey)

    def _flow_from(self, host: NetworkFeatures, target: NetworkFeatures,
                   start: np.ndarray | None) -> np.ndarray:
        """Output-grid flow (h, w, 2) float32 px from ``start`` (same grid; None: zero)."""
        h_in, w_in = self.input_size
        st = None
        if start is not None:
            hf, wf = start.shape[:2]
            st = torch.from_numpy(np.ascontiguousarray(start.transpose(2, 0, 1)))[None].clone()
            st[:, 0] *= w_in / wf / FLOW_SCALE  # grid px → input px / 20
            st[:, 1] *= h_in / hf / FLOW_SCALE
        with self._lock, torch.inference_mode(), self._autocast():
            net_flow = self._infer.decode(host.levels, target.levels, st)[-1].float()
        return postprocess_flow(net_flow, self.input_size)

    def decode(self, host: NetworkFeatures, target: NetworkFeatures,
               prior: MotionPrior | None = None) -> FlowField:
        """Flow host → target from cached features (σ in the returned grid's pixels).

        With a ``prior`` the decoder starts from the prior flow (target features warped
        back by it, the residual composed as in flow/prior.py); with ``shift_search`` a
        poor warp error also tries the prior moved by the image shift and zero flow
        (:func:`~flownorm_vo.flow.dis.search_starts`).
        """
        if host.image_size != target.image_size:
            raise ValueError(f"host and target sizes differ: {host.image_size} vs "
                             f"{target.image_size}")
        self._setup_threads()
        hg, wg = host.grey.shape
        start = None if prior is None or not self.use_prior else prior.on_grid(wg, hg)
        flow = self._flow_from(host, target, start)
        if self.shift_search and start is not None:
            flow = search_starts(host.grey, target.grey, start,
                                 lambda st: self._flow_from(host, target, st), flow,
                                 self.search_above, self.min_response, self.zero_fallback,
                                 self._window(wg, hg))
        field = FlowField(flow=flow, sigma=self.sigma, source=self.name)
        if self.output == "image":
            field = field.resized(*host.image_size)
        return field

    def _window(self, w: int, h: int) -> np.ndarray:
        if self._hann is None or self._hann.shape != (h, w):
            self._hann = cv2.createHanningWindow((w, h), cv2.CV_32F)
        return self._hann

    def predict(self, host_image: np.ndarray, target_image: np.ndarray,
                prior: MotionPrior | None = None) -> FlowField:
        """Flow host → target (two encoder passes + decoder)."""
        return self.decode(self.encode(host_image), self.encode(target_image), prior)
