"""Tests of the learned feature pyramid: network shapes, weights loading, the GN-Net
training loss and the 2-D Gauss-Newton convergence test (docs/featuremetric.md)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from flownorm_vo.errors import InputError
from flownorm_vo.features.base import check_levels
from flownorm_vo.features.network import (
    DEFAULT_WEIGHTS,
    FeatureNet,
    FeatureNetConfig,
    LearnedFeatures,
    load_feature_net,
)
from flownorm_vo.features.train import (
    FeatureTrainConfig,
    batch_loss,
    central_gradients,
    evaluate_pairs,
    gn_convergence,
    intensity_levels,
    level_targets,
    sample_maps,
)

SMALL = FeatureNetConfig(channels=4, encoder=(4, 8, 8, 8))


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def _textured(rng: np.random.Generator, h: int, w: int, blur: float = 1.5) -> np.ndarray:
    """Smooth random texture, 0..255 float32."""
    import cv2

    img = rng.uniform(0, 255, (h, w)).astype(np.float32)
    img = cv2.GaussianBlur(img, (0, 0), blur)
    return np.clip((img - img.mean()) * (60.0 / img.std()) + 128.0, 0, 255).astype(np.float32)


def _shifted_pair(rng: np.random.Generator, h: int, w: int, du: int, dv: int
                  ) -> dict[str, np.ndarray]:
    """Target = host translated by (du, dv) px: flow constant, valid where it lands inside."""
    big = _textured(rng, h + abs(dv), w + abs(du))
    y0, x0 = max(dv, 0), max(du, 0)
    host = big[y0:y0 + h, x0:x0 + w]
    tgt = big[y0 - dv:y0 - dv + h, x0 - du:x0 - du + w]
    flow = np.zeros((2, h, w), np.float32)
    flow[0], flow[1] = du, dv
    ys, xs = np.mgrid[0:h, 0:w]
    valid = ((xs + du >= 0) & (xs + du < w) & (ys + dv >= 0) & (ys + dv < h)).astype(np.float32)
    return {"images": np.stack((host, tgt)), "flow": flow, "valid": valid}


# ----------------------------------------------------------------------------- network


@pytest.mark.parametrize("hw", [(72, 104), (40, 56)])
def test_extract_shapes_dtype_contiguity_on_odd_sizes(hw: tuple[int, int]) -> None:
    torch.manual_seed(0)
    feats = LearnedFeatures(model=FeatureNet(SMALL))
    img = _textured(np.random.default_rng(1), *hw)
    for n in (1, 3, 4):
        levels = feats.extract(img, n)
        assert len(levels) == n
        check_levels(levels, hw, SMALL.channels)
        assert all(np.isfinite(f).all() for f in levels)


def test_extract_rejects_bad_input() -> None:
    feats = LearnedFeatures(model=FeatureNet(SMALL))
    with pytest.raises(ValueError, match="divisible by 8"):
        feats.extract(np.zeros((60, 64), np.float32), 4)
    with pytest.raises(ValueError, match="n_levels"):
        feats.extract(np.zeros((64, 64), np.float32), 5)


def test_extract_is_deterministic_and_matches_the_network() -> None:
    torch.manual_seed(3)
    model = FeatureNet(SMALL)
    feats = LearnedFeatures(model=model)
    img = _textured(np.random.default_rng(2), 48, 64)
    a = feats.extract(img, 4)
    b = feats.extract(img.copy(), 4)
    with torch.no_grad():
        ref = model(torch.from_numpy(img)[None, None])
    for fa, fb, fr in zip(a, b, ref):
        np.testing.assert_array_equal(fa, fb)
        np.testing.assert_allclose(fa, fr[0].permute(1, 2, 0).numpy(), rtol=1e-5, atol=1e-5)


def test_fold_scale_scales_each_level() -> None:
    torch.manual_seed(4)
    model = FeatureNet(SMALL).eval()
    x = torch.from_numpy(_textured(np.random.default_rng(3), 32, 48))[None, None]
    with torch.no_grad():
        before = model(x)
        model.fold_scale([1.0, 2.0, 0.5, 3.0])
        after = model(x)
    for s, fb, fa in zip([1.0, 2.0, 0.5, 3.0], before, after):
        torch.testing.assert_close(fa, s * fb, rtol=1e-5, atol=1e-5)


def test_exposure_gain_does_not_change_features() -> None:
    # per-image normalisation: a global gain/offset of the input is invisible
    torch.manual_seed(5)
    feats = LearnedFeatures(model=FeatureNet(SMALL))
    img = _textured(np.random.default_rng(4), 32, 48)
    a = feats.extract(img, 4)
    b = feats.extract(img * 1.5 + 10.0, 4)
    for fa, fb in zip(a, b):
        np.testing.assert_allclose(fa, fb, rtol=0, atol=2e-2 * (np.abs(fa).max() + 1e-3))


# ----------------------------------------------------------------------------- weights


def test_missing_and_corrupt_weights_raise_input_error(tmp_path) -> None:
    missing = tmp_path / "nope.pt"
    with pytest.raises(InputError, match=r"nope\.pt: feature network weights not found"):
        LearnedFeatures(missing)
    bad = tmp_path / "features.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="cannot load feature network weights"):
        load_feature_net(bad)
    # a valid file with a layout that does not fit its state dict
    torch.save({"model": FeatureNet(SMALL).state_dict(),
                "network": FeatureNetConfig().to_dict()}, bad)
    with pytest.raises(InputError, match="cannot load"):
        load_feature_net(bad)


def test_shipped_weights_load_with_card() -> None:
    feats = LearnedFeatures(DEFAULT_WEIGHTS)
    assert feats.channels == feats.model.config.channels
    assert {"iteration", "recipe", "validation"} <= set(feats.card)
    assert DEFAULT_WEIGHTS.stat().st_size < 2 * 2**20
    levels = feats.extract(_textured(np.random.default_rng(5), 48, 64), 4)
    check_levels(levels, (48, 64), feats.channels)
    # features of order one (the scale folded in at export)
    rms = [float(np.sqrt(np.mean(f**2))) for f in levels]
    assert all(0.1 < r < 10.0 for r in rms), rms


# ----------------------------------------------------------------------------- loss


def test_central_gradients_match_the_image_kernel_twin() -> None:
    from flownorm_vo.kernels.image_reference import level_image

    img = _textured(np.random.default_rng(6), 20, 28)
    img3, _ = level_image(img)
    gx, gy = central_gradients(torch.from_numpy(img)[None, None])
    np.testing.assert_allclose(gx[0, 0].numpy(), img3[..., 1], atol=1e-4)
    np.testing.assert_allclose(gy[0, 0].numpy(), img3[..., 2], atol=1e-4)


def test_sample_maps_uses_the_integer_sample_convention() -> None:
    rng = np.random.default_rng(7)
    maps = torch.from_numpy(rng.normal(size=(1, 3, 9, 13)).astype(np.float32))
    xy = torch.tensor([[[0.0, 0.0], [12.0, 8.0], [5.0, 3.0], [5.5, 3.0]]])
    out = sample_maps(maps, xy)[0]
    torch.testing.assert_close(out[0], maps[0, :, 0, 0])
    torch.testing.assert_close(out[1], maps[0, :, 8, 12])
    torch.testing.assert_close(out[2], maps[0, :, 3, 5])
    torch.testing.assert_close(out[3], 0.5 * (maps[0, :, 3, 5] + maps[0, :, 3, 6]))


def test_level_targets_scale_the_flow_and_keep_only_full_blocks() -> None:
    flow = torch.zeros(1, 2, 16, 16)
    flow[:, 0], flow[:, 1] = 8.0, -4.0
    valid = torch.ones(1, 16, 16)
    valid[0, 0, 0] = 0.0
    for lvl in range(4):
        f, m = level_targets(flow, valid, lvl)
        assert f.shape == (1, 2, 16 >> lvl, 16 >> lvl)
        torch.testing.assert_close(f[0, 0], torch.full_like(f[0, 0], 8.0 / 2**lvl))
        torch.testing.assert_close(f[0, 1], torch.full_like(f[0, 1], -4.0 / 2**lvl))
        assert m[0, 0, 0] == 0 and m.sum() == m.numel() - 1


def test_loss_decreases_on_a_tiny_overfit() -> None:
    torch.manual_seed(0)
    rng = np.random.default_rng(8)
    pairs = [_shifted_pair(rng, 48, 64, 3, -2), _shifted_pair(rng, 48, 64, -5, 1)]
    images = torch.from_numpy(np.stack([p["images"] for p in pairs]))
    flow = torch.from_numpy(np.stack([p["flow"] for p in pairs]))
    valid = torch.from_numpy(np.stack([p["valid"] for p in pairs]))
    cfg = FeatureTrainConfig(points=64, offsets=(1.0, 1.0, 1.0, 1.0))
    model = FeatureNet(SMALL)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    losses = []
    for _ in range(20):
        gen = torch.Generator().manual_seed(0)  # same points every step: a true overfit
        loss, diags = batch_loss(model, images, flow, valid, cfg, gen)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        assert len(diags) == 4
    assert all(np.isfinite(losses))
    assert np.mean(losses[-3:]) < losses[0] - 0.5 * abs(losses[0]), losses[::4]


# ----------------------------------------------------------------------------- convergence


def test_gn_convergence_converges_on_a_pure_translation() -> None:
    rng = np.random.default_rng(9)
    pair = _shifted_pair(rng, 96, 128, 4, 3)
    host0 = np.stack(np.meshgrid(np.arange(30, 90, 6), np.arange(26, 66, 6)), -1)
    host0 = host0.reshape(-1, 2).astype(np.float32)
    tgt0 = host0 + np.float32([4, 3])
    levels = [intensity_levels(pair["images"][i], 3) for i in (0, 1)]  # level 3: 12×16, too small
    r = gn_convergence(levels[0], levels[1], host0, tgt0, [1.0, 2.0], np.random.default_rng(0))
    assert r["level"] == [0.0, 1.0]
    assert min(r["single"]) > 0.9 and min(r["c2f"]) > 0.9, r
    # a wrong ground truth is not "converged" (the test can fail)
    r_bad = gn_convergence(levels[0], levels[1], host0, tgt0 + 3.0, [1.0],
                           np.random.default_rng(0))
    assert r_bad["c2f"][0] < 0.1, r_bad


def test_shipped_features_beat_intensity_on_held_out_pairs() -> None:
    """Two held-out rendered pairs (test split, no photometric change: intensity's best
    case), start 16 px from the truth: the learned features converge more often than
    intensity, both on DSO's pattern and with one feature vector per point."""
    from flownorm_vo.training_data import SPLIT_TEST, DataConfig, fixed_set

    samples = fixed_set(0, SPLIT_TEST, 2, DataConfig())
    feats = LearnedFeatures(DEFAULT_WEIGHTS)
    learned = lambda im: feats.extract(im, 4)  # noqa: E731
    res = evaluate_pairs({"intensity": lambda im: intensity_levels(im, 4),
                          "features": learned, "features_1": learned},
                         samples, 200, (16.0,), seed=0, patterns={"features_1": ((0, 0),)})
    inten = res["intensity"]
    assert inten["points"][0] >= 300
    for name in ("features", "features_1"):
        for kind in ("single", "c2f"):
            assert res[name][kind][0] > inten[kind][0] + 0.05, (name, kind, res)
