"""The statistics of the report (SciPy's exact tests, no hand-written ones)."""

from __future__ import annotations

from scipy.stats import binomtest


def wilson_bounds(successes: int, trials: int) -> tuple[float, float]:
    """The 95% Wilson interval of a success rate, (low, high) in [0, 1]; (0, 1) with no trial."""
    if trials == 0:
        return 0.0, 1.0
    ci = binomtest(successes, trials).proportion_ci(confidence_level=0.95, method="wilson")
    return float(ci.low), float(ci.high)


def wilson(successes: int, trials: int) -> tuple[float, float]:
    """Success rate and the half-width of its 95% Wilson interval (both in [0, 1])."""
    if trials == 0:
        return 0.0, 0.0
    low, high = wilson_bounds(successes, trials)
    return successes / trials, (high - low) / 2


def mcnemar(wins: int, losses: int) -> float:
    """Exact two-sided McNemar p-value from the discordant pairs (a binomial test at 1/2)."""
    n = wins + losses
    return 1.0 if n == 0 else float(binomtest(wins, n, 0.5).pvalue)


def paired_bootstrap(pairs: dict[str, list[tuple[bool, bool]]], resamples: int = 10_000, seed: int = 0
                     ) -> tuple[float, float, float]:
    """The difference b - a of the mean over strata (the composition axes) of the success rates
    of paired episodes (a, b), and its 95% percentile interval from resampling the pairs with
    replacement within each stratum (a paired, stratified bootstrap)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    strata = [np.array([int(b) - int(a) for a, b in p], dtype=float) for p in pairs.values() if p]
    if not strata:
        return 0.0, 0.0, 0.0
    point = float(np.mean([d.mean() for d in strata]))
    draws = np.mean([d[rng.integers(0, len(d), (resamples, len(d)))].mean(axis=1) for d in strata], axis=0)
    lo, hi = np.percentile(draws, [2.5, 97.5])
    return point, float(lo), float(hi)
