"""Table I of the paper: PnL and trader metrics across seeds, per method (one lambda),
and the test-PnL comparison of each contractive method with the baseline (Welch t-test,
bootstrap interval), from per-run summary dicts; as JSON and Markdown.

PnL units: Eq. 6 PnL (additive sum of per-bar returns on one unit of notional per pair),
summed over the pairs of the panel; 0.10 = 10 % of one unit. Which return (log or simple)
is in the table's ``units`` (from the runs' ``returns``).

Collapse diagnostics beside the PnL (mean ± std across seeds): the actor's |z|, the
policy's entropy and the penalty-to-loss ratio at the end of training (each run's
``diagnostics``), and the share of test bars long, short and flat. References (no seeds):
buy-and-hold, the one-bar momentum rule, flat and perfect foresight on the same panel and
costs, when given.

See docs/experiments.md.
"""

from __future__ import annotations

from pathlib import Path

from backtests.json_safe import write_json
from backtests.stats import compare, mean_std
from backtests.stats import format_mean_std as _pm
from data_pipeline.atomic import write_text_atomic

TABLE_JSON = "table1.json"
TABLE_MD = "table1.md"
# Metrics of the backtester carried into the table (mean +- std across seeds per method).
TABLE_METRICS: tuple[str, ...] = ("total_pnl", "sharpe", "max_drawdown", "n_trades",
                                  "flip_rate", "long_exposure", "short_exposure",
                                  "exposure")
# Training diagnostics of each run (tradelab.experiments.trading.diagnostics), mean +- std.
DIAGNOSTICS: tuple[str, ...] = ("z_abs", "entropy", "penalty_ratio", "penalty_actor_ratio")
# Reference strategies' display names, in table order.
REFERENCE_NAMES: dict[str, str] = {"buy_and_hold": "buy-and-hold",
                                   "momentum": "one-bar momentum", "flat": "flat",
                                   "perfect_foresight": "perfect foresight (look-ahead)"}


def method_name(lam: float) -> str:
    """The table's name of the method with contractive weight ``lam`` (0: baseline)."""
    return "PPO-LSTM" if lam == 0 else f"PPO-LSTM contractive (lambda={lam:g})"


def table_one(summaries: list[dict], references: dict | None = None,
              returns: str | None = None) -> dict:
    """Table I across seeds from run summaries (one dict per run, as
    :func:`tradelab.experiments.trading.grid.train_and_evaluate` returns: ``lam``, ``seed``,
    ``train_pnl``, ``test_pnl`` and each split's overall backtest metrics under ``train``
    and ``test``).

    Per method (one lambda): ``seeds``, mean/std of the summed train and test PnL, and
    mean/std of each metric of :data:`TABLE_METRICS` on both splits and of each of
    :data:`DIAGNOSTICS`. Per contractive method, the comparison of its test PnL with the
    baseline (lambda 0, else the smallest lambda): difference of means, Welch t-test and a
    95 % bootstrap interval. ``references``: ``{name: {"train": overall metrics, "test":
    ...}}`` of the reference strategies (:data:`REFERENCE_NAMES`), carried into the table.
    ``returns``: the reading of Eq. 6's return the PnL is in (for ``units``).
    """
    by_lam: dict[float, list[dict]] = {}
    for s in summaries:
        by_lam.setdefault(float(s["lam"]), []).append(s)
    methods = []
    for lam in sorted(by_lam):
        runs = sorted(by_lam[lam], key=lambda s: s["seed"])
        row = {"method": method_name(lam), "lam": lam, "seeds": [r["seed"] for r in runs],
               "train_pnl": mean_std(r.get("train_pnl") for r in runs),
               "test_pnl": mean_std(r.get("test_pnl") for r in runs)}
        for split in ("train", "test"):
            row[split] = {m: mean_std(r.get(split, {}).get(m) for r in runs)
                          for m in TABLE_METRICS}
        row["diagnostics"] = {d: mean_std(r.get("diagnostics", {}).get(d) for r in runs)
                              for d in DIAGNOSTICS}
        row["per_seed"] = {str(r["seed"]): {"train_pnl": r.get("train_pnl"),
                                            "test_pnl": r.get("test_pnl"),
                                            **{d: r.get("diagnostics", {}).get(d)
                                               for d in DIAGNOSTICS}} for r in runs}
        methods.append(row)
    comparisons = []
    if len(by_lam) > 1:
        base = 0.0 if 0.0 in by_lam else min(by_lam)

        def test_pnls(lam):
            return [r["test_pnl"] for r in by_lam[lam] if r.get("test_pnl") is not None]

        a = test_pnls(base)
        for lam in sorted(by_lam):
            if lam == base:
                continue
            b = test_pnls(lam)
            comparisons.append({
                "baseline": method_name(base), "method": method_name(lam),
                "metric": "test_pnl", **compare(a, b)})
    refs = []
    for name, label in REFERENCE_NAMES.items():
        if references and name in references:
            r = references[name]
            refs.append({"name": name, "method": label,
                         "train": {m: r.get("train", {}).get(m) for m in TABLE_METRICS},
                         "test": {m: r.get("test", {}).get(m) for m in TABLE_METRICS}})
    on = f" on {returns} returns" if returns else ""
    return {"methods": methods, "comparisons": comparisons, "references": refs,
            "returns": returns, "return_reading": returns,
            "units": f"Eq. 6 PnL{on} summed over pairs (additive, one unit of notional per "
                     "pair)"}


def _one(x, digits: int = 3) -> str:
    return "n/a" if x is None else f"{x:.{digits}f}"


def _shares(t: dict) -> str:
    """long / short / flat shares of bars, in percent (means across seeds)."""
    def mean(v):
        return v.get("mean") if isinstance(v, dict) else v

    long_, short, expo = (mean(t.get(k)) for k in ("long_exposure", "short_exposure",
                                                   "exposure"))
    if long_ is None or short is None or expo is None:
        return "n/a"
    return f"{100 * long_:.0f} / {100 * short:.0f} / {100 * (1 - expo):.0f}"


def table_markdown(table: dict, synthetic: bool = False) -> str:
    """Table I as Markdown (mean ± std across seeds) with the collapse diagnostics and the
    references, plus the test-PnL comparison."""
    lines = []
    if synthetic:
        lines += ["**SYNTHETIC data** (the built-in synthetic market, not an exchange).", ""]
    lines += ["| method | seeds | train PnL | test PnL | test Sharpe | "
              "test max drawdown (PnL) | test trades (round trips) | test flip rate | "
              "test long / short / flat % | actor abs(z) | "
              "entropy | penalty / loss | penalty / actor loss |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for m in table["methods"]:
        t = m["test"]
        d = m.get("diagnostics", {})
        empty = {"mean": None, "std": None}
        lines.append(f"| {m['method']} | {len(m['seeds'])} | {_pm(m['train_pnl'])} | "
                     f"{_pm(m['test_pnl'])} | {_pm(t['sharpe'], 2)} | "
                     f"{_pm(t['max_drawdown'])} | {_pm(t['n_trades'], 0)} | "
                     f"{_pm(t['flip_rate'], 4)} | {_shares(t)} | "
                     f"{_pm(d.get('z_abs', empty))} | {_pm(d.get('entropy', empty))} | "
                     f"{_pm(d.get('penalty_ratio', empty), 4)} | "
                     f"{_pm(d.get('penalty_actor_ratio', empty), 3)} |")
    for r in table.get("references", []):
        t = r["test"]
        lines.append(f"| {r['method']} | - | {_one(r['train'].get('total_pnl'))} | "
                     f"{_one(t.get('total_pnl'))} | {_one(t.get('sharpe'), 2)} | "
                     f"{_one(t.get('max_drawdown'))} | {_one(t.get('n_trades'), 0)} | "
                     f"{_one(t.get('flip_rate'), 4)} | {_shares(t)} | - | - | - | - |")
    lines += ["", f"PnL: {table['units']}; mean ± sample std (ddof 1) across seeds. "
                  "abs(z), entropy (ln 3 = 1.099 is a uniform policy), penalty / loss "
                  "(lambda L_contractive / abs(PPO loss), value loss included) and "
                  "penalty / actor loss (lambda L_contractive / abs(L_clip - c2 entropy)): "
                  "means over each run's last epochs."]
    for c in table["comparisons"]:
        w, bs = c["welch"], c["bootstrap"]
        diff = "n/a" if c["diff_of_means"] is None else f"{c['diff_of_means']:+.3f}"
        welch = ("n/a (needs >= 2 seeds per method)" if w["t"] is None
                 else f"t = {w['t']:.2f}, df = {w['df']:.1f}, p = {w['p_value']:.3g}")
        ci = ("n/a" if bs["low"] is None
              else f"[{bs['low']:+.3f}, {bs['high']:+.3f}]")
        lines += ["", f"Test PnL, {c['method']} minus {c['baseline']}: {diff}; Welch {welch}; "
                      f"{int(bs['level'] * 100)} % bootstrap interval {ci} "
                      f"({bs['n_boot']} resamples of the seeds){_p_better(c)}."]
    return "\n".join(lines) + "\n"


def _p_better(c: dict) -> str:
    """'; P(better) 0.20 [0.00, 0.60]' from a comparison, '' where it has none."""
    p, ci = c.get("prob_improvement"), c.get("prob_improvement_ci") or {}
    if p is None:
        return ""
    return f"; P(better) {p:.2f} [{ci['low']:.2f}, {ci['high']:.2f}]"


def write_table(table: dict, root: str | Path, synthetic: bool = False) -> tuple[Path, Path]:
    """Write ``table1.json`` and ``table1.md`` into the experiment folder ``root``
    (atomically); ``synthetic`` labels the Markdown table as synthetic data."""
    root = Path(root)
    j = write_json(root / TABLE_JSON, table)
    md = root / TABLE_MD
    write_text_atomic(md, table_markdown(table, synthetic))
    return j, md
