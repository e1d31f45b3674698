"""Pair and timeframe from the usual names of candle files, so that a folder of them can
be imported without saying what each file holds (``tradelab data import DIR``).

Recognised names (the extension may be ``.csv``, ``.csv.gz``, ``.zip``, ``.json``,
``.json.gz``, ``.parquet``, ``.feather``; case does not matter):

======================================  ==========================  =====================
name                                    where it comes from          reads as
======================================  ==========================  =====================
``BTC_USDT-1h.csv.gz``                  freqtrade ``download-data``  BTC/USDT, 1h
``BTC_USDT-1h.json`` / ``.feather``     freqtrade (json, feather)    BTC/USDT, 1h
``BTCUSDT-1m-2021-03.zip``              Binance archive, monthly     BTC/USDT, 1m
``BTCUSDT-1m-2021-03-01.zip``           Binance archive, daily       BTC/USDT, 1m
``binance_BTCUSDT_1h.csv``              CryptoDataDownload           BTC/USDT, 1h
======================================  ==========================  =====================

CryptoDataDownload also writes ``Binance_BTCUSDT_d.csv`` and ``..._minute.csv``: ``d``,
``day`` read as 1d, ``minute`` as 1m, ``hour`` as 1h. A Binance symbol without a
separator (``BTCUSDT``) is split at the longest known quote asset it ends with
(:data:`QUOTE_ASSETS`); one that ends with none is an error that says to pass ``--pair``.

See docs/store.md.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from data_pipeline.timeframes import timeframe_ms
from data_pipeline.validate import CandleError

# Quote assets of Binance spot symbols, to split BTCUSDT into BTC/USDT (longest match
# first, so that e.g. ...FDUSD is not read as ...USD).
QUOTE_ASSETS: tuple[str, ...] = tuple(sorted(
    ("USDT", "BUSD", "USDC", "FDUSD", "TUSD", "USDP", "DAI", "USD", "BTC", "ETH", "BNB",
     "EUR", "GBP", "TRY", "BRL", "AUD", "RUB", "JPY", "UAH", "BIDR", "IDRT", "NGN", "ZAR",
     "PLN", "RON", "ARS", "XRP", "TRX", "DOGE", "DOT"), key=len, reverse=True))

# Extensions of candle files, longest first (".csv.gz" before ".gz").
EXTENSIONS: tuple[str, ...] = (".csv.gz", ".json.gz", ".csv.zip", ".csv", ".zip", ".json",
                               ".parquet", ".pq", ".feather", ".txt", ".gz")

_WORD_TIMEFRAMES = {"minute": "1m", "min": "1m", "hour": "1h", "hourly": "1h", "d": "1d",
                    "day": "1d", "daily": "1d"}
_TF = r"(?P<tf>\d+[mhdwMHDW]|minute|min|hourly|hour|daily|day|d)"
_PATTERNS: tuple[tuple[str, re.Pattern], ...] = (
    # freqtrade: BTC_USDT-1h, also futures BTC_USDT_USDT-1h-futures / -mark / -funding_rate
    ("freqtrade", re.compile(r"^(?P<base>[A-Za-z0-9]+)_(?P<quote>[A-Za-z0-9]+)(?:_[A-Za-z0-9]+)?"
                             r"-" + _TF + r"(?:-[a-z_]+)?$")),
    # Binance archive: BTCUSDT-1m-2021-03 (monthly) or BTCUSDT-1m-2021-03-01 (daily)
    ("binance archive", re.compile(r"^(?P<symbol>[A-Za-z0-9]+)-" + _TF
                                   + r"-\d{4}-\d{2}(?:-\d{2})?$")),
    # CryptoDataDownload: Binance_BTCUSDT_1h (exchange, symbol, timeframe)
    ("exchange_symbol_tf", re.compile(r"^(?P<exchange>[A-Za-z]+)_(?P<symbol>[A-Za-z0-9]+)_"
                                      + _TF + r"$")),
)


@dataclass(frozen=True)
class CandleFileName:
    """What a file's name says.

    Attributes:
        pair: 'BASE/QUOTE', upper case. timeframe: e.g. '1h'.
        layout: which naming convention matched ('freqtrade', 'binance archive',
            'exchange_symbol_tf').
    """

    pair: str
    timeframe: str
    layout: str


def strip_extension(name: str) -> str | None:
    """The file name without its candle-file extension, or None if it has none of
    :data:`EXTENSIONS`."""
    low = name.lower()
    for ext in EXTENSIONS:
        if low.endswith(ext) and len(name) > len(ext):
            return name[:-len(ext)]
    return None


def split_symbol(symbol: str) -> str | None:
    """'BTCUSDT' -> 'BTC/USDT' by the longest known quote asset it ends with; None if it
    ends with none (or nothing is left for the base)."""
    s = symbol.upper()
    for quote in QUOTE_ASSETS:
        if s.endswith(quote) and len(s) > len(quote):
            return f"{s[:-len(quote)]}/{quote}"
    return None


def _timeframe(token: str) -> str:
    tf = _WORD_TIMEFRAMES.get(token.lower(), token)
    if tf[-1] in "HDW":  # freqtrade/Binance write 1h; 1H, 1D appear in other tools
        tf = tf[:-1] + tf[-1].lower()
    timeframe_ms(tf)  # 1M (a month) and friends: ValueError with the accepted units
    return tf


def parse_candle_name(path: str | Path) -> CandleFileName:
    """Pair and timeframe from a candle file's name (see the module docstring).

    Raises:
        CandleError: the name matches none of the conventions, its symbol cannot be split
            into base and quote, or its timeframe is not a bar size the store takes; the
            message names the file and says to pass ``--pair`` / ``--timeframe``.
    """
    path = Path(path)
    stem = strip_extension(path.name)
    hint = ("pass --pair BASE/QUOTE (and --timeframe) to import it, or rename it like "
            "BTC_USDT-1h.csv.gz (freqtrade), BTCUSDT-1m-2021-03.zip (Binance archive) or "
            "binance_BTCUSDT_1h.csv")
    if stem is None:
        raise CandleError(f"{path}: not a candle file name (extensions: "
                          f"{', '.join(EXTENSIONS)}); {hint}")
    for layout, pattern in _PATTERNS:
        m = pattern.match(stem)
        if m is None:
            continue
        try:
            tf = _timeframe(m.group("tf"))
        except ValueError as exc:
            raise CandleError(f"{path}: timeframe {m.group('tf')!r} in the name is not one "
                              f"the store takes ({exc}); {hint}") from None
        groups = m.groupdict()
        if groups.get("base"):
            pair = f"{groups['base'].upper()}/{groups['quote'].upper()}"
        else:
            split = split_symbol(groups["symbol"])
            if split is None:
                raise CandleError(f"{path}: cannot tell base and quote apart in the symbol "
                                  f"{groups['symbol']!r} (it ends with none of the known "
                                  f"quote assets {', '.join(sorted(QUOTE_ASSETS))}); "
                                  f"{hint}")
            pair = split
        return CandleFileName(pair=pair, timeframe=tf, layout=layout)
    raise CandleError(f"{path}: cannot tell the pair and timeframe from the name; {hint}")
