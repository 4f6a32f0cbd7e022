"""The Wilson score interval of `evaluation.metrics` against values worked by hand (z = 1.96, four decimals)."""

import pytest

from anchorvla_jax.evaluation.metrics import wilson_interval


@pytest.mark.parametrize("successes, n, low, high", [
    (0, 96, 0.0, 0.0385),  # the embedded default's 0/96: the lower end exactly 0
    (0, 24, 0.0, 0.1380),
    (2, 8, 0.0715, 0.5907),
    (12, 24, 0.3143, 0.6857),
    (24, 24, 0.8620, 1.0),  # the upper end exactly 1
])
def test_wilson_interval(successes, n, low, high):
    got = wilson_interval(successes, n)
    assert got == pytest.approx((low, high), abs=1e-4)
    assert (got[0] == 0.0) == (successes == 0) and (got[1] == 1.0) == (successes == n)
