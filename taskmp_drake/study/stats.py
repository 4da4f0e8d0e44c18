"""Statistics over trials: mean, median, 95 % bootstrap interval, failure rate; verdicts.

Every reported cell of a study is a set of per-trial errors (one number per trial). Besides the
mean (the thesis reports means) and the median, a cell gives a 95 % percentile bootstrap interval
of the mean over trials (``N_BOOT`` resamples of the trials with replacement, a fixed seed, so the
interval is reproducible from ``results.csv``) and a *failure rate*: the share of trials whose
error exceeds ``FAILURE_FACTOR`` times the cell's median -- the single trials in which a gate
sends points across a jump of the posture map and dominates the mean.

A claim "A is lower than B" is judged on the paired trials (same seeds) by the bootstrap interval
of the mean log ratio log(a_t / b_t): *holds* if the interval lies below 0, *fails* if above,
*not resolved at n trials* otherwise
(and always below ``MIN_TRIALS`` = 5 trials). The log ratio asks "lower in the typical trial" and is not
swamped by one failed trial.
"""

import math

import numpy as np

N_BOOT = 2000
BOOT_SEED = 0
FAILURE_FACTOR = 10.0
LEVEL = 0.95

STATS = ("n", "mean", "median", "ci_low", "ci_high", "failure_rate")


def bootstrap_mean_interval(values, n_boot=N_BOOT, seed=BOOT_SEED, level=LEVEL):
    """Percentile bootstrap interval of the mean of ``values`` (1-D), reproducible under ``seed``."""
    v = np.asarray(values, dtype=float)
    if v.ndim != 1 or v.size == 0:
        raise ValueError(f"values must be a non-empty 1-D array, got shape {v.shape}")
    if v.size == 1:
        return float(v[0]), float(v[0])
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, v.size, size=(n_boot, v.size))
    means = v[idx].mean(axis=1)
    a = (1.0 - level) / 2.0
    lo, hi = np.quantile(means, [a, 1.0 - a])
    return float(lo), float(hi)


def failure_rate(values, factor=FAILURE_FACTOR):
    """Share of values above ``factor`` times their median."""
    v = np.asarray(values, dtype=float)
    return float(np.mean(v > factor * np.median(v)))


def describe(values):
    """``{"n", "mean", "median", "ci_low", "ci_high", "failure_rate"}`` of per-trial values."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if v.size == 0:
        return None
    lo, hi = bootstrap_mean_interval(v)
    return {"n": int(v.size), "mean": float(v.mean()), "median": float(np.median(v)),
            "ci_low": lo, "ci_high": hi, "failure_rate": failure_rate(v)}


def compare(a, b):
    """Paired comparison of per-trial errors ``a`` and ``b`` (equal length, same trials).

    Returns
    -------
    dict
        ``n``, ``ratio`` (geometric mean of a / b), ``ratio_low``, ``ratio_high`` (its 95 %
        bootstrap interval) and ``verdict`` for the claim "a is lower than b".
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    if a.shape != b.shape or a.ndim != 1 or a.size == 0:
        raise ValueError(f"a and b must be 1-D of equal, non-zero length, got {a.shape}, {b.shape}")
    if np.any(a <= 0) or np.any(b <= 0):
        raise ValueError("errors must be positive for a log ratio")
    d = np.log(a) - np.log(b)
    lo, hi = bootstrap_mean_interval(d)
    return {"n": int(d.size), "ratio": float(np.exp(d.mean())), "ratio_low": float(np.exp(lo)),
            "ratio_high": float(np.exp(hi)), "verdict": verdict(lo, hi, d.size)}


MIN_TRIALS = 5  # below this a percentile bootstrap interval is too narrow to judge by


def verdict(lo, hi, n):
    """The verdict of "a lower than b" from the interval [lo, hi] of the mean log ratio."""
    if n < MIN_TRIALS:
        return f"not resolved ({n} trial{'s' if n != 1 else ''} < {MIN_TRIALS})"
    if hi < 0:
        return "holds"
    if lo > 0:
        return "fails"
    return f"not resolved at {n} trials"
