"""A small fake of Binance's public spot API and bulk archive, for tests and benchmarks.

It speaks just enough for real ccxt: ``GET /api/v3/exchangeInfo``, ``/api/v3/klines``
(symbol, interval, startTime, endTime, limit with Binance's semantics), ``/api/v3/time``,
``/api/v3/ping``, and the data.binance.vision layout
``/data/spot/monthly/klines/<SYM>/<tf>/<SYM>-<tf>-<YYYY>-<MM>.zip[.CHECKSUM]``.

Candles are a deterministic closed-form function of (symbol, minute), so any window is
generated on the fly and :meth:`FakeBinance.truth` gives the exact stored result to expect.
Pairs can be listed at different times and have holes (outages). The server has its own
clock ``now_ms``: the candle containing ``now_ms`` is the still-open one and is served with
provisional values, as Binance does.

Faults are injected per test with :meth:`FakeBinance.add_fault`: an HTTP status (429 with
Retry-After, 5xx), a slow response (client timeout), truncated JSON, a dropped connection,
an empty page (``[]`` where there are candles), a short page; or at random, seeded, with
``FakeBinance.chaos = Chaos(rate, seed)``.

It also accepts proxy-style absolute request URIs (``GET http://host/path``), so it can
stand in for an HTTP proxy and a test can see that requests went through it.
"""

from __future__ import annotations

import hashlib
import io
import json
import threading
import time
import zipfile
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from urllib.parse import parse_qs, urlsplit

import numpy as np
import pandas as pd

MINUTE_MS = 60_000
# Binance moved spot archive timestamps to microseconds from 2025-01-01.
MICROS_FROM_MS = int(pd.Timestamp("2025-01-01", tz="UTC").value // 1_000_000)


def ms(ts: str) -> int:
    """'2021-01-01 00:00' (UTC) -> epoch milliseconds."""
    return int(pd.Timestamp(ts, tz="UTC").value // 1_000_000)


@dataclass
class PairSpec:
    """One listed market: ``symbol`` like 'BTCUSDT', first candle at ``listed_ms``, and
    ``holes``: half-open [start_ms, end_ms) windows with no candles (exchange outages)."""

    base: str
    quote: str
    listed_ms: int
    holes: list[tuple[int, int]] = field(default_factory=list)
    status: str = "TRADING"

    @property
    def symbol(self) -> str:
        return self.base + self.quote

    @property
    def pair(self) -> str:
        return f"{self.base}/{self.quote}"


@dataclass
class Fault:
    """Make the next ``times`` matching requests fail in the way ``kind`` says.

    kind: 'status' (HTTP ``status`` with ``body`` and ``headers``), 'slow' (sleep ``delay_s``
    before answering normally), 'truncate' (valid HTTP, JSON body cut in half), 'drop' (close
    the connection without answering), 'empty' (a klines answer of ``[]`` with status 200,
    although there are candles: an empty page), 'short' (a klines answer holding only the
    first half of its candles, as an exchange that caps an answer below the limit).
    match: only requests whose query parameters contain these items (string values).
    """

    path: str
    kind: str
    times: int = 1
    status: int = 500
    body: str = '{"code":-1000,"msg":"internal error"}'
    headers: dict[str, str] = field(default_factory=dict)
    delay_s: float = 0.0
    match: dict[str, str] = field(default_factory=dict)
    hits: int = 0
    sent_at: list[float] = field(default_factory=list)  # when each faulty answer went out


CHAOS_KINDS = ("429", "500", "503", "truncate", "drop", "empty", "short", "slow")


@dataclass
class Chaos:
    """Random faults: each klines request fails with probability ``rate``, in a way drawn
    from ``kinds`` (see :data:`CHAOS_KINDS`: '429' with a short Retry-After, '500', '503',
    and the :class:`Fault` kinds), from a generator seeded with ``seed`` (the draws follow
    the order the requests arrive in). ``hits`` counts the faults sent, by kind."""

    rate: float
    seed: int = 0
    kinds: tuple[str, ...] = CHAOS_KINDS
    hits: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)

    def draw(self, path: str) -> Fault | None:
        if path != "/api/v3/klines" or self._rng.random() >= self.rate:
            return None
        kind = str(self._rng.choice(list(self.kinds)))
        self.hits[kind] = self.hits.get(kind, 0) + 1
        if kind == "429":
            return Fault(path, "status", status=429, headers={"Retry-After": "0.05"},
                         body='{"code":-1003,"msg":"Too many requests"}')
        if kind in ("500", "503"):
            return Fault(path, "status", status=int(kind))
        return Fault(path, kind, delay_s=0.05)


def _unit(symbol: str, idx: np.ndarray, salt: int) -> np.ndarray:
    """Deterministic pseudo-random numbers in [0, 1) for integer minute indices."""
    seed = int.from_bytes(hashlib.sha256(f"{symbol}:{salt}".encode()).digest()[:4], "little")
    x = (idx.astype(np.uint64) * np.uint64(2654435761) + np.uint64(seed)) & np.uint64(0xFFFFFFFF)
    x ^= x >> np.uint64(13)
    x = (x * np.uint64(1274126177)) & np.uint64(0xFFFFFFFF)
    return x.astype(np.float64) / 2.0**32


def _close_at(symbol: str, idx: np.ndarray) -> np.ndarray:
    level = 10.0 + (sum(map(ord, symbol)) % 50)
    t = idx.astype(np.float64)
    return level * np.exp(0.03 * np.sin(t / 311.0) + 0.004 * np.sin(t / 17.0)
                          + 0.001 * (_unit(symbol, idx, 0) - 0.5))


def candle_strings(symbol: str, open_ms: np.ndarray, bar_ms: int) -> list[list[str]]:
    """o, h, l, c, v as Binance-style 8-decimal strings for candles opening at ``open_ms``."""
    idx = open_ms // bar_ms
    close = _close_at(symbol, idx)
    open_ = _close_at(symbol, idx - 1)
    high = np.maximum(open_, close) * (1 + 0.002 * _unit(symbol, idx, 1))
    low = np.minimum(open_, close) * (1 - 0.002 * _unit(symbol, idx, 2))
    vol = 1.0 + 100.0 * _unit(symbol, idx, 3)
    cols = [np.char.mod("%.8f", a) for a in (open_, high, low, close, vol)]
    return np.stack(cols, axis=1).tolist()


class _QuietServer(ThreadingHTTPServer):
    daemon_threads = True

    def handle_error(self, request, client_address) -> None:
        import sys

        if not isinstance(sys.exc_info()[1], (ConnectionError, TimeoutError)):
            super().handle_error(request, client_address)  # real bugs still show


class FakeBinance:
    """The server. Use as a context manager or call :meth:`start` / :meth:`stop`.

    Args:
        pairs: the listed markets.
        now_ms: the server's clock (epoch ms); change it between runs to let time pass.
        bar_ms: the one interval served ('1m' by default).
        latency_s: sleep before every API answer (benchmarks).
        max_rows: answer at most this many candles whatever the limit (like exchanges that
            cap below 1000).
    """

    def __init__(self, pairs: list[PairSpec], now_ms: int, bar_ms: int = MINUTE_MS,
                 latency_s: float = 0.0, interval: str = "1m", max_rows: int = 1000) -> None:
        self.pairs = {p.symbol: p for p in pairs}
        self.now_ms = now_ms
        self.bar_ms = bar_ms
        self.interval = interval
        self.latency_s = latency_s
        self.max_rows = max_rows  # an exchange that caps answers below the limit asked
        self.faults: list[Fault] = []
        self.chaos: Chaos | None = None  # random faults (set and cleared by a test)
        self.requests: list[dict] = []
        self.corrupt_checksums: set[str] = set()
        self.missing_archives: set[str] = set()  # zip names answered with 404
        self._zips: dict[str, bytes] = {}
        self.in_flight = 0  # klines requests being answered right now
        self.max_in_flight = 0
        self._lock = threading.Lock()
        self._httpd: ThreadingHTTPServer | None = None
        self._thread: threading.Thread | None = None

    # ----------------------------------------------------------------- lifecycle
    def start(self) -> FakeBinance:
        handler = _make_handler(self)
        self._httpd = _QuietServer(("127.0.0.1", 0), handler)
        self._thread = threading.Thread(target=self._httpd.serve_forever, daemon=True,
                                        kwargs={"poll_interval": 0.05})
        self._thread.start()
        return self

    def stop(self) -> None:
        if self._httpd is not None:
            self._httpd.shutdown()
            self._httpd.server_close()
            self._httpd = None

    def __enter__(self) -> FakeBinance:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def url(self) -> str:
        assert self._httpd is not None, "server not started"
        host, port = self._httpd.server_address[:2]
        return f"http://{host}:{port}"

    # ----------------------------------------------------------------- test helpers
    def add_fault(self, fault: Fault) -> Fault:
        with self._lock:
            self.faults.append(fault)
        return fault

    def kline_requests(self) -> list[dict]:
        with self._lock:
            return [r for r in self.requests if r["path"] == "/api/v3/klines"]

    def open_times(self, symbol: str, start_ms: int, end_ms: int) -> np.ndarray:
        """Open times of all candles in [start_ms, end_ms) that exist (listing, holes,
        including the still-open one if it falls in the range)."""
        spec = self.pairs[symbol]
        first = max(start_ms, spec.listed_ms)
        first = -(-first // self.bar_ms) * self.bar_ms
        last = min(end_ms, self.now_ms + 1)
        if last <= first:
            return np.empty(0, dtype=np.int64)
        ts = np.arange(first, last, self.bar_ms, dtype=np.int64)
        for lo, hi in spec.holes:
            ts = ts[(ts < lo) | (ts >= hi)]
        return ts

    def truth(self, pair: str, start: str | int, end: str | int) -> pd.DataFrame:
        """The closed candles in [start, end) as the store should hold them."""
        symbol = pair.replace("/", "")
        start_ms = ms(start) if isinstance(start, str) else start
        end_ms = ms(end) if isinstance(end, str) else end
        ts = self.open_times(symbol, start_ms, end_ms)
        ts = ts[ts + self.bar_ms <= self.now_ms]
        values = np.array(candle_strings(symbol, ts, self.bar_ms), dtype=np.float64).reshape(-1, 5)
        df = pd.DataFrame(values, columns=["open", "high", "low", "close", "volume"])
        df.insert(0, "timestamp", pd.to_datetime(ts, unit="ms", utc=True).as_unit("ns"))
        return df

    # ----------------------------------------------------------------- endpoints
    def exchange_info(self) -> dict:
        symbols = []
        for spec in self.pairs.values():
            symbols.append({
                "symbol": spec.symbol, "status": spec.status, "baseAsset": spec.base,
                "baseAssetPrecision": 8, "quoteAsset": spec.quote, "quotePrecision": 8,
                "quoteAssetPrecision": 8, "baseCommissionPrecision": 8,
                "quoteCommissionPrecision": 8,
                "orderTypes": ["LIMIT", "LIMIT_MAKER", "MARKET"], "icebergAllowed": True,
                "ocoAllowed": True, "isSpotTradingAllowed": True, "isMarginTradingAllowed": False,
                "filters": [
                    {"filterType": "PRICE_FILTER", "minPrice": "0.00000100",
                     "maxPrice": "1000000.00000000", "tickSize": "0.00000100"},
                    {"filterType": "LOT_SIZE", "minQty": "0.00001000",
                     "maxQty": "9000.00000000", "stepSize": "0.00001000"},
                    {"filterType": "NOTIONAL", "minNotional": "5.00000000",
                     "applyMinToMarket": True, "maxNotional": "9000000.00000000",
                     "applyMaxToMarket": False, "avgPriceMins": 5},
                ],
                "permissions": [], "permissionSets": [["SPOT"]],
                "defaultSelfTradePreventionMode": "EXPIRE_MAKER",
                "allowedSelfTradePreventionModes": ["EXPIRE_TAKER", "EXPIRE_MAKER"],
            })
        return {"timezone": "UTC", "serverTime": self.now_ms, "rateLimits": [],
                "exchangeFilters": [], "symbols": symbols}

    def klines(self, q: dict[str, str]) -> tuple[int, object]:
        symbol = q.get("symbol")
        if symbol not in self.pairs:
            return 400, {"code": -1121, "msg": "Invalid symbol."}
        if q.get("interval") != self.interval:
            return 400, {"code": -1120, "msg": "Invalid interval."}
        limit = int(q.get("limit", 500))
        if not 1 <= limit <= 1000:
            return 400, {"code": -1130, "msg": "Invalid data sent for a parameter: limit"}
        limit = min(limit, self.max_rows)
        end = int(q["endTime"]) + 1 if "endTime" in q else self.now_ms + 1
        if "startTime" in q:
            start = int(q["startTime"])
            # Generate only as far as ``limit`` candles can reach, plus the holes in between.
            spec = self.pairs[symbol]
            reach = max(start, spec.listed_ms) + limit * self.bar_ms + \
                sum(hi - lo for lo, hi in spec.holes)
            ts = self.open_times(symbol, start, min(end, reach))[:limit]
        else:  # Binance: the most recent ``limit`` candles up to endTime
            ts = self.open_times(symbol, end - (limit + 10_000) * self.bar_ms, end)[-limit:]
        rows = candle_strings(symbol, ts, self.bar_ms)
        out = []
        for t, (o, h, lo, c, v) in zip(ts.tolist(), rows, strict=True):
            if t + self.bar_ms > self.now_ms:  # the open candle: provisional values
                c, v = o, "0.50000000"
                h, lo = max(o, c, key=float), min(o, c, key=float)
            out.append([t, o, h, lo, c, v, t + self.bar_ms - 1, "0", 10, "0", "0", "0"])
        return 200, out

    def archive_file(self, path: str) -> tuple[int, bytes, str]:
        """Serve a monthly zip (or its CHECKSUM) for months that closed before ``now_ms``."""
        name = path.rsplit("/", 1)[-1]
        want_checksum = name.endswith(".CHECKSUM")
        zip_name = name[: -len(".CHECKSUM")] if want_checksum else name
        try:
            symbol, interval, year, month = zip_name[: -len(".zip")].split("-")
            start = pd.Timestamp(year=int(year), month=int(month), day=1, tz="UTC")
        except ValueError:
            return 404, b"not found", "text/plain"
        if symbol not in self.pairs or interval != self.interval or \
                not zip_name.endswith(".zip") or zip_name in self.missing_archives:
            return 404, b"not found", "text/plain"
        end = start + pd.offsets.MonthBegin(1)
        start_ms, end_ms = int(start.value // 1_000_000), int(end.value // 1_000_000)
        if end_ms > self.now_ms or self.open_times(symbol, start_ms, end_ms).size == 0:
            return 404, b"not found", "text/plain"  # not published yet / before listing
        with self._lock:
            blob = self._zips.get(zip_name)
        if blob is None:  # a published month never changes: build it once
            blob = self._zip_month(symbol, interval, zip_name, start_ms, end_ms)
            with self._lock:
                self._zips[zip_name] = blob
        if want_checksum:
            digest = hashlib.sha256(blob).hexdigest()
            if zip_name in self.corrupt_checksums:
                digest = hashlib.sha256(blob + b"tampered").hexdigest()
            return 200, f"{digest}  {zip_name}\n".encode(), "text/plain"
        return 200, blob, "application/zip"

    def _zip_month(self, symbol, interval, zip_name, start_ms, end_ms) -> bytes:
        ts = self.open_times(symbol, start_ms, end_ms)
        rows = candle_strings(symbol, ts, self.bar_ms)
        scale = 1000 if start_ms >= MICROS_FROM_MS else 1
        lines = [
            f"{t * scale},{o},{h},{lo},{c},{v},{(t + self.bar_ms) * scale - 1},0,10,0,0,0"
            for t, (o, h, lo, c, v) in zip(ts.tolist(), rows, strict=True)
        ]
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
            # A fixed date keeps the bytes (and so the checksum) the same on every request.
            info = zipfile.ZipInfo(zip_name.replace(".zip", ".csv"),
                                   date_time=(2000, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(info, "\n".join(lines) + "\n")
        return buf.getvalue()

    def _take_fault(self, path: str, q: dict[str, str]) -> Fault | None:
        with self._lock:
            for f in self.faults:
                if f.hits < f.times and path == f.path and \
                        all(q.get(k) == v for k, v in f.match.items()):
                    f.hits += 1
                    return f
            if self.chaos is not None:
                return self.chaos.draw(path)
        return None


def _make_handler(server: FakeBinance):
    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"
        # Headers and body go out in separate writes; with Nagle's algorithm on, the body
        # then waits for the client's delayed ACK (~40 ms a request on Linux).
        disable_nagle_algorithm = True

        def log_message(self, *args) -> None:  # keep test output quiet
            pass

        def _send(self, status: int, body: bytes, ctype: str, headers=None) -> None:
            self.send_response(status)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            for k, v in (headers or {}).items():
                self.send_header(k, v)
            self.end_headers()
            self.wfile.write(body)

        def do_GET(self) -> None:  # noqa: N802 (http.server's name)
            proxied = self.path.startswith(("http://", "https://"))
            parts = urlsplit(self.path)
            path = parts.path
            q = {k: v[-1] for k, v in parse_qs(parts.query).items()}
            with server._lock:
                server.requests.append({"path": path, "params": q, "proxied": proxied,
                                        "t": time.time()})
            with server._lock:
                server.in_flight += 1
                server.max_in_flight = max(server.max_in_flight, server.in_flight)
            try:
                self._answer(path, q)
            except (BrokenPipeError, ConnectionResetError):
                pass  # the client gave up (timeout test)
            finally:
                with server._lock:
                    server.in_flight -= 1

        def _answer(self, path: str, q: dict[str, str]) -> None:
            fault = server._take_fault(path, q)
            if fault is not None and fault.kind == "drop":
                self.close_connection = True
                self.connection.shutdown(2)
                return
            if fault is not None and fault.kind == "status":
                self._send(fault.status, fault.body.encode(), "application/json", fault.headers)
                fault.sent_at.append(time.time())
                return
            if fault is not None and fault.kind == "slow":
                time.sleep(fault.delay_s)
            if path.startswith("/data/spot/"):
                status, blob, ctype = server.archive_file(path)
                self._send(status, blob, ctype)
                return
            if server.latency_s:
                time.sleep(server.latency_s)
            if path == "/api/v3/exchangeInfo":
                status, payload = 200, server.exchange_info()
            elif path == "/api/v3/klines":
                status, payload = server.klines(q)
            elif path == "/api/v3/time":
                status, payload = 200, {"serverTime": server.now_ms}
            elif path == "/api/v3/ping":
                status, payload = 200, {}
            else:
                status, payload = 404, {"code": -1, "msg": f"no such endpoint {path}"}
            if fault is not None and path == "/api/v3/klines" and status == 200:
                if fault.kind == "empty":
                    payload = []
                elif fault.kind == "short":
                    payload = payload[: len(payload) // 2]
            body = json.dumps(payload).encode()
            if fault is not None and fault.kind == "truncate":
                body = body[: max(1, len(body) // 2)]
            self._send(status, body, "application/json;charset=UTF-8")

    return Handler
