"""The text of one comparison of two methods as the result files store it (the dict of
``backtests.stats.compare``: ``diff_of_means``, ``bootstrap``, ``prob_improvement``,
``welch``), for every page that shows one: Table I's note, the perturbation suite and the
walk-forward."""

from __future__ import annotations

from dataclasses import dataclass

NA = "n/a"


@dataclass(frozen=True)
class ComparisonCells:
    """One comparison (method minus baseline) as text, ``"n/a"`` where a number is missing.

    Attributes:
        diff: the difference of the means, ``"+0.123"``.
        interval: its bootstrap interval, ``"[-0.010, +0.250]"``.
        p_better: P(method > baseline), rliable's probability of improvement, ``"0.80"``.
        welch_p: Welch's p-value, ``"0.0312"``.
    """

    diff: str
    interval: str
    p_better: str
    welch_p: str

    @classmethod
    def of(cls, c: dict) -> ComparisonCells:
        d, p = c.get("diff_of_means"), c.get("prob_improvement")
        bs, w = c.get("bootstrap") or {}, (c.get("welch") or {}).get("p_value")
        return cls(diff=NA if d is None else f"{d:+.3f}",
                   interval=(NA if bs.get("low") is None
                             else f"[{bs['low']:+.3f}, {bs['high']:+.3f}]"),
                   p_better=NA if p is None else f"{p:.2f}",
                   welch_p=NA if w is None else f"{w:.3g}")

    def diff_with_interval(self) -> str:
        """``"+0.123 [-0.010, +0.250]"``; ``"n/a"`` without a difference."""
        return NA if self.diff == NA else f"{self.diff} {self.interval}"
