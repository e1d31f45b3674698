from data_pipeline.pairs import PAPER_PAIRS, key_to_pair, market_id, pair_to_key
from data_pipeline.timeframes import periods_per_year, timeframe_ms


def test_help_lists_stages(cli):
    result = cli("--help")
    assert result.exit_code == 0
    assert "data" in result.stdout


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
