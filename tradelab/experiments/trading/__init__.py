"""The trading experiments: :mod:`.data` (where panels come from), :mod:`.grid` (Table I:
every (lambda, seed) trained and backtested), :mod:`.shift_sweep` (agents on shifted bars),
:mod:`.robustness` (the perturbation suite), :mod:`.walkforward` (rolling folds),
:mod:`.references` (buy-and-hold and perfect foresight), :mod:`.train_eval` (a train run's
own backtests), :mod:`.diagnostics` (collapse diagnostics). See docs/experiments.md."""
