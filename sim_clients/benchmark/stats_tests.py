"""The statistics of the report (SciPy's exact tests, no hand-written ones)."""

from __future__ import annotations

from scipy.stats import binomtest


def wilson(successes: int, trials: int) -> tuple[float, float]:
    """Success rate and the half-width of its 95% Wilson interval (both in [0, 1])."""
    if trials == 0:
        return 0.0, 0.0
    ci = binomtest(successes, trials).proportion_ci(confidence_level=0.95, method="wilson")
    return successes / trials, (ci.high - ci.low) / 2


def mcnemar(wins: int, losses: int) -> float:
    """Exact two-sided McNemar p-value from the discordant pairs (a binomial test at 1/2)."""
    n = wins + losses
    return 1.0 if n == 0 else float(binomtest(wins, n, 0.5).pvalue)
