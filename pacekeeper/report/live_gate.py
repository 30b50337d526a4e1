"""The live view's door: a WebSocket relay in front of the Foxglove server that checks who asks.

A browser lets any web page open a WebSocket to any address, the operator's loopback included,
and read what comes back: without a check, a page the operator happens to open could watch the
fleet live (cross-site WebSocket reading). A browser always says which page asks (the
``Origin`` header) and a page cannot forge it, so the gate admits only the origins on its
allow-list (the Foxglove app's and local pages by default) and clients that send none (not a
browser: a script, the Foxglove desktop app's native socket). ``token``: for use beyond this
machine, a secret every client must also give as ``?token=...`` in the URL.

The Foxglove SDK's server has no such check, so it listens on a loopback port of its own and the
gate relays each admitted connection to it, frame for frame, with the subprotocol the client
asked for (websockets, the library the tests already spoke Foxglove's protocol with). That port
speaks only TLS (``wss://``), on a certificate made for this view alone and trusted by the gate
alone (``upstream_tls``): a page that aims at it directly, past the gate, fails the handshake in
any browser, whatever its Origin.
"""

from __future__ import annotations

import asyncio
import hmac
import logging
import threading
from urllib.parse import parse_qs, urlsplit

log = logging.getLogger("pacekeeper.live")

SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
# the Foxglove web app, pages served from this machine, and the desktop app's own pages
DEFAULT_ORIGINS = ("https://app.foxglove.dev", "https://studio.foxglove.dev", "http://localhost", "https://localhost",
                   "http://127.0.0.1", "https://127.0.0.1", "file://")
START_TIMEOUT_S = 10.0


class LiveGateError(RuntimeError):
    """The gate could not listen where it was asked to."""


def upstream_tls() -> tuple[bytes, bytes]:
    """``(certificate, key)``, PEM: a self-signed certificate for 127.0.0.1 made for one view,
    its key never written anywhere (the cryptography package, as for the fleet's CA)."""
    import datetime
    import ipaddress

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "pacekeeper live view upstream")])
    now = datetime.datetime.now(datetime.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=7))
            .add_extension(x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
                           critical=False)
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .sign(key, hashes.SHA256()))
    return (cert.public_bytes(serialization.Encoding.PEM),
            key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                              serialization.NoEncryption()))


def origin_allowed(origin: str | None, allowed: tuple[str, ...] | list[str]) -> bool:
    """Whether a handshake's ``Origin`` is on the allow-list: the same scheme and host, and the
    same port where the entry names one. No ``Origin``: not a browser, admitted (a browser always
    sends one; ``null``, what a sandboxed page sends, is refused)."""
    if origin is None:
        return True
    try:
        got = urlsplit(origin.strip().lower())
        got_port = got.port
    except ValueError:
        return False
    for entry in allowed:
        want = urlsplit(entry.strip().lower())
        if got.scheme == want.scheme and got.hostname == want.hostname and (want.port is None or got_port == want.port):
            return True
    return False


class LiveGate:
    """Listens on ``host:port`` (0: a free one, then in ``self.port``) in a thread of its own and
    relays admitted clients to the Foxglove server on ``127.0.0.1:upstream_port``. Refusals are
    counted (``refused``) and logged."""

    def __init__(self, host: str, port: int, upstream_port: int, *, origins=DEFAULT_ORIGINS, token: str | None = None,
                 upstream_cert: bytes | None = None):
        """``upstream_cert``: the Foxglove server's certificate (PEM), the only one the relay
        trusts for it; None: a plain ``ws://`` upstream (tests of the gate alone)."""
        self.host, self.upstream_port = host, upstream_port
        self._upstream_ssl = None
        if upstream_cert is not None:
            import ssl

            self._upstream_ssl = ssl.create_default_context(cadata=upstream_cert.decode())
        self.origins, self.token = tuple(origins), token
        self.refused = 0
        self.port: int | None = None
        self._loop = asyncio.new_event_loop()
        self._stop: asyncio.Future | None = None
        self._error: BaseException | None = None
        started = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(port, started), name="live-gate", daemon=True)
        self._thread.start()
        if not started.wait(START_TIMEOUT_S) or self._error is not None:
            raise LiveGateError(f"live view: cannot serve on {host}:{port}: {self._error}")

    def _run(self, port: int, started: threading.Event) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self._main(port, started))
        except BaseException as exc:  # noqa: BLE001 - said to the caller waiting in __init__
            self._error = exc
            started.set()
        finally:
            self._loop.close()

    async def _main(self, port: int, started: threading.Event) -> None:
        from websockets.asyncio.server import serve

        self._stop = self._loop.create_future()
        async with serve(self._relay, self.host, port, process_request=self._check, subprotocols=list(SUBPROTOCOLS),
                         max_size=None) as server:
            self.port = server.sockets[0].getsockname()[1]
            started.set()
            await self._stop

    def _check(self, connection, request):
        """The handshake: a foreign Origin, or a missing or wrong token, gets 403 and nothing else."""
        origin = request.headers.get("Origin")
        why = None
        if not origin_allowed(origin, self.origins):
            why = f"origin {origin!r} is not on the allow-list (--live-origin)"
        elif self.token is not None:
            given = (parse_qs(urlsplit(request.path).query).get("token") or [""])[0]
            if not hmac.compare_digest(given.encode(), self.token.encode()):
                why = "no or a wrong token"
        if why is None:
            return None
        self.refused += 1
        log.warning("live view: refused a client: %s", why)
        return connection.respond(403, f"live view: {why}\n")

    async def _relay(self, client) -> None:
        from websockets.asyncio.client import connect
        from websockets.exceptions import ConnectionClosed

        try:
            scheme = "ws" if self._upstream_ssl is None else "wss"
            async with connect(f"{scheme}://127.0.0.1:{self.upstream_port}", ssl=self._upstream_ssl,
                               subprotocols=[client.subprotocol] if client.subprotocol else None,
                               max_size=None) as upstream:
                async def pump(src, dst):
                    async for frame in src:
                        await dst.send(frame)

                tasks = {asyncio.create_task(pump(client, upstream)), asyncio.create_task(pump(upstream, client))}
                done, pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
                for t in pending:
                    t.cancel()
                for t in done:  # a closed side ends the relay; anything else is said
                    if t.exception() is not None and not isinstance(t.exception(), ConnectionClosed):
                        log.warning("live view: relay ended: %r", t.exception())
        except (OSError, ConnectionClosed) as exc:
            log.warning("live view: relay to the Foxglove server failed: %r", exc)

    def close(self) -> None:
        if self._stop is not None and not self._loop.is_closed():
            self._loop.call_soon_threadsafe(lambda: self._stop.done() or self._stop.set_result(None))
        self._thread.join(timeout=5.0)
