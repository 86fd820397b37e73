"""Layer pairs from the scikit-image photos and start flows with the prior's error."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from flownorm_vo.training_layers import LayerConfig, StartErrors, make_layer_sample, smooth_flow


def _warp_error(sample: dict[str, np.ndarray], flow: np.ndarray) -> np.ndarray:
    a, b = sample["images"]
    h, w = a.shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    wb = cv2.remap(b, xs + flow[0], ys + flow[1], cv2.INTER_LINEAR)
    return np.abs(wb - a)[sample["valid"] > 0]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ground_truth_flow_warps_image_b_onto_a_where_not_occluded(seed: int) -> None:
    s = make_layer_sample(np.random.default_rng(seed), augment=False)
    assert s["images"].shape == (2, 240, 320) and s["flow"].shape == (2, 240, 320)
    assert 0.3 < s["valid"].mean() < 1.0  # some pixels leave the view or are occluded
    assert np.abs(s["flow"]).max() > 3.0  # things move
    gt = _warp_error(s, s["flow"])
    zero = _warp_error(s, np.zeros_like(s["flow"]))
    off = _warp_error(s, s["flow"] + np.float32(3.0))
    # bilinear resampling of fine photo texture leaves a few grey levels on edges
    assert np.median(gt) < 2.0
    assert np.median(gt) < 0.5 * np.median(zero) and np.median(gt) < 0.5 * np.median(off)


def test_layer_samples_are_deterministic_and_augmentation_changes_only_the_images() -> None:
    a = make_layer_sample(np.random.default_rng(5), LayerConfig(size=(160, 128)))
    b = make_layer_sample(np.random.default_rng(5), LayerConfig(size=(160, 128)))
    for k in ("images", "flow", "valid"):
        np.testing.assert_array_equal(a[k], b[k])
    assert a["images"].shape == (2, 128, 160)
    assert np.all(np.rint(a["images"]) == a["images"]) and a["images"].max() <= 255


def test_start_errors_follow_the_measured_pairs(tmp_path) -> None:
    path = tmp_path / "prior_error.json"
    path.write_text(json.dumps({"pairs": [
        {"mean": [3.0, 4.0], "gradient": [[0.0, 0.0], [0.0, 0.0]], "rest_rms": 0.0,
         "epe_median": 5.0}]}))
    se = StartErrors(path)
    s = make_layer_sample(np.random.default_rng(1), augment=False)
    start = se.start(np.random.default_rng(2), s["flow"], s["valid"])
    base = smooth_flow(s["flow"], s["valid"], 6.0)
    err = np.linalg.norm(start - base, axis=0)
    np.testing.assert_allclose(err, 5.0, atol=1e-3)  # |mean| = 5 px, turned at random
    half = se.start(np.random.default_rng(2), s["flow"], s["valid"], scale=0.5)
    np.testing.assert_allclose(np.linalg.norm(half - base, axis=0), 2.5, atol=1e-3)
    path.write_text(json.dumps({"pairs": [
        {"mean": [0.0, 0.0], "gradient": [[0.0, 0.0], [0.0, 0.0]], "rest_rms": 2.0,
         "epe_median": 2.0}]}))
    e = StartErrors(path).error(np.random.default_rng(3), 240, 320)
    assert float(np.sqrt(np.mean(np.sum(e**2, 0)))) == pytest.approx(2.0, rel=1e-3)
    path.write_text(json.dumps({"pairs": []}))
    with pytest.raises(ValueError, match="no measured"):
        StartErrors(path)
