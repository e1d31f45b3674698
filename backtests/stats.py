"""Statistics across seeds: mean and sample standard deviation, Welch's t-test, a
percentile bootstrap interval of a difference of means, and rliable's probability of
improvement P(X > Y) with its bootstrap interval; :func:`compare` gives all of them for one
comparison of two methods. Inputs are one value per run (seed), e.g. each run's summed test
PnL; nothing here knows where they came from. Where the same seed means the same start for
both methods (e.g. one initial network), :func:`compare_paired` compares them
seed by seed.

See docs/robustness.md."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np


def mean_std(values: Iterable) -> dict:
    """``{"mean", "std", "n"}`` of the finite values (None skipped): the sample std
    (ddof 1; None with a single value); mean and std None with no value."""
    v = np.asarray([x for x in values if x is not None], np.float64)
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if len(v) > 1 else None,
            "n": int(len(v))}


def format_mean_std(ms: dict, digits: int = 3, scale: float = 1.0) -> str:
    """``"m ± s"`` of a :func:`mean_std` dict (times ``scale``): ``"m"`` without a std,
    ``"n/a"`` without a mean."""
    if ms.get("mean") is None:
        return "n/a"
    if ms.get("std") is None:
        return f"{scale * ms['mean']:.{digits}f}"
    return f"{scale * ms['mean']:.{digits}f} ± {scale * ms['std']:.{digits}f}"


def welch_t(a, b) -> dict:
    """Welch's unequal-variance t-test of mean(b) - mean(a); NaN-free dict (None where a
    group has fewer than 2 values or both have zero variance)."""
    from scipy import stats

    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if len(a) < 2 or len(b) < 2 or (a.var() == 0 and b.var() == 0):
        return {"t": None, "df": None, "p_value": None}
    res = stats.ttest_ind(b, a, equal_var=False)
    va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
    df = (va + vb) ** 2 / (va ** 2 / (len(a) - 1) + vb ** 2 / (len(b) - 1))
    return {"t": float(res.statistic), "df": float(df), "p_value": float(res.pvalue)}


def bootstrap_diff(a, b, n_boot: int = 10_000, level: float = 0.95, seed: int = 0) -> dict:
    """Percentile bootstrap interval of mean(b) - mean(a), resampling the seeds of each
    group with replacement (seeded: same inputs, same interval)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if len(a) == 0 or len(b) == 0:
        return {"low": None, "high": None, "level": level, "n_boot": n_boot}
    rng = np.random.default_rng(seed)
    ma = a[rng.integers(0, len(a), (n_boot, len(a)))].mean(axis=1)
    mb = b[rng.integers(0, len(b), (n_boot, len(b)))].mean(axis=1)
    lo, hi = np.quantile(mb - ma, [(1 - level) / 2, (1 + level) / 2])
    return {"low": float(lo), "high": float(hi), "level": level, "n_boot": n_boot}


def prob_improvement(a, b) -> float | None:
    """rliable's probability of improvement P(Y > X) of method ``b`` over ``a`` (one value
    per run each): the share of all (run of b, run of a) pairs in which b's value is larger,
    ties counting 1/2, i.e. the Mann-Whitney U statistic of b over a divided by n_a n_b
    (Agarwal et al. 2021; one task). 0.5: no difference; None if a group is empty."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if len(a) == 0 or len(b) == 0:
        return None
    diff = b[:, None] - a[None, :]
    return float(((diff > 0).sum() + 0.5 * (diff == 0).sum()) / diff.size)


def bootstrap_prob_improvement(a, b, n_boot: int = 10_000, level: float = 0.95,
                               seed: int = 0) -> dict:
    """Percentile bootstrap interval of :func:`prob_improvement`, resampling the runs of each
    group with replacement (rliable's stratified bootstrap for one task; seeded)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if len(a) == 0 or len(b) == 0:
        return {"low": None, "high": None, "level": level, "n_boot": n_boot}
    rng = np.random.default_rng(seed)
    ra = a[rng.integers(0, len(a), (n_boot, len(a)))]            # (B, n_a)
    rb = b[rng.integers(0, len(b), (n_boot, len(b)))]            # (B, n_b)
    diff = rb[:, :, None] - ra[:, None, :]
    p = ((diff > 0).sum(axis=(1, 2)) + 0.5 * (diff == 0).sum(axis=(1, 2))) / (
        len(a) * len(b))
    lo, hi = np.quantile(p, [(1 - level) / 2, (1 + level) / 2])
    return {"low": float(lo), "high": float(hi), "level": level, "n_boot": n_boot}


def compare(a, b, n_boot: int = 10_000, level: float = 0.95, seed: int = 0) -> dict:
    """Everything a comparison of method ``b`` with baseline ``a`` reports (one value per
    run, e.g. per seed; None and NaN dropped): ``n_a``, ``n_b``, ``mean_a``, ``mean_b``,
    ``diff_of_means`` (mean b - mean a), ``bootstrap`` (its seeded percentile interval,
    :func:`bootstrap_diff`), ``prob_improvement`` (P(b > a), :func:`prob_improvement`) with
    its interval ``prob_improvement_ci``, and ``welch`` (:func:`welch_t`). JSON-able."""
    def clean(v):
        v = np.asarray([x for x in v if x is not None], np.float64)
        return v[np.isfinite(v)]

    a, b = clean(a), clean(b)
    both = len(a) > 0 and len(b) > 0
    return {"n_a": int(len(a)), "n_b": int(len(b)),
            "mean_a": float(a.mean()) if len(a) else None,
            "mean_b": float(b.mean()) if len(b) else None,
            "diff_of_means": float(b.mean() - a.mean()) if both else None,
            "bootstrap": bootstrap_diff(a, b, n_boot, level, seed),
            "prob_improvement": prob_improvement(a, b),
            "prob_improvement_ci": bootstrap_prob_improvement(a, b, n_boot, level, seed),
            "welch": welch_t(a, b)}


def compare_paired(a: dict, b: dict, n_boot: int = 10_000, level: float = 0.95,
                   seed: int = 0) -> dict:
    """Method ``b`` against baseline ``a`` seed by seed (``{seed: value}`` each; only the
    seeds both have, None and NaN dropped): ``n``, ``seeds``, ``mean_diff`` (the mean of b -
    a over the shared seeds), ``bootstrap`` (the seeded percentile interval of that mean,
    resampling the seeds' differences), ``n_better`` / ``n_worse`` / ``n_tied`` (seeds where
    b is above, below or equal to a) and ``t_test`` (the paired t-test; None with fewer
    than 2 seeds or differences all equal). JSON-able. Pairing removes the spread that both
    methods share through their seed, which the unpaired :func:`compare` counts as noise."""
    from scipy import stats

    def ok(x) -> bool:
        return x is not None and bool(np.isfinite(x))

    keys = sorted(k for k in a if k in b and ok(a[k]) and ok(b[k]))
    d = np.asarray([float(b[k]) - float(a[k]) for k in keys], np.float64)
    out = {"n": int(len(d)), "seeds": [str(k) for k in keys],
           "mean_diff": float(d.mean()) if len(d) else None,
           "n_better": int((d > 0).sum()), "n_worse": int((d < 0).sum()),
           "n_tied": int((d == 0).sum())}
    if len(d):
        rng = np.random.default_rng(seed)
        means = d[rng.integers(0, len(d), (n_boot, len(d)))].mean(axis=1)
        lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
        out["bootstrap"] = {"low": float(lo), "high": float(hi), "level": level,
                            "n_boot": n_boot}
    else:
        out["bootstrap"] = {"low": None, "high": None, "level": level, "n_boot": n_boot}
    if len(d) >= 2 and d.var() > 0:
        res = stats.ttest_1samp(d, 0.0)
        out["t_test"] = {"t": float(res.statistic), "df": int(len(d) - 1),
                         "p_value": float(res.pvalue)}
    else:
        out["t_test"] = {"t": None, "df": None, "p_value": None}
    return out


def comparison_text(c: dict, digits: int = 3) -> str:
    """One line of :func:`compare`'s numbers: difference, interval, P(b > a), Welch p."""
    if c["diff_of_means"] is None:
        return "n/a (a method has no runs)"
    bs, pi, w = c["bootstrap"], c["prob_improvement_ci"], c["welch"]
    p = "n/a" if w["p_value"] is None else f"{w['p_value']:.3g}"
    return (f"{c['diff_of_means']:+.{digits}f} [{bs['low']:+.{digits}f}, "
            f"{bs['high']:+.{digits}f}], P(better) {c['prob_improvement']:.2f} "
            f"[{pi['low']:.2f}, {pi['high']:.2f}], Welch p {p}")


def paired_text(c: dict | None, digits: int = 3) -> str:
    """:func:`compare_paired`'s numbers as ``"+0.123 [-0.010, +0.250] (3/1/1)"``: the mean
    per-seed difference, its interval and the seeds above / below / equal to the
    baseline; ``"n/a"`` without a shared seed."""
    if not c or c.get("mean_diff") is None:
        return "n/a"
    bs = c["bootstrap"]
    return (f"{c['mean_diff']:+.{digits}f} [{bs['low']:+.{digits}f}, "
            f"{bs['high']:+.{digits}f}] ({c['n_better']}/{c['n_worse']}/{c['n_tied']})")
