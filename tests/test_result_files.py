"""The writers of the result files and the dashboards' reader agree on the names (the
dashboards may not import the writers, so the reader repeats them); the formats are in
docs/result-files.md."""

from __future__ import annotations

from backtests import results, table_one
from dashboards import result_files as reader
from tradelab import runner
from tradelab.experiments.cartpole import table_two
from tradelab.experiments.trading import grid, references, robustness, shift_sweep, train_eval


def test_reader_and_writers_name_the_same_files():
    assert reader.METRICS_FILE == results.METRICS_FILE
    assert reader.CURVES_FILE == results.CURVES_FILE
    assert reader.PORTFOLIO_FILE == results.PORTFOLIO_FILE
    assert reader.TRADES_FILE == results.TRADES_FILE
    assert reader.REFERENCE_DIR == references.REFERENCE_DIR
    assert reader.REFERENCES == references.REFERENCES
    assert reader.EVAL_DIR == train_eval.EVAL_DIR
    assert reader.EXPERIMENT_FILE == grid.SPEC_FILE
    assert reader.MARKET_FILE == grid.MARKET_FILE
    assert reader.RUNS_DIR == grid.RUNS_DIR
    assert reader.EVAL_DIR == grid.EVAL_DIR
    assert reader.DONE_FILE == runner.DONE
    assert reader.TABLE_ONE_FILE == table_one.TABLE_JSON
    assert reader.SHIFT_SUMMARY_FILE == f"{shift_sweep.SHIFT_DIR}/{shift_sweep.SHIFT_JSON}"
    assert reader.ROBUSTNESS_SUMMARY_FILE == f"{robustness.ROBUST_DIR}/{robustness.ROBUST_JSON}"
    assert reader.ROBUSTNESS_FILE == f"{robustness.ROBUST_DIR}/{robustness.ROBUST_PARQUET}"
    assert reader.CARTPOLE_EVALS_FILE == table_two.EVALS_CSV
    assert reader.CARTPOLE_SUMMARY_FILE == table_two.SUMMARY_JSON
