"""Page size of the run dashboard for a full-size experiment: 14 pairs x ~40,000 hourly
bars (the paper's 2017-08 .. 2022-02 on the full synthetic market), 2 methods x 5 seeds.

Training 10 full runs takes hours, so the result files are written by the real
evaluation/backtest code (:func:`backtests.evaluation.evaluate_positions`) from stand-in
positions (a noisy momentum rule, seeded per run), and the training curves / shift summary
are stand-in numbers of the real shapes (2000 epochs, 31 shifts). The page is then built
by the real :func:`dashboards.run_page.build_dashboard` twice: with decimation (default)
and at full resolution (the baseline), and both sizes are printed.

    python benchmarks/dashboard_size.py [--out DIR] [--seeds 5] [--check]
"""

from __future__ import annotations

import argparse
import csv
import json
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np


def make_experiment(root: Path, n_seeds: int, epochs: int = 2000) -> None:
    from backtests.evaluation import evaluate_positions
    from backtests.json_safe import write_json
    from backtests.shift import summarize
    from backtests.table_one import table_one, write_table
    from data_pipeline.synthetic import synthetic_panel
    from tradelab.config import load_train_config
    from tradelab.experiments.trading.data import DataSpec
    from tradelab.experiments.trading.grid import ExperimentSpec, run_name, write_market
    from tradelab.experiments.trading.references import write_references
    from tradelab.experiments.trading.shift_sweep import SHIFT_DIR
    from tradelab.provenance import provenance

    t0 = time.perf_counter()
    panel = synthetic_panel("full", seed=0)
    print(f"full synthetic panel: {panel.n_pairs} pairs x {panel.n_bars:,} bars "
          f"({time.perf_counter() - t0:.1f} s)")
    lambdas, seeds = [0.0, 0.3], list(range(n_seeds))
    spec = ExperimentSpec(config=load_train_config().to_dict(), lambdas=lambdas, seeds=seeds,
                          data=asdict(DataSpec(kind="synthetic", preset="full")))
    root.mkdir(parents=True, exist_ok=True)
    write_market(panel, root / "market.parquet")
    write_json(root / "experiment.json", {"spec": spec.to_dict(),
                                          "provenance": provenance(panel)})
    summaries, shift_pnl = [], {}
    shifts = list(range(-15, 16))
    for lam in lambdas:
        for seed in seeds:
            rng = np.random.default_rng(1000 * int(lam * 10) + seed)
            out = root / "runs" / run_name(lam, seed)

            def positions(part, rng=rng):
                mom = np.sign(part.features[:, :, 2]).astype(np.int8)
                noise = rng.random(mom.shape) < 0.2
                return np.where(noise, rng.integers(-1, 2, mom.shape), mom).astype(np.int8)

            overall = evaluate_positions(panel, positions, out / "eval", meta={
                "strategy": "stand-in", "lam": lam, "seed": seed})
            summary = {"lam": lam, "seed": seed, "epochs": epochs,
                       "train_pnl": overall["train"]["total_pnl"],
                       "test_pnl": overall["test"]["total_pnl"], **overall}
            summaries.append(summary)
            out.mkdir(parents=True, exist_ok=True)
            (out / "done.json").write_text(json.dumps({"job": out.name, "result": summary},
                                                      default=str))
            with open(out / "metrics.csv", "w", newline="") as fh:
                w = csv.writer(fh)
                keys = ["epoch", "rollout_reward", "policy_loss", "value_loss", "contractive",
                        "entropy", "test_pnl"]
                w.writerow(keys)
                walk = np.cumsum(rng.normal(size=(epochs, len(keys) - 1)), axis=0) * 0.01
                for e in range(epochs):
                    w.writerow([e + 1, *(f"{v:.6g}" for v in walk[e])])
            shift_pnl[lam, seed] = rng.normal(1.0, 0.3, (2, len(shifts), panel.n_pairs))
    write_references(panel, root)  # buy-and-hold / perfect foresight, as experiments do
    write_table(table_one(summaries), root, synthetic=True)
    sweep = summarize(shift_pnl, shifts)
    sweep.update(period=None, baselines={}, synthetic=True)
    (root / SHIFT_DIR).mkdir(exist_ok=True)
    (root / SHIFT_DIR / "shift.json").write_text(json.dumps(sweep))
    print(f"result files written in {time.perf_counter() - t0:.1f} s -> {root}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--check", action="store_true", help="also render in headless Chromium")
    args = ap.parse_args()
    import plotly.offline

    from dashboards.run_page import build_dashboard

    root = args.out or Path(tempfile.mkdtemp(prefix="dash-size-")) / "exp"
    if not (root / "experiment.json").exists():
        make_experiment(root, args.seeds)
    js = len(plotly.offline.get_plotlyjs().encode())
    t0 = time.perf_counter()
    page = build_dashboard(root, root / "dashboard.html")
    t_page = time.perf_counter() - t0
    t0 = time.perf_counter()
    full = build_dashboard(root, root / "dashboard_full.html", max_points=10 ** 9)
    t_full = time.perf_counter() - t0
    size, size_full = page.stat().st_size, full.stat().st_size
    print(f"plotly.js embedded: {js / 1e6:.2f} MB")
    print(f"dashboard (decimated, default): {size / 1e6:.2f} MB total, "
          f"{(size - js) / 1e6:.2f} MB of data; built in {t_page:.1f} s  (target < 6 MB)")
    print(f"baseline at full resolution:    {size_full / 1e6:.2f} MB total, "
          f"{(size_full - js) / 1e6:.2f} MB of data; built in {t_full:.1f} s")
    print(f"ratio: {size_full / size:.1f}x smaller page, "
          f"{(size_full - js) / max(size - js, 1):.1f}x less data")
    if args.check:
        from dashboards.browser import check_page

        t0 = time.perf_counter()
        result = check_page(page)
        print(f"headless Chromium: {result} ({time.perf_counter() - t0:.1f} s)")
    print(f"page: {page}")


if __name__ == "__main__":
    main()
