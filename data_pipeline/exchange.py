"""Exchange settings (testnet, mirror URL, timeout, proxy, rate limit) and the ccxt factory.

The same switch serves users and tests: ``ExchangeConfig(api_url="http://127.0.0.1:8080")``
points every REST endpoint of the exchange at that origin, exactly as a user would point it
at a mirror (e.g. ``https://data-api.binance.vision``) or a local caching proxy.

Secrets are never needed for market data. If ``TRADELAB_API_KEY`` / ``TRADELAB_API_SECRET``
are set in the environment they are passed to ccxt, never read from files and never logged.

See docs/download.md.
"""

from __future__ import annotations

import logging
import os
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from data_pipeline.errors import ConfigError, check_field_types, reject_unknown_keys

log = logging.getLogger(__name__)

# Spot only: without these, ccxt's binance also loads futures/options/margin markets,
# i.e. extra endpoints (fapi, dapi, sapi) that a mirror or a test server need not speak.
_EXCHANGE_DEFAULT_OPTIONS: dict[str, dict[str, Any]] = {
    "binance": {
        "defaultType": "spot",
        "fetchMarkets": {"types": ["spot"]},
        "fetchMargins": False,
        "fetchCurrencies": False,
    },
}


@dataclass
class ExchangeConfig:
    """How to reach the exchange.

    Attributes:
        name: ccxt exchange id, e.g. 'binance'.
        sandbox: use the exchange's testnet (ccxt sandbox mode).
        api_url: origin (scheme://host[:port][/prefix]) that replaces the origin of every REST
            URL of the exchange, keeping each endpoint's path, e.g. 'http://127.0.0.1:8080'
            turns 'https://api.binance.com/api/v3' into 'http://127.0.0.1:8080/api/v3'.
            Applied after sandbox mode. None keeps the exchange's own URLs.
        timeout_ms: per-request timeout in milliseconds.
        proxy: HTTP(S) proxy URL for all requests, e.g. 'http://user:pass@proxy:3128'
            (ccxt's httpProxy/httpsProxy, chosen by the scheme of the API URLs), or a
            'socks5://' URL (needs the aiohttp_socks package).
        rate_limit_ms: override of ccxt's milliseconds per unit of request cost; None keeps the
            exchange's own published limit.
        enable_rate_limit: keep ccxt's request throttler on (strongly recommended).
        options: extra ccxt ``options`` merged over the built-in defaults.
    """

    name: str = "binance"
    sandbox: bool = False
    api_url: str | None = None
    timeout_ms: int = 30_000
    proxy: str | None = None
    rate_limit_ms: float | None = None
    enable_rate_limit: bool = True
    options: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_field_types(self, "exchange")  # wrong types and NaN/inf name the key
        if self.timeout_ms <= 0:
            raise ConfigError(f"exchange timeout_ms must be > 0, got {self.timeout_ms}")
        if self.rate_limit_ms is not None and self.rate_limit_ms < 0:
            raise ConfigError(f"exchange rate_limit_ms must be >= 0, got {self.rate_limit_ms}")
        for label, url in (("api_url", self.api_url), ("proxy", self.proxy)):
            if url is not None:
                parts = urlsplit(url)
                if parts.scheme not in ("http", "https", "socks5", "socks5h", "socks4") or \
                        not parts.netloc:
                    raise ConfigError(f"exchange {label} {url!r} is not a URL such as "
                                      "http://127.0.0.1:8080")
        if self.api_url is not None and urlsplit(self.api_url).scheme not in ("http", "https"):
            raise ConfigError(f"exchange api_url {self.api_url!r} must be http:// or https://")

    @classmethod
    def from_mapping(cls, table: dict[str, Any], where: str = "[exchange]") -> ExchangeConfig:
        """Build from a TOML table; unknown keys are an error naming the key."""
        reject_unknown_keys(cls, table, where)
        try:
            return cls(**table)
        except TypeError as exc:  # pragma: no cover - dataclass signature mismatch
            raise ConfigError(f"{where}: {exc}") from exc

    @classmethod
    def from_toml(cls, path: str | Path) -> ExchangeConfig:
        """Read the ``[exchange]`` table of a TOML file (all keys optional)."""
        return cls.from_mapping(load_toml(path).get("exchange", {}), f"{path} [exchange]")


def load_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML config file with errors that name the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"config file {path} does not exist")
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {path} is not valid TOML: {exc}") from exc


def _replace_origin(url: str, new_base: str) -> str:
    """'https://api.binance.com/api/v3' + 'http://h:1' -> 'http://h:1/api/v3'."""
    parts = urlsplit(url)
    rest = url[len(f"{parts.scheme}://{parts.netloc}"):]
    return new_base.rstrip("/") + rest


def _override_urls(api: Any, new_base: str) -> Any:
    if isinstance(api, dict):
        return {k: _override_urls(v, new_base) for k, v in api.items()}
    if isinstance(api, str) and api.startswith(("http://", "https://")):
        return _replace_origin(api, new_base)
    return api


def make_exchange(config: ExchangeConfig) -> Any:
    """A ccxt **async** exchange configured from ``config`` (caller must ``await ex.close()``).

    The returned object gets one extra attribute, ``retry_after_until`` (epoch seconds): when
    the exchange answers 429/418 with a ``Retry-After`` header, it is set so that callers can
    pause *all* requests, not just the one that was refused.
    """
    import ccxt.async_support as ccxt_async

    if config.name not in ccxt_async.exchanges:
        raise ConfigError(f"unknown exchange {config.name!r}: ccxt knows e.g. binance, kraken, "
                          "bybit (see ccxt.exchanges)")
    options = {**_EXCHANGE_DEFAULT_OPTIONS.get(config.name, {}), **config.options}
    params: dict[str, Any] = {
        "enableRateLimit": config.enable_rate_limit,
        "timeout": int(config.timeout_ms),
        "options": options,
    }
    if config.rate_limit_ms is not None:
        params["rateLimit"] = config.rate_limit_ms
    # Secrets only from the environment, never from config files, never logged.
    key, secret = os.environ.get("TRADELAB_API_KEY"), os.environ.get("TRADELAB_API_SECRET")
    if key and secret:
        params["apiKey"], params["secret"] = key, secret
    exchange = getattr(ccxt_async, config.name)(params)
    if config.sandbox:
        try:
            exchange.set_sandbox_mode(True)
        except Exception as exc:  # ccxt raises NotSupported for exchanges without a testnet
            raise ConfigError(f"exchange {config.name!r} has no sandbox/testnet in ccxt: {exc}") \
                from exc
    if config.api_url is not None:
        exchange.urls["api"] = _override_urls(exchange.urls["api"], config.api_url)
    if config.proxy is not None:
        scheme = urlsplit(config.proxy).scheme
        if scheme.startswith("socks"):
            exchange.socksProxy = config.proxy
        else:
            # ccxt picks the proxy attribute matching the *target* URL's scheme.
            api_scheme = urlsplit(config.api_url or "https://x").scheme
            if api_scheme == "http":
                exchange.httpProxy = config.proxy
            else:
                exchange.httpsProxy = config.proxy
    _install_retry_after_hook(exchange)
    log.debug("exchange %s: sandbox=%s api_url=%s timeout=%d ms rateLimit=%s ms",
              config.name, config.sandbox, config.api_url, config.timeout_ms, exchange.rateLimit)
    return exchange


def _install_retry_after_hook(exchange: Any) -> None:
    """Record a ``Retry-After`` (seconds) from 429/418 responses on ``exchange``, and make
    malformed JSON an error.

    ccxt turns those responses into RateLimitExceeded/DDoSProtection without the header, so
    we look at each response just before ccxt raises.
    """
    exchange.retry_after_until = 0.0
    original = exchange.handle_errors

    def handle_errors(code, reason, url, method, headers, body, response, request_headers,
                      request_body):
        if code in (418, 429) and headers:
            value = next((v for k, v in headers.items() if k.lower() == "retry-after"), None)
            try:
                seconds = float(value) if value is not None else None
            except ValueError:
                seconds = None
            if seconds is not None and seconds >= 0:
                exchange.retry_after_until = max(exchange.retry_after_until,
                                                 time.time() + min(seconds, 600.0))
        result = original(code, reason, url, method, headers, body, response,
                          request_headers, request_body)
        # ccxt silently turns an unparseable (e.g. truncated) JSON body into an empty
        # result; a cut-off candle list must be retried, not taken as "no candles".
        if code == 200 and response is None and body and body.lstrip()[:1] in ("[", "{"):
            import ccxt

            raise ccxt.BadResponse(f"{exchange.id} {method} {url}: malformed JSON body "
                                   f"({len(body)} bytes, starts {body[:40]!r})")
        return result

    exchange.handle_errors = handle_errors
