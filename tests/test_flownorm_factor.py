"""Properties of the FlowNorm factor (flownorm.md §2) and of the paper's literal printed cases."""

from __future__ import annotations

import itertools
import math

import numpy as np

from flownorm_vo.kernels.flownorm import flownorm_factor, flownorm_factor_literal


def factor_at(theta: float, r: float, sigma: float, e: float = -2.0, gmag: float = 5.0,
              f=flownorm_factor) -> float:
    """Factor with the projection at the origin, the flow position at (r, 0) and the descent
    direction x = −e·g at angle θ from v = p° − p' (e < 0 makes x point along g)."""
    gx = gmag * math.cos(theta) * (-1.0 if e > 0 else 1.0)
    gy = gmag * math.sin(theta) * (-1.0 if e > 0 else 1.0)
    return f(e, gx, gy, 0.0, 0.0, r, 0.0, sigma)


def theta0(r: float, sigma: float) -> float:
    return math.acos(math.sqrt(r * r - sigma * sigma) / r)


def test_bounds_and_special_cases() -> None:
    rng = np.random.default_rng(0)
    for _ in range(2000):
        e, gx, gy, pu, pv, fu, fv = rng.normal(0, 5, 7)
        s = flownorm_factor(e, gx, gy, pu, pv, fu, fv, abs(rng.normal(0, 2)))
        assert 0.0 <= s <= 1.0
    # within 2σ: 1 whatever the direction
    assert factor_at(math.pi, r=1.9, sigma=1.0) == 1.0
    assert factor_at(math.pi, r=2.1, sigma=1.0) < 1.0
    # x = 0 (zero residual or zero gradient): 1
    assert flownorm_factor(0.0, 3.0, 1.0, 0.0, 0.0, 10.0, 0.0, 1.0) == 1.0
    assert flownorm_factor(4.0, 0.0, 0.0, 0.0, 0.0, 10.0, 0.0, 1.0) == 1.0
    # inside the cone: 1; pointing straight away: 0
    assert factor_at(0.0, r=10.0, sigma=1.0) == 1.0
    assert factor_at(math.pi, r=10.0, sigma=1.0) == 0.0


def test_continuous_at_theta0_and_monotone_to_zero() -> None:
    r, sigma = 8.0, 2.0
    t0 = theta0(r, sigma)
    assert factor_at(t0 - 1e-9, r, sigma) == 1.0
    assert abs(factor_at(t0 + 1e-7, r, sigma) - 1.0) < 1e-6
    thetas = np.linspace(t0, math.pi, 200)
    s = np.array([factor_at(t, r, sigma) for t in thetas])
    assert np.all(np.diff(s) < 0)
    assert s[-1] < 1e-12
    # the closed form of the falling branch
    t = 2.0
    assert abs(factor_at(t, r, sigma) - (math.cos(t) + 1) / (math.cos(t0) + 1)) < 1e-12
    # symmetric in the sign of θ
    assert factor_at(-t, r, sigma) == factor_at(t, r, sigma)


def test_larger_sigma_widens_the_cone() -> None:
    r = 10.0
    sigmas = [0.5, 1.0, 2.0, 4.0]
    t0s = [theta0(r, s) for s in sigmas]
    assert all(a < b for a, b in itertools.pairwise(t0s))
    for theta in np.linspace(0.0, math.pi, 50):
        vals = [factor_at(theta, r, s) for s in sigmas]
        assert all(a <= b + 1e-15 for a, b in itertools.pairwise(vals))
    # strictly larger somewhere
    assert factor_at(2.0, r, 4.0) > factor_at(2.0, r, 0.5)


def test_depends_only_on_the_direction_of_x() -> None:
    r, sigma = 7.0, 1.0
    for theta in (0.3, 1.2, 2.5):
        ref = factor_at(theta, r, sigma)
        for e, g in ((-0.01, 100.0), (-50.0, 0.2), (-3.0, 3.0)):
            assert abs(factor_at(theta, r, sigma, e=e, gmag=g) - ref) < 1e-12
        # the sign of e flips the descent direction: same x, opposite g gives the same factor
        assert abs(factor_at(theta, r, sigma, e=+2.0) - ref) < 1e-12


def test_literal_printed_cases_differ_as_flownorm_md_says() -> None:
    r, sigma = 10.0, 1.0
    # pointing at the flow: literal gives a factor above 1, ours 1
    assert flownorm_factor_literal(-1.0, 1.0, 0.0, 0.0, 0.0, r, 0.0, sigma) > 1.0
    assert factor_at(0.0, r, sigma) == 1.0
    # pointing away: literal leaves it at 1, ours down-weights
    assert factor_at(math.pi * 0.9, r, sigma, f=flownorm_factor_literal) == 1.0
    assert factor_at(math.pi * 0.9, r, sigma) < 0.1
