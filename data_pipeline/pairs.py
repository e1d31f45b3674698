"""The paper's 14 trading pairs and their file-safe names."""

from __future__ import annotations

PAPER_PAIRS: tuple[str, ...] = (
    "XRP/USDT", "XMR/USDT", "ATOM/USDT", "VET/USDT", "BTC/USDT", "BTCB/USDT", "ETH/USDT",
    "NEO/USDT", "EOS/USDT", "WAVES/USDT", "ETC/USDT", "ADA/USDT", "XLM/USDT", "TRX/USDT",
)


def pair_to_key(pair: str) -> str:
    """'BTC/USDT' -> 'BTC-USDT', a name safe for folders and files."""
    base, sep, quote = pair.upper().partition("/")
    if not sep or not base or not quote or "/" in quote:
        raise ValueError(f"pair {pair!r} is not of the form BASE/QUOTE, e.g. BTC/USDT")
    return f"{base}-{quote}"


def key_to_pair(key: str) -> str:
    """'BTC-USDT' -> 'BTC/USDT' (inverse of :func:`pair_to_key`)."""
    base, sep, quote = key.partition("-")
    if not sep:
        raise ValueError(f"{key!r} is not a pair key such as BTC-USDT")
    return f"{base}/{quote}"


def market_id(pair: str) -> str:
    """'BTC/USDT' -> 'BTCUSDT', Binance's symbol."""
    return pair_to_key(pair).replace("-", "")
