"""The trading environment: :mod:`.trading` (the gymnasium env and its batched vector form,
the paper's observation, action and Eq. 6 reward), :mod:`.render` (its ANSI/RGB frames) and
:mod:`.sb3` (the batched env as a Stable-Baselines3 ``VecEnv``). See
docs/env-and-backtest.md."""
