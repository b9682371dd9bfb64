"""summarize() against statistics worked out by hand from the sorted sample."""

from __future__ import annotations

import doctest
import math

import numpy as np
import pytest

from driftswarm.runtime import stats
from driftswarm.runtime.stats import summarize


def percentile_by_hand(values: list[float], q: float) -> float:
    """Linear interpolation between order statistics: rank h = (n - 1) q."""
    s = sorted(values)
    h = (len(s) - 1) * q
    lo = math.floor(h)
    hi = min(lo + 1, len(s) - 1)
    return s[lo] + (h - lo) * (s[hi] - s[lo])


def test_small_sample_worked_by_hand() -> None:
    # sorted: 1, 2, 4, 8, 16; n = 5, p50 at rank 2 -> 4; p99 at rank 3.96 -> 8 + 0.96 * 8
    out = summarize(np.array([8.0, 1.0, 16.0, 2.0, 4.0]))
    assert list(out) == ["count", "mean", "p50", "p99", "max"]
    assert out["count"] == 5 and isinstance(out["count"], int)
    assert out["mean"] == pytest.approx(31.0 / 5)
    assert out["p50"] == pytest.approx(4.0)
    assert out["p99"] == pytest.approx(15.68)
    assert out["max"] == 16.0


def test_even_count_median_is_the_midpoint() -> None:
    out = summarize([3.0, 1.0, 4.0, 1.5])  # sorted 1, 1.5, 3, 4
    assert out["p50"] == pytest.approx(2.25)
    assert out["p99"] == pytest.approx(3.0 + 0.97 * 1.0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_samples_match_the_hand_computation(seed: int) -> None:
    rng = np.random.default_rng(seed)
    x = rng.exponential(1e-3, size=int(rng.integers(1, 400)))
    vals = [float(v) for v in x]
    out = summarize(x)
    assert out["count"] == len(vals)
    assert out["mean"] == pytest.approx(math.fsum(vals) / len(vals), rel=1e-12)
    assert out["p50"] == pytest.approx(percentile_by_hand(vals, 0.5), rel=1e-12)
    assert out["p99"] == pytest.approx(percentile_by_hand(vals, 0.99), rel=1e-12)
    assert out["max"] == max(vals)
    assert all(isinstance(v, float) for k, v in out.items() if k != "count")


def test_single_value_and_lists_and_int_input() -> None:
    assert summarize([2.5]) == {"count": 1, "mean": 2.5, "p50": 2.5, "p99": 2.5, "max": 2.5}
    assert summarize([1, 2, 3])["mean"] == 2.0


def test_empty_sample_is_count_zero() -> None:
    assert summarize([]) == {"count": 0}
    assert summarize(np.array([])) == {"count": 0}


def test_input_is_not_modified() -> None:
    x = np.array([3.0, 1.0, 2.0])
    summarize(x)
    assert x.tolist() == [3.0, 1.0, 2.0]


def test_docstring_example() -> None:
    assert doctest.testmod(stats).failed == 0
