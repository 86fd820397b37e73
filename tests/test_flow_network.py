"""Tests of the shrunken PWC-Net, its flow source and its training loss (no weights needed)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from flownorm_vo.errors import InputError
from flownorm_vo.flow import network_reference
from flownorm_vo.flow.base import FlowField
from flownorm_vo.flow.network import (
    FLOW_SCALE,
    FlowNet,
    NetworkConfig,
    correlation,
    count_flops,
    warp,
)
from flownorm_vo.flow.network_source import (
    DEFAULT_WEIGHTS,
    NetworkFlowSource,
    load_network,
    postprocess_flow,
    preprocess,
)
from flownorm_vo.flow.train import downsample_flow, multiscale_loss

SMALL = NetworkConfig(input_size=(64, 96))


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def _textured(rng: np.random.Generator, h: int, w: int) -> np.ndarray:
    """Smooth random texture, 0..255 float32 (blurred noise: has gradients at all scales)."""
    import cv2

    img = rng.uniform(0, 255, (h, w)).astype(np.float32)
    return cv2.GaussianBlur(img, (0, 0), 1.5) * 2.0 - 127.0


def test_correlation_matches_reference_forward_and_gradient() -> None:
    g = torch.Generator().manual_seed(0)
    f1 = torch.randn(2, 3, 6, 7, generator=g, dtype=torch.float64, requires_grad=True)
    f2 = torch.randn(2, 3, 6, 7, generator=g, dtype=torch.float64, requires_grad=True)
    out = correlation(f1, f2, 3)
    ref = network_reference.correlation(f1, f2, 3)
    assert out.shape == (2, 49, 6, 7)
    torch.testing.assert_close(out, ref)
    w = torch.randn(out.shape, generator=g, dtype=torch.float64)
    ga = torch.autograd.grad((out * w).sum(), (f1, f2))
    gb = torch.autograd.grad((network_reference.correlation(f1, f2, 3) * w).sum(), (f1, f2))
    for a, b in zip(ga, gb):
        torch.testing.assert_close(a, b)


def test_correlation_numba_kernel_matches_reference() -> None:
    g = torch.Generator().manual_seed(7)
    f1 = torch.randn(2, 5, 9, 11, generator=g)
    f2 = torch.randn(2, 5, 9, 11, generator=g)
    with torch.inference_mode():  # float32 CPU, no grad: the numba kernel path
        out = correlation(f1, f2, 3)
    torch.testing.assert_close(out, network_reference.correlation(f1, f2, 3), atol=1e-6, rtol=1e-5)
    with torch.inference_mode():  # other dtypes: the torch loop
        out64 = correlation(f1.double(), f2.double(), 2)
    torch.testing.assert_close(out64, network_reference.correlation(f1.double(), f2.double(), 2))


def test_correlation_peak_at_true_shift() -> None:
    g = torch.Generator().manual_seed(1)
    f1 = torch.randn(1, 8, 12, 12, generator=g)
    f2 = torch.roll(f1, shifts=(1, -2), dims=(2, 3))  # f2(x + d) = f1(x) for d = (dx=-2, dy=1)
    with torch.inference_mode():
        cv = correlation(f1, f2, 3)
    best = cv[0, :, 4:8, 4:8].mean((1, 2)).argmax().item()
    assert best == (1 + 3) * 7 + (-2 + 3)


def test_warp_zero_flow_is_identity_and_integer_shift_moves() -> None:
    g = torch.Generator().manual_seed(2)
    feat = torch.randn(1, 3, 8, 10, generator=g)
    zero = torch.zeros(1, 2, 8, 10)
    torch.testing.assert_close(warp(feat, zero), feat)
    shift = torch.zeros(1, 2, 8, 10)
    shift[:, 0] = 2.0  # sample at x + 2
    out = warp(feat, shift)
    torch.testing.assert_close(out[..., :-2], feat[..., 2:])
    assert torch.all(out[..., -2:] == 0)  # outside samples masked


def test_network_output_shapes_and_levels() -> None:
    model = FlowNet(SMALL).eval()
    x = torch.randn(2, 1, 64, 96)
    with torch.inference_mode():
        flows = model(x, x)
    assert [tuple(f.shape) for f in flows] == [(2, 2, 4, 6), (2, 2, 8, 12), (2, 2, 16, 24),
                                               (2, 2, 32, 48)]
    with pytest.raises(ValueError, match="multiple of 16"):
        model.encode(torch.zeros(1, 1, 60, 96))


def test_network_config_round_trip_and_flops() -> None:
    cfg = NetworkConfig(context_channels=(8, 2), context_dilations=(2, 1))
    assert NetworkConfig.from_dict(cfg.to_dict()) == cfg
    model = FlowNet(NetworkConfig())
    fl = count_flops(model)
    assert fl["params"] == sum(p.numel() for p in model.parameters())
    assert 0.1e9 < fl["encoder"] < fl["decoder"] < 3e9
    with pytest.raises(ValueError):
        NetworkConfig(input_size=(250, 320))


def test_preprocess_grey_resize_and_exposure_invariance() -> None:
    rng = np.random.default_rng(3)
    img = _textured(rng, 480, 640)
    x = preprocess(img, (240, 320))
    assert x.shape == (1, 1, 240, 320) and x.dtype == torch.float32
    assert abs(float(x.mean())) < 1e-4
    x2 = preprocess(img * 1.5, (240, 320))
    assert float((x - x2).abs().max()) < 0.03 * float(x.abs().max())  # gain normalised away
    rgb = np.repeat(img[..., None], 3, axis=2)
    torch.testing.assert_close(preprocess(rgb, (240, 320)), x, atol=1e-4, rtol=0)


def test_postprocess_constant_field_scales_u_by_width_and_v_by_height() -> None:
    net = torch.empty(1, 2, 120, 160)
    net[:, 0] = 3.0 / FLOW_SCALE  # 3 px in u, input pixels
    net[:, 1] = -2.0 / FLOW_SCALE
    native = postprocess_flow(net, (240, 320))
    assert native.shape == (120, 160, 2)
    np.testing.assert_allclose(native[..., 0], 3.0 * 160 / 320, rtol=1e-6)
    np.testing.assert_allclose(native[..., 1], -2.0 * 120 / 240, rtol=1e-6)
    out = postprocess_flow(net, (240, 320), out_size=(640, 360))  # W' = 640, H' = 360
    assert out.shape == (360, 640, 2)
    np.testing.assert_allclose(out[..., 0], 3.0 * 640 / 320, rtol=1e-5)
    np.testing.assert_allclose(out[..., 1], -2.0 * 360 / 240, rtol=1e-5)


def test_source_encode_decode_contract_and_determinism() -> None:
    torch.manual_seed(0)
    model = FlowNet()
    src = NetworkFlowSource(model=model, sigma=1.25)
    rng = np.random.default_rng(4)
    a, b = _textured(rng, 480, 640), _textured(rng, 480, 640)
    fa, fb = src.encode(a), src.encode(b)
    assert fa.image_size == (640, 480) and len(fa.levels) == 4
    field = src.decode(fa, fb)
    assert isinstance(field, FlowField) and field.flow.shape == (120, 160, 2)
    assert field.sigma == 1.25
    np.testing.assert_array_equal(field.flow, src.predict(a, b).flow)  # deterministic
    big = NetworkFlowSource(model=model, sigma=1.25, output="image").predict(a, b)
    assert big.flow.shape == (480, 640, 2)
    assert big.sigma == pytest.approx(1.25 * 4.0)
    np.testing.assert_allclose(big.flow.mean((0, 1)), 4.0 * field.flow.mean((0, 1)),
                               rtol=0.05, atol=1e-4)
    with pytest.raises(ValueError, match="differ"):
        src.decode(fa, src.encode(a[:240, :320]))
    fp32 = NetworkFlowSource(model=model, sigma=1.25, precision="fp32").predict(a, b)
    bf16 = NetworkFlowSource(model=model, sigma=1.25, precision="bf16").predict(a, b)
    scale = float(np.abs(fp32.flow).mean()) + 1e-3
    assert float(np.abs(fp32.flow - bf16.flow).mean()) < 0.05 * scale
    with pytest.raises(ValueError, match="precision"):
        NetworkFlowSource(model=model, sigma=1.0, precision="fp16")


def test_source_runs_in_flow_worker() -> None:
    from flownorm_vo.flow.worker import FlowWorker

    src = NetworkFlowSource(model=FlowNet(), sigma=1.0)
    rng = np.random.default_rng(5)
    with FlowWorker(src, budget_ms=10000.0) as worker:
        worker.submit(0, _textured(rng, 240, 320), None).result(timeout=30)
        worker.promote(0)
        field = worker.wait(worker.submit(1, _textured(rng, 240, 320), 0))
    assert field is not None and field.flow.shape == (120, 160, 2)
    assert worker.encodes == 2


def test_missing_and_corrupt_weights_raise_input_error_with_suggestion(tmp_path) -> None:
    missing = tmp_path / "none.pt"
    with pytest.raises(InputError, match=r"train-flow configs/train_flow\.yaml") as exc:
        NetworkFlowSource(missing)
    assert str(missing) in str(exc.value) and "--flow dis" in str(exc.value)
    bad = tmp_path / "flownet.pt"
    bad.write_bytes(b"not a torch file")
    with pytest.raises(InputError, match="cannot load") as exc:
        load_network(bad)
    assert str(bad) in str(exc.value) and "--flow dis" in str(exc.value)
    # a valid file without σ is rejected too
    model = FlowNet(SMALL)
    torch.save({"model": model.state_dict(), "network": SMALL.to_dict()}, bad)
    with pytest.raises(InputError, match="σ"):
        load_network(bad)
    torch.save({"model": model.state_dict(), "network": SMALL.to_dict(),
                "card": {"sigma": 0.7}}, bad)
    assert NetworkFlowSource(bad).sigma == 0.7


def test_downsample_flow_masked_average() -> None:
    flow = torch.zeros(1, 2, 4, 4)
    flow[0, 0, :2, :2] = torch.tensor([[1.0, 3.0], [5.0, 100.0]])
    valid = torch.ones(1, 4, 4)
    valid[0, 1, 1] = 0.0  # the 100 is occluded
    out, vl = downsample_flow(flow, valid, 2)
    assert out[0, 0, 0, 0].item() == pytest.approx(3.0)
    valid[0, :2, :2] = torch.tensor([[1.0, 0.0], [0.0, 0.0]])
    _, vl = downsample_flow(flow, valid, 2)
    assert vl[0, 0, 0] == 0 and vl[0, 1, 1] == 1


def _shift_pairs(n: int, h: int, w: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Pairs of a texture and its copy moved by an integer (du, dv): exact flow, border valid."""
    rng = np.random.default_rng(6)
    x1, x2, flows = [], [], []
    for _ in range(n):
        big = _textured(rng, h + 16, w + 16)
        du, dv = rng.integers(-4, 5, size=2)
        a = big[8:8 + h, 8:8 + w]
        b = big[8 - dv:8 - dv + h, 8 - du:8 - du + w]  # b(x + d) = a(x)
        x1.append(preprocess(a, (h, w)))
        x2.append(preprocess(b, (h, w)))
        f = np.zeros((2, h, w), np.float32)
        f[0], f[1] = du, dv
        flows.append(torch.from_numpy(f)[None])
    return torch.cat(x1), torch.cat(x2), torch.cat(flows)


def test_tiny_training_run_lowers_the_loss() -> None:
    torch.manual_seed(0)
    model = FlowNet(SMALL)
    x1, x2, flow = _shift_pairs(4, 64, 96)
    valid = torch.ones(4, 64, 96)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3, weight_decay=4e-4)
    alphas = (0.08, 0.02, 0.01, 0.005)
    losses = []
    for _ in range(25):
        loss, _ = multiscale_loss(model(x1, x2), flow, valid, alphas, (64, 96))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert np.mean(losses[-3:]) < 0.6 * np.mean(losses[:3]), losses


@pytest.mark.skipif(not DEFAULT_WEIGHTS.is_file(), reason="no shipped weights")
def test_shipped_weights_beat_zero_flow_on_rendered_pairs() -> None:
    from flownorm_vo.flow.metrics import epe
    from flownorm_vo.training_data import SPLIT_TEST, DataConfig, make_sample, pair_seed

    src = NetworkFlowSource(DEFAULT_WEIGHTS)
    assert 0.0 < src.sigma < 50.0
    net_err, zero_err = [], []
    for i in range(4):
        s = make_sample(pair_seed(0, SPLIT_TEST, i), DataConfig(), augment=False)
        field = src.predict(s["images"][0], s["images"][1]).resized(320, 240)
        gt = s["flow"].transpose(1, 2, 0)
        valid = s["valid"] > 0
        net_err.append(epe(field.flow, gt, valid))
        zero_err.append(epe(np.zeros_like(gt), gt, valid))
    assert np.mean(net_err) < 0.8 * np.mean(zero_err), (net_err, zero_err)


@pytest.mark.slow
def test_train_main_checkpoints_and_resumes(tmp_path) -> None:
    from flownorm_vo.flow.train import main

    out = tmp_path / "run"
    common = [f"out_dir={out}", "batch_size=2", "val_pairs=2", "iters_per_epoch=2",
              "workers=0", "progress=false", "warmup=0"]
    assert main(None, [*common, "iterations=2"]) == 0
    ck = torch.load(out / "last.pt", map_location="cpu", weights_only=False)
    assert ck["iteration"] == 2 and (out / "best.pt").is_file()
    assert main(None, [*common, "iterations=3"]) == 0
    ck = torch.load(out / "last.pt", map_location="cpu", weights_only=False)
    assert ck["iteration"] == 3 and len(ck["history"]) == 1


# ----------------------------------------------------------------------- motion prior path


def _zero_head(model: FlowNet) -> FlowNet:
    """The model with every flow predictor and flow upsampler zeroed: residual ≡ 0."""
    with torch.no_grad():
        for dec in model.decoders.values():
            dec.predict.weight.zero_()
            dec.predict.bias.zero_()
        for up in model.upflow.values():
            up.weight.zero_()
            up.bias.zero_()
    return model


def _prior(w0: int = 640, h0: int = 480):
    from flownorm_vo.flow.prior import MotionPrior
    from flownorm_vo.geometry.lie import se3_exp

    rng = np.random.default_rng(7)
    K = np.array([[480.0, 0, 319.5], [0, 480.0, 239.5], [0, 0, 1]])
    u, v = rng.uniform(0, w0 - 1, 800), rng.uniform(0, h0 - 1, 800)
    T = se3_exp(np.array([0.05, -0.02, 0.03, 0.01, 0.02, -0.01]))
    return MotionPrior(u, v, rng.uniform(0.2, 0.6, 800), T, K, (w0, h0))


def test_compose_with_known_residual_gives_the_exact_flow() -> None:
    from flownorm_vo.flow.network import compose

    h, w = 24, 32
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    A = np.array([[0.05, -0.02], [0.03, 0.04]])
    b = np.array([2.0, -1.5])
    start = np.stack((A[0, 0] * xs + A[0, 1] * ys + b[0],
                      A[1, 0] * xs + A[1, 1] * ys + b[1]))  # affine: bilinear is exact
    r = np.array([1.25, -0.5])
    expected = np.stack((r[0] + A[0, 0] * (xs + r[0]) + A[0, 1] * (ys + r[1]) + b[0],
                         r[1] + A[1, 0] * (xs + r[0]) + A[1, 1] * (ys + r[1]) + b[1]))
    res = torch.tensor(np.broadcast_to(r[:, None, None], (2, h, w)).copy(),
                       dtype=torch.float32)[None]
    got = compose(res, torch.tensor(start, dtype=torch.float32)[None], 1.0)[0].numpy()
    inner = (slice(None), slice(1, h - 2), slice(1, w - 3))  # p + r inside the grid
    np.testing.assert_allclose(got[inner], expected[inner], atol=1e-4)
    # network units: the residual is scaled to grid px before sampling, not the sum
    got20 = compose(res / 20, torch.tensor(start, dtype=torch.float32)[None] / 20, 20.0)
    np.testing.assert_allclose(got20[0].numpy()[inner] * 20, expected[inner], atol=1e-3)


def test_zero_residual_head_reproduces_the_prior_and_worker_reuses_the_keyframe() -> None:
    from flownorm_vo.flow.worker import FlowWorker

    torch.manual_seed(0)
    src = NetworkFlowSource(model=_zero_head(FlowNet()), sigma=1.0, precision="fp32",
                            shift_search=False)
    rng = np.random.default_rng(8)
    a, b = _textured(rng, 480, 640), _textured(rng, 480, 640)
    prior = _prior()
    expected = prior.on_grid(160, 120)
    assert float(np.abs(expected).max()) > 5.0  # a prior that moves pixels
    field = src.decode(src.encode(a), src.encode(b), prior)
    np.testing.assert_allclose(field.flow, expected, atol=2e-3)
    np.testing.assert_allclose(src.decode(src.encode(a), src.encode(b)).flow, 0.0, atol=1e-6)
    # coarser levels start from the block-averaged prior
    st = torch.from_numpy(expected.transpose(2, 0, 1).copy())[None] * (2.0 / FLOW_SCALE)
    fa, fb = src.encode(a), src.encode(b)
    with torch.inference_mode():
        flows = src.model.decode(fa.levels, fb.levels, st)
    torch.testing.assert_close(flows[0], torch.nn.functional.avg_pool2d(st, 8), atol=1e-4,
                               rtol=1e-4)
    with FlowWorker(src, budget_ms=30000.0) as worker:
        worker.submit(0, a, None).result(timeout=60)
        worker.promote(0)
        got = [worker.wait(worker.submit(i, b, 0, prior)) for i in (1, 2)]
    assert worker.encodes == 3 and worker.cache_hits == 2  # keyframe encoded once
    np.testing.assert_allclose(got[1].flow, expected, atol=2e-3)


def test_network_start_search_keeps_the_lower_warp_error() -> None:
    """A prior that is far off (40 px) loses against zero flow on a pair that does not move."""
    from flownorm_vo.flow.prior import MotionPrior

    torch.manual_seed(0)
    src = NetworkFlowSource(model=_zero_head(FlowNet()), sigma=1.0, precision="fp32")
    rng = np.random.default_rng(9)
    a = _textured(rng, 480, 640)
    far = _prior()
    far = MotionPrior(far.u, far.v, far.idepth, far.T_target_host.copy(), far.K, far.size)
    far.T_target_host[0, 3] += 2.0  # a translation error that shifts the prior far away
    fa = src.encode(a)
    assert float(np.abs(far.on_grid(160, 120)).mean()) > 20.0
    flow = src.decode(fa, fa, far).flow
    assert float(np.abs(flow).max()) < 1e-3  # zero flow chosen: the image did not move


def test_training_samples_crop_carry_a_start_and_one_step_runs(tmp_path) -> None:
    import json

    from flownorm_vo.flow.train import TrainConfig, curriculum, make_flow_sample, train_step

    path = tmp_path / "prior_error.json"
    path.write_text(json.dumps({"pairs": [
        {"mean": [4.0, 0.0], "gradient": [[0.0, 0.0], [0.0, 0.0]], "rest_rms": 0.0,
         "epe_median": 4.0}]}))
    from flownorm_vo.training_layers import StartErrors

    cfg = TrainConfig(crop=(64, 96), layer_fraction=1.0, start_fraction=1.0,
                      prior_errors=str(path), batch_size=2)
    starts = StartErrors(path)
    samples = [make_flow_sample(np.random.default_rng(i), cfg, 1.0, starts) for i in range(2)]
    for s in samples:
        assert s["images"].shape == (2, 64, 96) and s["start"].shape == (2, 64, 96)
        assert s["has_start"] == 1.0
        # the start is the smoothed ground truth plus the 4 px measured error
        assert float(np.median(np.linalg.norm(s["start"] - s["flow"], axis=0))) > 3.0
    assert curriculum(0, 100) == pytest.approx(0.3) and curriculum(200, 100) == 1.0
    batch = {k: torch.as_tensor(np.stack([s[k] for s in samples]))
             for k in ("images", "flow", "valid", "start")}
    model = FlowNet(SMALL)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    loss, epes = train_step(model, opt, batch, cfg)
    assert np.isfinite(loss) and len(epes) == 4


@pytest.mark.skipif(not DEFAULT_WEIGHTS.is_file(), reason="no shipped weights")
def test_weights_without_prior_training_ignore_the_prior(tmp_path: Path) -> None:
    # a card without trained_with_prior (as the 2026-12-14 weights had): the prior is unused
    ck = torch.load(DEFAULT_WEIGHTS, map_location="cpu", weights_only=True)
    card = {k: v for k, v in ck["card"].items() if k != "trained_with_prior"}
    weights = tmp_path / "flownet.pt"
    torch.save({**ck, "card": card}, weights)
    (tmp_path / "card.json").write_text(json.dumps(card))
    assert NetworkFlowSource(DEFAULT_WEIGHTS).use_prior  # the shipped card has it
    src = NetworkFlowSource(weights, precision="fp32")
    assert src.use_prior is False
    rng = np.random.default_rng(10)
    a, b = _textured(rng, 480, 640), _textured(rng, 480, 640)
    fa, fb = src.encode(a), src.encode(b)
    np.testing.assert_array_equal(src.decode(fa, fb, _prior()).flow, src.decode(fa, fb).flow)
    assert NetworkFlowSource(weights, use_prior=True).use_prior
    assert NetworkFlowSource(model=src.model, sigma=1.0).use_prior
