"""Activation spacing kernel against its numpy twin, and its behaviour."""

from __future__ import annotations

import numpy as np

from flownorm_vo.frontend import activation_reference
from flownorm_vo.frontend.activation import distance_map, spacing_select


def test_kernel_matches_twin() -> None:
    rng = np.random.default_rng(0)
    occ = rng.random((60, 80)) < 0.01
    xs = rng.integers(-2, 82, 400)
    ys = rng.integers(-2, 62, 400)
    types = rng.choice([1.0, 2.0, 4.0], 400)
    d1 = distance_map(occ)
    d2 = d1.copy()
    np.testing.assert_array_equal(spacing_select(d1, xs, ys, types, 1.5),
                                  activation_reference.spacing_select(d2, xs, ys, types, 1.5))
    np.testing.assert_allclose(d1, d2, atol=1e-5)


def test_spacing_respects_min_distance() -> None:
    dist = distance_map(np.zeros((40, 40), bool))
    xs = np.array([10, 11, 13, 20])
    ys = np.array([10, 10, 10, 10])
    take = spacing_select(dist, xs, ys, np.ones(4), 2.5)
    assert take.tolist() == [True, False, True, True]
    # type 4 needs 4× the distance
    dist = distance_map(np.zeros((40, 40), bool))
    take = spacing_select(dist, np.array([10, 14]), np.array([10, 10]), np.array([1.0, 4.0]), 1.5)
    assert take.tolist() == [True, False]
