"""Faster helpers of the per-frame path give the very values of what they replace, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from tracker.vision import template


def _bits(x: float) -> bytes:
    return np.float64(x).tobytes()


@pytest.mark.parametrize("n", [1, 2, 3, 10, 11, 288, 289])
def test_median_is_numpys_bit_for_bit(n):
    rng = np.random.default_rng(n)
    for _ in range(50):
        x = rng.normal(0.0, 3.0, n) * rng.choice([1e-3, 1.0, 1e3])
        x[rng.random(n) < 0.2] = np.round(x[0], 1)   # ties
        assert _bits(template._median(x)) == _bits(float(np.median(x)))
    # and never touches its input
    x = rng.normal(size=n)
    before = x.copy()
    template._median(x)
    assert np.array_equal(x, before)


def test_median_of_signed_zeros_infinities_nan_and_empty_is_numpys():
    for x in ([-0.0], [-0.0, -0.0], [-0.0, 0.0, -0.0], [np.inf, 1.0], [-np.inf, np.inf],
              [1e16, 1.0], [5.0, -np.inf, 2.0]):
        x = np.array(x)
        with np.errstate(invalid="ignore"):   # inf - inf
            assert _bits(template._median(x)) == _bits(float(np.median(x))), x
    x = np.array([1.0, np.nan, 3.0, 2.0])
    assert np.isnan(template._median(x)) and np.isnan(np.median(x))
    with pytest.warns(RuntimeWarning):
        assert np.isnan(template._median(np.array([])))


def test_ridge_is_read_only():
    r = template._ridge(5)
    assert np.array_equal(r, 1e-6 * np.eye(5))
    with pytest.raises(ValueError):
        r[0, 0] = 1.0
