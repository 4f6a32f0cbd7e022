"""The Wilson score interval of `evaluation.metrics` against values worked by hand (z = 1.96, four decimals)."""

import pytest

from anchorvla_jax.evaluation import metrics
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


def test_difference_interval_and_mcnemar_match_published_values():
    # Newcombe (1998), Table II example (56/70 vs 48/80): method 10 gives 0.0524 to 0.3339.
    low, high = metrics.difference_interval(56, 70, 48, 80)
    assert abs(low - 0.0524) < 5e-4 and abs(high - 0.3339) < 5e-4
    # Exact McNemar: 1 vs 9 discordant pairs -> 2 * (1 + 10) / 2^10.
    assert abs(metrics.mcnemar_exact_p(1, 9) - 22 / 1024) < 1e-12
    assert metrics.mcnemar_exact_p(0, 0) == 1.0 and metrics.mcnemar_exact_p(5, 5) == 1.0


def test_paired_comparison_matches_trials_and_refuses_unmatched_ones():
    def episodes(successes):
        return [{"task": "widowx_stack_cube", "episode_id": i, "seed": 0, "success": s}
                for i, s in enumerate(successes)]

    first = episodes([1, 1, 1, 1, 1, 1, 1, 0, 0, 0])
    second = episodes([0, 0, 0, 0, 0, 0, 1, 0, 0, 0])
    c = metrics.paired_comparison(first, second)
    assert c["difference"] == 0.6 and (c["only_first"], c["only_second"]) == (6, 0)
    assert abs(c["mcnemar_p"] - 2 / 64) < 1e-12 and c["significant"] and c["ci95"][0] > 0
    with pytest.raises(ValueError, match="not on the same trials"):
        metrics.paired_comparison(first, second[:-1])
