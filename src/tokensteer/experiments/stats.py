"""Intervals and tests for the experiments' reports: every number with its n and a 95 % interval.

Rates get Wilson score intervals (`scipy.stats.binomtest(...).proportion_ci`); means and medians a
bootstrap interval (`scipy.stats.bootstrap`, BCa, seeded: a report regenerates to the same digits).
Tests: Fisher's exact for two independent rates, McNemar's exact test for two paired ones, the
Wilcoxon signed-rank test for paired scores, the Mann-Whitney U test (tie-corrected) for two
independent samples, and a permutation test of the linear trend of an outcome on an ordered
setting (for a 0/1 outcome this is the Cochran-Armitage trend test, conditional on the totals:
exact up to 7 trials, 9,999 seeded random permutations beyond). The paper's Wilcoxon
rank-sum (`scipy.stats.ranksums`, normal approximation, no tie correction) is kept to show beside.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats

LEVEL = 0.95
ALPHA = 0.05
RESAMPLES = 9999
SEED = 0
"""The bootstrap's and the permutation tests' random seed: a report is the same every time it is made."""
BOOTSTRAP_MIN_N = 5
"""Fewer values than this get no bootstrap interval: resampling 2-4 values gives intervals far
narrower than the uncertainty (they cannot reach past the sample's range), so the cell shows the
value and its n alone."""


@dataclass(frozen=True)
class Estimate:
    """A number with its 95 % interval and the n it rests on (NaN where there is nothing to estimate)."""

    value: float
    low: float
    high: float
    n: int
    method: str

    def cell(self, digits: int = 2, pct: bool = False) -> str:
        """`0.50 [0.28, 0.72] (n 16)`; `– (n 0)` when there is no estimate; no interval at n 1."""
        def f(x: float) -> str:
            return f"{100 * x:.{max(digits - 2, 0)}f} %" if pct else f"{x:.{digits}f}"
        if not math.isfinite(self.value):
            return f"– (n {self.n})"
        if not (math.isfinite(self.low) and math.isfinite(self.high)):
            return f"{f(self.value)} (n {self.n})"
        return f"{f(self.value)} [{f(self.low)}, {f(self.high)}] (n {self.n})"

    def row(self) -> list[float | int]:
        """value, low, high, n: the CSV columns of one estimate (NaN, not 0, where undefined)."""
        return [self.value, self.low, self.high, self.n]


NAN = float("nan")


def proportion(k: int, n: int) -> Estimate:
    """k of n with the Wilson score interval."""
    if not 0 <= k <= n:
        raise ValueError(f"{k} successes of {n} trials")
    if n == 0:
        return Estimate(NAN, NAN, NAN, 0, "Wilson")
    ci = stats.binomtest(k, n).proportion_ci(LEVEL, method="wilson")
    return Estimate(k / n, float(ci.low), float(ci.high), n, "Wilson")


def rate(flags: Sequence[bool]) -> Estimate:
    """The fraction of true flags, with its Wilson interval."""
    return proportion(int(sum(bool(f) for f in flags)), len(flags))


def bootstrap(values: Sequence[float], statistic: str = "mean") -> Estimate:
    """Mean or median of `values` with a BCa bootstrap interval (none below `BOOTSTRAP_MIN_N`
    values). Non-finite values are refused: a missing measurement must be left out by the caller,
    visibly, never averaged in as 0 or NaN."""
    fn: Callable[..., float] = {"mean": np.mean, "median": np.median}[statistic]
    x = np.asarray(list(values), dtype=float)
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{int(np.sum(~np.isfinite(x)))} non-finite values in a {statistic}")
    if x.size == 0:
        return Estimate(NAN, NAN, NAN, 0, f"bootstrap {statistic}")
    value = float(fn(x))
    if x.size < BOOTSTRAP_MIN_N:
        return Estimate(value, NAN, NAN, int(x.size), f"bootstrap {statistic}")
    if np.all(x == x[0]):
        return Estimate(value, value, value, int(x.size), f"bootstrap {statistic}")
    low = high = NAN
    for method in ("BCa", "percentile"):  # BCa is undefined for some degenerate resamples
        with np.errstate(all="ignore"):
            ci = stats.bootstrap((x,), fn, n_resamples=RESAMPLES, confidence_level=LEVEL, method=method,
                                 rng=np.random.default_rng(SEED)).confidence_interval
        low, high = float(ci.low), float(ci.high)
        if math.isfinite(low) and math.isfinite(high):
            break
    return Estimate(value, low, high, int(x.size), f"bootstrap {statistic}")


@dataclass(frozen=True)
class Test:
    """A test's result: what it compared, its statistic, its two-sided p-value and n."""

    name: str
    statistic: float
    p: float
    n: int

    @property
    def significant(self) -> bool:
        return math.isfinite(self.p) and self.p < ALPHA

    def cell(self) -> str:
        if not math.isfinite(self.p):
            return f"{self.name}: not testable (n {self.n})"
        return f"{self.name}: p = {self.p:.3g} (n {self.n})"


def fisher(k1: int, n1: int, k2: int, n2: int) -> Test:
    """Fisher's exact test of two independent rates k1/n1 and k2/n2."""
    if min(n1, n2) == 0:
        return Test("Fisher's exact", NAN, NAN, n1 + n2)
    res = stats.fisher_exact([[k1, n1 - k1], [k2, n2 - k2]])
    return Test("Fisher's exact", float(res.statistic), float(res.pvalue), n1 + n2)


def mcnemar(a: Sequence[bool], b: Sequence[bool]) -> Test:
    """McNemar's exact test of two paired 0/1 outcomes (pair i: a[i], b[i]): a binomial test of the
    discordant pairs; the statistic is the number of pairs where only b succeeded."""
    if len(a) != len(b):
        raise ValueError(f"paired samples of {len(a)} and {len(b)}")
    only_b = sum(1 for x, y in zip(a, b) if y and not x)
    only_a = sum(1 for x, y in zip(a, b) if x and not y)
    if only_a + only_b == 0:
        return Test("McNemar exact", 0.0, 1.0 if a else NAN, len(a))
    return Test("McNemar exact", float(only_b), float(stats.binomtest(only_b, only_a + only_b).pvalue), len(a))


def signed_rank(a: Sequence[float], b: Sequence[float]) -> Test:
    """Wilcoxon signed-rank test of paired scores (b - a); zero differences are dropped (scipy's
    'wilcox'), and all-zero differences give p = 1."""
    if len(a) != len(b):
        raise ValueError(f"paired samples of {len(a)} and {len(b)}")
    d = np.asarray(b, dtype=float) - np.asarray(a, dtype=float)
    if d.size == 0:
        return Test("Wilcoxon signed-rank", NAN, NAN, 0)
    if np.all(d == 0):
        return Test("Wilcoxon signed-rank", 0.0, 1.0, int(d.size))
    res = stats.wilcoxon(d)
    return Test("Wilcoxon signed-rank", float(res.statistic), float(res.pvalue), int(d.size))


def mann_whitney(a: Sequence[float], b: Sequence[float]) -> Test:
    """Mann-Whitney U test of two independent samples (exact where scipy can, tie-corrected otherwise)."""
    if not len(a) or not len(b):
        return Test("Mann-Whitney U", NAN, NAN, len(a) + len(b))
    if len(set(a) | set(b)) == 1:
        return Test("Mann-Whitney U", NAN, 1.0, len(a) + len(b))
    res = stats.mannwhitneyu(a, b, alternative="two-sided")
    return Test("Mann-Whitney U", float(res.statistic), float(res.pvalue), len(a) + len(b))


def paper_rank_sum(a: Sequence[float], b: Sequence[float]) -> Test:
    """The paper's test: Wilcoxon rank-sum (`scipy.stats.ranksums`), no tie correction."""
    name = "rank-sum (the paper's test)"
    if not len(a) or not len(b):
        return Test(name, NAN, NAN, len(a) + len(b))
    if len(set(a) | set(b)) == 1:
        return Test(name, 0.0, 1.0, len(a) + len(b))
    res = stats.ranksums(a, b)
    return Test(name, float(res.statistic), float(res.pvalue), len(a) + len(b))


def trend(setting: Sequence[float], outcome: Sequence[float]) -> Test:
    """Permutation test of the linear trend of `outcome` on `setting`: the Pearson correlation of
    the two, outcomes permuted over the trials (`scipy.stats.pearsonr` with a `PermutationMethod`:
    every arrangement while there are at most 9,999, else 9,999 seeded random ones, p then within
    about ±0.005 of the exact value near 0.05). For a 0/1 outcome this is the Cochran-Armitage test
    conditional on the number of successes; the statistic (the correlation) has the trend's sign."""
    x, y = np.asarray(setting, dtype=float), np.asarray(outcome, dtype=float)
    if x.shape != y.shape:
        raise ValueError(f"{x.size} settings for {y.size} outcomes")
    binary = y.size > 0 and bool(np.all(np.isin(y, (0.0, 1.0))))
    name = "Cochran-Armitage trend (permutation)" if binary else "linear trend (permutation)"
    if y.size < 3 or np.all(x == x[0]):
        return Test(name, NAN, NAN, int(y.size))
    if np.all(y == y[0]):
        return Test(name, 0.0, 1.0, int(y.size))
    res = stats.pearsonr(x, y, method=stats.PermutationMethod(n_resamples=RESAMPLES, rng=np.random.default_rng(SEED)))
    return Test(name, float(res.statistic), float(res.pvalue), int(y.size))


def trend_words(what: str, over: str, test: Test, first: Estimate, last: Estimate) -> str:
    """What a trend test lets a report say: "falls"/"rises" only at p < 0.05, with both ends' intervals."""
    ends = f"{first.cell()} → {last.cell()}"
    if test.significant:
        verb = "falls" if test.statistic < 0 else "rises"
        return f"{what} {verb} with {over} ({ends}; {test.cell()})"
    return f"no trend of {what} with {over} is shown ({ends}; {test.cell()})"
