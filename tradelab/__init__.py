"""tradelab: configs, the trading env, the CLI and the experiment runner."""

__version__ = "0.1.0"
