"""The CLI's skeleton: every command reachable and described in --help; pair names and
timeframes."""

from __future__ import annotations

import re

from data_pipeline.pairs import PAPER_PAIRS, key_to_pair, market_id, pair_to_key
from data_pipeline.timeframes import periods_per_year, timeframe_ms
from tests._cli import commands


def _words(text: str) -> str:
    """The text with rich's box characters and line wrapping taken out."""
    return " ".join(re.sub(r"[│╭╮╰╯─]", " ", text).split())


def test_help_lists_every_command_and_every_command_has_its_help(cli):
    """`tradelab --help` lists each command and group, and `tradelab CMD --help` of every
    command (groups walked) exits 0 with its usage and its own summary line."""
    top = cli("--help")
    assert top.exit_code == 0
    listed = set(re.findall(r"^│ (\S+) ", top.stdout.split("Commands")[1], re.M))
    assert listed == {path[0] for path, _ in commands()}
    for path, fn in commands():
        res = cli(*path, "--help")
        assert res.exit_code == 0, (path, res.stderr)
        shown = _words(res.stdout)
        assert f"Usage: tradelab {' '.join(path)} [OPTIONS]" in shown, path
        summary = _words(fn.__doc__.strip().splitlines()[0])
        assert summary in shown, (path, summary)


def test_pairs_roundtrip():
    assert len(PAPER_PAIRS) == 14
    for pair in PAPER_PAIRS:
        assert key_to_pair(pair_to_key(pair)) == pair
    assert market_id("BTC/USDT") == "BTCUSDT"


def test_timeframes():
    assert timeframe_ms("1m") == 60_000
    assert timeframe_ms("1h") == 3_600_000
    assert periods_per_year("1h") == 8760
    import pytest

    with pytest.raises(ValueError, match="unknown timeframe"):
        timeframe_ms("7x")
