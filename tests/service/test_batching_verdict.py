"""The HTTP benchmark's "batching never hurts" statistics (bench.common): the paired round bootstrap and its verdict."""

from __future__ import annotations

import numpy as np
import pytest

from bench.common import median, non_inferiority, paired_round_ratio, percentile


def _rounds(rng: np.random.Generator, scale: float, drift: np.ndarray, n: int = 40) -> list[list[float]]:
    """Latencies per round: a shared per-round machine speed (drift) times this server's own scale."""
    return [list(d * scale * rng.lognormal(0.0, 0.2, n)) for d in drift]


def test_ratio_on_all_rounds_is_the_pooled_statistic() -> None:
    a = [[1.0, 3.0], [5.0]]
    b = [[2.0], [4.0, 6.0]]
    point, lo, hi = paired_round_ratio(a, b, median, n_boot=200)
    assert point == pytest.approx(3.0 / 4.0)
    assert lo <= point <= hi


def test_rounds_are_paired_so_shared_drift_cancels() -> None:
    # The machine's speed doubles and halves between rounds; the two servers are identical. Paired rounds keep the
    # interval narrow around 1; the same values with B's rounds shuffled against A's (unpaired) spread it far wider.
    rng = np.random.default_rng(1)
    drift = np.tile([0.5, 2.0], 8)
    a, b = _rounds(rng, 1.0, drift), _rounds(rng, 1.0, drift)
    p99 = lambda xs: percentile(xs, 99)  # noqa: E731
    _, lo, hi = paired_round_ratio(a, b, p99)
    assert lo < 1.0 < hi
    order = np.random.default_rng(2).permutation(len(b))
    # Unpaired: round i of A against round order[i] of B, every draw; the shared drift no longer cancels per draw.
    unpaired_width = []
    for seed in range(5):
        rs = np.random.default_rng(seed)
        draws = []
        for _ in range(500):
            ia, ib = rs.integers(0, len(a), len(a)), rs.integers(0, len(b), len(b))
            draws.append(p99([x for i in ia for x in a[i]]) / p99([x for i in ib for x in b[order[i]]]))
        unpaired_width.append(np.quantile(draws, 0.975) - np.quantile(draws, 0.025))
    assert hi - lo < 0.8 * float(np.median(unpaired_width))


def test_a_real_slowdown_is_found_and_no_change_is_not_called_worse() -> None:
    rng = np.random.default_rng(3)
    drift = rng.uniform(0.8, 1.2, 16)
    base = _rounds(rng, 1.0, drift)
    slower = _rounds(rng, 1.5, drift)  # p99 50 % higher on every round
    same = _rounds(rng, 1.0, drift)
    p99 = lambda xs: percentile(xs, 99)  # noqa: E731
    tput_same = paired_round_ratio([[1 / median(r)] for r in same], [[1 / median(r)] for r in base], median)
    tput_slow = paired_round_ratio([[1 / median(r)] for r in slower], [[1 / median(r)] for r in base], median)
    assert non_inferiority(tput_slow, paired_round_ratio(slower, base, p99)) == "worse"
    assert non_inferiority(tput_same, paired_round_ratio(same, base, p99)) != "worse"


@pytest.mark.parametrize(
    ("tput", "p99", "verdict"),
    [
        ((1.00, 0.95, 1.05), (1.00, 0.94, 1.06), "not worse"),
        ((0.97, 0.93, 0.99), (1.00, 0.94, 1.06), "worse"),  # throughput lower beyond noise, even if by 3 %
        ((1.00, 0.95, 1.05), (1.05, 1.01, 1.09), "worse"),  # p99 higher beyond noise
        ((1.00, 0.85, 1.15), (1.00, 0.94, 1.06), "inconclusive"),  # cannot exclude a 15 % loss
        ((1.00, 0.95, 1.05), (1.00, 0.80, 1.20), "inconclusive"),
    ],
)
def test_verdict_rules(tput: tuple[float, float, float], p99: tuple[float, float, float], verdict: str) -> None:
    assert non_inferiority(tput, p99, margin=0.10) == verdict


def test_unequal_rounds_are_refused() -> None:
    with pytest.raises(ValueError, match="same number"):
        paired_round_ratio([[1.0]], [[1.0], [2.0]], median)
