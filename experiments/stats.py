"""The statistics of a paired comparison over seeds (results/README.md declares how they are used).

Paired by seed, the difference of a metric between two variants: exact sign-flip permutation tests
(every one of the 2^n flips), the interval that inverts that test, an exact sign test, Holm's
correction over several comparisons, and the smallest difference n pairs detect. Across runs,
rliable's interquartile mean, probability of improvement and performance profiles with stratified
bootstrap intervals (Agarwal et al., 2021). Pure functions of arrays; the report (report.py) reads
the runs and writes the tables and plots.
"""

from __future__ import annotations

import functools
import itertools
from dataclasses import dataclass

import numpy as np

ALPHA = 0.05
POWER = 0.8
REPS = 5_000  # bootstrap resamples for rliable's intervals (each is a Python call: ~1.5 ms)
PROFILE_REPS = 1_000
SEED = 0  # of the bootstraps, so that a report is rebuilt identically


def _signs(n: int) -> np.ndarray:
    """Every assignment of signs to n pairs: a (2^n, n) array of +-1."""
    return np.array(list(itertools.product((1.0, -1.0), repeat=n)))


def sign_flip_p(diffs: np.ndarray, shift: float = 0.0) -> float:
    """Exact two-sided p of the mean paired difference against `shift`: the share of the 2^n sign
    flips of (diffs - shift) whose mean is at least as far from 0 as the observed one (the
    permutation distribution is symmetric, so this is scipy.stats.permutation_test's two-sided p)."""
    x = np.asarray(diffs, dtype=float) - shift
    null = _signs(len(x)) @ x / len(x)
    observed = abs(x.mean())
    return float(np.mean(np.abs(null) >= observed * (1 - 1e-12)))


def sign_flip_interval(diffs: np.ndarray, alpha: float = ALPHA, tol: float = 1e-6) -> tuple[float, float]:
    """The 1 - alpha interval of the mean difference that inverts the sign-flip test: the shifts it does
    not reject at alpha. Each end is found by bisection between the mean (never rejected) and a shift
    beyond every difference (always rejected, as all flips of same-signed values are as far out)."""
    d = np.asarray(diffs, dtype=float)
    m, span = float(d.mean()), float(d.max() - d.min()) + 1.0

    def edge(far: float) -> float:
        inside, out = m, far
        while abs(out - inside) > tol * span:
            mid = (inside + out) / 2
            if sign_flip_p(d, mid) >= alpha:
                inside = mid
            else:
                out = mid
        return inside

    return edge(float(d.min()) - span), edge(float(d.max()) + span)


def sign_test_p(diffs: np.ndarray) -> float:
    """Exact two-sided sign test: how many pairs are above 0, ties left out (scipy.stats.binomtest)."""
    from scipy.stats import binomtest

    d = np.asarray(diffs, dtype=float)
    d = d[d != 0]
    return float(binomtest(int((d > 0).sum()), len(d)).pvalue) if len(d) else 1.0


def holm(pvalues: list[float]) -> list[float]:
    """Holm's step-down adjustment, in the order given."""
    order = np.argsort(pvalues, kind="stable")
    m = len(pvalues)
    out, running = [0.0] * m, 0.0
    for rank, k in enumerate(order):
        running = max(running, min(1.0, (m - rank) * pvalues[k]))
        out[k] = running
    return out


def detectable(sd: float, n: int, alpha: float = ALPHA, power: float = POWER) -> float:
    """The smallest mean paired difference a two-sided paired t-test of n pairs detects with `power`
    at `alpha`, for paired differences of standard deviation `sd` (the noncentral t)."""
    from scipy.optimize import brentq
    from scipy.stats import nct, t

    if n < 2 or sd <= 0:
        return float("nan")
    crit = t.ppf(1 - alpha / 2, n - 1)

    def short_of(nc: float) -> float:  # the noncentrality delta / (sd / sqrt(n))
        far_tail = float(np.nan_to_num(nct.cdf(-crit, n - 1, nc)))  # ~0 for nc > 0, NaN where it underflows
        return float(nct.sf(crit, n - 1, nc)) + far_tail - power

    return float(brentq(short_of, 0.0, 30.0)) * sd / np.sqrt(n)  # power(30) = 1 for any n >= 2


@dataclass(frozen=True)
class Paired:
    """One comparison of variant a against variant b on the seeds both have."""

    seeds: tuple[int, ...]
    diffs: np.ndarray  # a - b, per seed
    p: float
    low: float
    high: float
    sign_p: float
    detectable: float

    @property
    def mean(self) -> float:
        return float(self.diffs.mean())

    @property
    def sd(self) -> float:
        return float(self.diffs.std(ddof=1)) if len(self.diffs) > 1 else float("nan")


def paired(a: dict[int, float], b: dict[int, float], alpha: float = ALPHA, power: float = POWER) -> Paired | None:
    """a - b over their common seeds ({seed: metric}); None with fewer than 2 of them."""
    seeds = tuple(sorted(a.keys() & b.keys()))
    if len(seeds) < 2:
        return None
    d = np.array([a[s] - b[s] for s in seeds])
    low, high = sign_flip_interval(d, alpha)
    sd = float(d.std(ddof=1))
    return Paired(seeds, d, sign_flip_p(d), low, high, sign_test_p(d), detectable(sd, len(d), alpha, power))


# --- rliable: across runs, one task ---------------------------------------------------------------

def _scores(values: list[float] | tuple[float, ...]) -> np.ndarray:
    return np.asarray(values, dtype=float).reshape(-1, 1)  # rliable's (runs, tasks)


def iqm(by_variant: dict[str, list[float]], reps: int | None = None) -> dict[str, tuple[float, float, float]]:
    """{variant: (IQM, low, high)}: the interquartile mean over runs with its 95% stratified bootstrap
    interval (rliable.library.get_interval_estimates, percentile)."""
    from rliable import library, metrics

    out = {}
    for k, v in by_variant.items():
        # rliable's resampling draws from numpy's global generator, one variant after another: seeded
        # per variant, an interval depends on that variant's runs alone, not on which others are listed.
        np.random.seed(SEED)
        point, ci = library.get_interval_estimates({k: _scores(v)}, lambda s: np.array([metrics.aggregate_iqm(s)]),
                                                   reps=reps or REPS)
        out[k] = (float(point[k][0]), float(ci[k][0][0]), float(ci[k][1][0]))
    return out


@functools.lru_cache(maxsize=64)
def improvement(x: tuple[float, ...], y: tuple[float, ...], reps: int | None = None) -> tuple[float, float, float]:
    """P(X > Y) (rliable: over every pair of a run of X and a run of Y, 1 if X's is higher, 1/2 if
    equal) with its 95% stratified bootstrap interval."""
    from rliable import library, metrics

    np.random.seed(SEED)
    point, ci = library.get_interval_estimates({"x,y": (_scores(x), _scores(y))},
                                               metrics.probability_of_improvement, reps=reps or REPS)
    low, high = np.ravel(ci["x,y"])
    return float(point["x,y"]), float(low), float(high)


def profiles(by_variant: dict[str, list[float]], taus: np.ndarray, reps: int | None = None) -> dict[str, tuple]:
    """{variant: (fraction of runs above each tau, low, high)}: rliable's performance profiles with
    95% stratified bootstrap bands."""
    from rliable import library

    out = {}
    for k, v in by_variant.items():
        np.random.seed(SEED)  # per variant, as in iqm
        prof, cis = library.create_performance_profile({k: _scores(v)}, taus, reps=reps or PROFILE_REPS)
        out[k] = (np.asarray(prof[k]), np.asarray(cis[k][0]), np.asarray(cis[k][1]))
    return out
