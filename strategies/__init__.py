"""Agents: recurrent PPO with the contractive loss, networks, checkpoints, baselines.

See docs/ppo.md."""
