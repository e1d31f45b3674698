"""The paper's 14 trading pairs, the form of a pair name and its file-safe key.

A pair is ``BASE/QUOTE``, each side letters and digits only (what exchanges list:
``BTC/USDT``, ``1000SHIB/USDT``); lower case is accepted and upper-cased. Anything else
(``A=B/USDT``, ``BTC-USDT``, ``BTC/USDT:USDT``, spaces) is refused by :func:`check_pair`
before it can name a folder: the store's folders are ``pair=BASE-QUOTE``, and a name with
``=``, ``-`` or ``/`` in a side would be written where no reader finds it again.

See docs/market-data.md.
"""

from __future__ import annotations

import re

from data_pipeline.errors import DataError

PAPER_PAIRS: tuple[str, ...] = (
    "XRP/USDT", "XMR/USDT", "ATOM/USDT", "VET/USDT", "BTC/USDT", "BTCB/USDT", "ETH/USDT",
    "NEO/USDT", "EOS/USDT", "WAVES/USDT", "ETC/USDT", "ADA/USDT", "XLM/USDT", "TRX/USDT",
)

_PAIR = re.compile(r"[A-Z0-9]+/[A-Z0-9]+")


class PairError(DataError):
    """A pair name that is not ``BASE/QUOTE`` of letters and digits."""


def check_pair(pair: object, option: str = "pair") -> str:
    """``pair`` upper-cased and stripped, e.g. ' btc/usdt' -> 'BTC/USDT'; raise
    :class:`PairError` naming ``option`` (e.g. '--pair') if it is not BASE/QUOTE of
    letters and digits."""
    text = str(pair).strip().upper()
    if not _PAIR.fullmatch(text):
        raise PairError(f"{option} {str(pair)!r} is not a pair name: use BASE/QUOTE of "
                        "letters and digits, e.g. BTC/USDT")
    return text


def check_pairs(pairs, option: str = "--pairs") -> tuple[str, ...]:
    """Every name of ``pairs`` through :func:`check_pair`; an empty name (``'BTC/USDT,,'``)
    and a name given twice are refused too."""
    out: list[str] = []
    for p in pairs:
        if not str(p).strip():
            raise PairError(f"{option}: an empty pair name (two commas in a row, or a comma "
                            "at an end?); give pairs such as BTC/USDT,ETH/USDT")
        name = check_pair(p, option)
        if name in out:
            raise PairError(f"{option}: {name} is given twice")
        out.append(name)
    return tuple(out)


def pair_to_key(pair: str) -> str:
    """'BTC/USDT' -> 'BTC-USDT', a name safe for folders and files."""
    base, _, quote = check_pair(pair).partition("/")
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
