"""The experiment layer: runs that train agents, play them through envs and write result
folders (formats in docs/result-files.md; the dashboards read them from files alone).

- :mod:`.trading`: the paper's trading experiments (the Table I grid, the shift sweep, the
  robustness suite, walk-forward, reference backtests);
- :mod:`.cartpole`: the CartPole sanity check (the env wrapper, VecNormalize, protocols,
  the grid, the sb3-contrib reference, Table II).

The statistics over their results are pure functions in :mod:`backtests`.
"""
