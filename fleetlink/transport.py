"""The transport behind the fleet link: one small interface, a Zenoh implementation and an
in-memory one for tests. Payloads are bytes; keys are exact (no wildcard subscriptions).

A subscriber is handed ``(key, payload)`` and must check the key itself: Zenoh delivers any put
whose key expression *intersects* the subscription, so a put on ``.../agent/*/state`` reaches
every state subscriber. ``fleetlink.inbox`` rejects such samples.
"""

from __future__ import annotations

import json
import re
import sys
import threading
from dataclasses import dataclass, field
from typing import Callable, Protocol

from .security import INSECURE_WARNING, insecurity, listen_endpoints

Callback = Callable[[str, bytes], None]
AliveCallback = Callable[[str, bool], None]


class LinkError(RuntimeError):
    """The transport could not be opened or used."""


class LinkConfigError(LinkError):
    """The options or the config file the transport was given are wrong or unsafe: the user's
    input, not the network (a bad option, exit 2)."""


def _zenoh_words(exc: BaseException) -> str:
    """A zenoh error's own words, without the Rust source location it appends."""
    return re.sub(r"\s+at\s+\S+\.rs:\d+\.?\s*$", "", str(exc)).rstrip(". ")


class Handle(Protocol):
    def undeclare(self) -> None: ...


class Transport(Protocol):
    def publish(self, key: str, payload: bytes) -> None: ...
    def subscribe(self, key: str, callback: Callback) -> Handle: ...
    def declare_token(self, key: str) -> Handle: ...
    def watch_alive(self, key_expr: str, callback: AliveCallback) -> Handle: ...
    def lossless(self) -> None: ...  # puts wait for queue space instead of being dropped (lockstep)
    def close(self) -> None: ...


# --- in memory --------------------------------------------------------------------------------


def _intersects(expr: str, key: str) -> bool:
    """Key-expression intersection for the chunks ``*`` (one chunk) and ``**`` (any), as in Zenoh."""
    a, b = expr.split("/"), key.split("/")

    def match(i: int, j: int) -> bool:
        if i == len(a) and j == len(b):
            return True
        if i < len(a) and a[i] == "**":
            return match(i + 1, j) or (j < len(b) and match(i, j + 1))
        if j < len(b) and b[j] == "**":
            return match(i, j + 1) or (i < len(a) and match(i + 1, j))
        if i == len(a) or j == len(b):
            return False
        return (a[i] == b[j] or a[i] == "*" or b[j] == "*") and match(i + 1, j + 1)

    return match(0, 0)


@dataclass
class MemoryBus:
    """One shared in-process 'network' for several MemoryTransports."""

    subs: list = field(default_factory=list)  # (expr, callback)
    exact: dict = field(default_factory=dict)  # key -> [(expr, callback)], for fast exact delivery
    patterns: list = field(default_factory=list)  # the subs whose expression has a wildcard
    tokens: dict = field(default_factory=dict)  # key -> count
    watchers: list = field(default_factory=list)
    lock: threading.RLock = field(default_factory=threading.RLock)


class _MemHandle:
    def __init__(self, undo: Callable[[], None]):
        self._undo = undo

    def undeclare(self) -> None:
        if self._undo is not None:
            self._undo()
            self._undo = None


class MemoryTransport:
    """Synchronous delivery on the publisher's thread; same semantics as Zenoh for our keys."""

    def __init__(self, bus: MemoryBus):
        self.bus = bus
        self.closed = False
        self._handles: list[_MemHandle] = []

    def lossless(self) -> None:
        """Delivery in memory never drops."""

    def publish(self, key: str, payload: bytes) -> None:
        if self.closed:
            raise LinkError("transport closed")
        with self.bus.lock:
            if "*" in key:
                targets = [cb for expr, cb in self.bus.subs if _intersects(expr, key)]
            else:  # the common case: exact subscribers by dict, patterns by matching
                targets = [cb for expr, cb in self.bus.exact.get(key, ())]
                targets += [cb for expr, cb in self.bus.patterns if _intersects(expr, key)]
        for cb in targets:
            cb(key, bytes(payload))

    def subscribe(self, key: str, callback: Callback) -> Handle:
        entry = (key, callback)
        with self.bus.lock:
            self.bus.subs.append(entry)
            self.bus.exact.setdefault(key, []).append(entry)
            if "*" in key:
                self.bus.patterns.append(entry)

        def undo():
            self._remove(self.bus.subs, entry)
            self._remove(self.bus.exact.get(key, []), entry)
            self._remove(self.bus.patterns, entry)

        h = _MemHandle(undo)
        self._handles.append(h)
        return h

    def _remove(self, items: list, entry) -> None:
        with self.bus.lock:
            if entry in items:
                items.remove(entry)

    def declare_token(self, key: str) -> Handle:
        with self.bus.lock:
            self.bus.tokens[key] = self.bus.tokens.get(key, 0) + 1
            watchers = [cb for expr, cb in self.bus.watchers if _intersects(expr, key)]
        for cb in watchers:
            cb(key, True)

        def drop():
            with self.bus.lock:
                self.bus.tokens[key] -= 1
                gone = self.bus.tokens[key] == 0
                if gone:
                    del self.bus.tokens[key]
                ws = [cb for expr, cb in self.bus.watchers if _intersects(expr, key)]
            if gone:
                for cb in ws:
                    cb(key, False)

        h = _MemHandle(drop)
        self._handles.append(h)
        return h

    def watch_alive(self, key_expr: str, callback: AliveCallback) -> Handle:
        entry = (key_expr, callback)
        with self.bus.lock:
            self.bus.watchers.append(entry)
            present = [k for k in self.bus.tokens if _intersects(key_expr, k)]
        for k in present:
            callback(k, True)
        h = _MemHandle(lambda: self._remove(self.bus.watchers, entry))
        self._handles.append(h)
        return h

    def close(self) -> None:
        for h in reversed(self._handles):
            h.undeclare()
        self._handles.clear()
        self.closed = True

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# --- zenoh ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ZenohOptions:
    """How to open a session: a JSON5 config file and/or endpoint shortcuts."""

    config_file: str | None = None
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    mode: str | None = None  # peer | client | router; default: client when connecting, else peer
    multicast_scouting: bool = False  # off unless asked: tests and containers must not scout
    connect_timeout_s: float | None = None  # keep retrying the connect endpoints this long (containers
    # start in any order); None: zenoh's default, which for a client is to fail at once
    insecure: bool = False  # allow plain TCP and no access control (the user's explicit choice)

    def to_config(self):
        import zenoh

        try:
            conf = zenoh.Config.from_file(self.config_file) if self.config_file else zenoh.Config()
        except Exception as exc:  # zenoh raises ZError for unreadable or invalid JSON5
            raise LinkConfigError(f"cannot read zenoh config {self.config_file}: {_zenoh_words(exc)}") from None
        mode = self.mode or ("client" if self.connect and not self.listen else "peer")
        if not self.config_file or self.mode:
            conf.insert_json5("mode", json.dumps(mode))
        if not self.multicast_scouting:
            conf.insert_json5("scouting/multicast/enabled", "false")
        if self.connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        if self.listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        if self.connect_timeout_s is not None:
            conf.insert_json5("connect/timeout_ms", str(int(self.connect_timeout_s * 1000)))
            conf.insert_json5("connect/retry", json.dumps({"period_init_ms": 250, "period_max_ms": 1000,
                                                           "period_increase_factor": 2}))
        if not self.insecure:
            why = insecurity(conf)
            if why:
                where = f"zenoh config {self.config_file}" if self.config_file else "the zenoh options"
                raise LinkConfigError(f"refusing {where}: " + "; ".join(why)
                                + " (give a TLS config, see docs/security.md, or --insecure)")
        return conf


class ZenohTransport:
    """A zenoh-python session; callbacks run on zenoh's threads."""

    def __init__(self, options: ZenohOptions):
        import zenoh

        self._zenoh = zenoh
        conf = options.to_config()
        self._listen = listen_endpoints(conf)
        if options.insecure:  # said on every start, so nobody runs it by accident
            print(INSECURE_WARNING, file=sys.stderr, flush=True)
        try:
            self.session = zenoh.open(conf)
        except Exception as exc:
            raise LinkError(f"cannot open a zenoh session: {exc}") from None
        self._publishers: dict[str, object] = {}
        self._handles: list = []
        self._lock = threading.Lock()
        self._congestion = None  # zenoh's default for a put: drop what a full queue cannot take

    def lossless(self) -> None:
        """Every put waits for queue space rather than being dropped (``CongestionControl.BLOCK``):
        the lockstep clock counts what each receiver is owed, so a message the router drops for a
        receiver busy for a moment (a process starting, a container sharing the CPU) would leave
        it waiting out its step budget. In realtime a full queue drops, as a radio does."""
        with self._lock:
            self._congestion = self._zenoh.CongestionControl.BLOCK
            for pub in self._publishers.values():
                pub.undeclare()
            self._publishers.clear()

    def publish(self, key: str, payload: bytes) -> None:
        with self._lock:
            pub = self._publishers.get(key)
            if pub is None:
                pub = (self.session.declare_publisher(key) if self._congestion is None else
                       self.session.declare_publisher(key, congestion_control=self._congestion))
                self._publishers[key] = pub
        pub.put(payload)

    def listening(self) -> list[str]:
        """The endpoints this session was configured to listen on (a router's, say)."""
        return list(self._listen)

    def put(self, key: str, payload: bytes) -> None:
        """A one-off put without a declared publisher (used by tests to inject bad traffic)."""
        self.session.put(key, payload)

    def subscribe(self, key: str, callback: Callback) -> Handle:
        def handler(sample):
            callback(str(sample.key_expr), sample.payload.to_bytes())

        sub = self.session.declare_subscriber(key, handler)
        self._handles.append(sub)
        return sub

    def declare_token(self, key: str) -> Handle:
        tok = self.session.liveliness().declare_token(key)
        self._handles.append(tok)
        return tok

    def watch_alive(self, key_expr: str, callback: AliveCallback) -> Handle:
        put = self._zenoh.SampleKind.PUT

        def handler(sample):
            callback(str(sample.key_expr), sample.kind == put)

        sub = self.session.liveliness().declare_subscriber(key_expr, handler, history=True)
        self._handles.append(sub)
        return sub

    def close(self) -> None:
        for h in reversed(self._handles):
            try:
                h.undeclare()
            except Exception:  # already undeclared by its owner: nothing left to release
                pass
        self._handles.clear()
        for pub in self._publishers.values():
            try:
                pub.undeclare()
            except Exception:
                pass
        self._publishers.clear()
        if not self.session.is_closed():
            self.session.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def add_zenoh_arguments(parser) -> None:
    """The zenoh-python examples' conventions: --zenoh-config FILE, --connect, --listen, --mode."""
    parser.add_argument("--zenoh-config", metavar="FILE", help="zenoh JSON5 config (endpoints, TLS, auth)")
    parser.add_argument("--connect", "-e", action="append", default=[], metavar="ENDPOINT",
                        help="endpoint to connect to, e.g. tcp/127.0.0.1:7447")
    parser.add_argument("--listen", "-l", action="append", default=[], metavar="ENDPOINT",
                        help="endpoint to listen on")
    parser.add_argument("--mode", choices=("peer", "client", "router"), help="zenoh session mode")
    parser.add_argument("--connect-timeout", type=float, metavar="S",
                        help="keep retrying the connect endpoints for S seconds (default: fail at once)")
    parser.add_argument("--insecure", action="store_true",
                        help="allow plain TCP, no client certificates and no access control (says so on start)")


def zenoh_options_from_args(args) -> ZenohOptions:
    return ZenohOptions(args.zenoh_config, tuple(args.connect), tuple(args.listen), args.mode,
                        connect_timeout_s=args.connect_timeout, insecure=args.insecure)
