"""The live view's door (pacekeeper/report/live_gate.py): a real Foxglove server behind the gate,
real WebSocket handshakes on loopback. A page from a foreign site gets 403 and no data; the
Foxglove app, local pages and non-browser clients get the channels; with a token, only who
gives it."""

from __future__ import annotations

import json

import pytest

from coordination.mission import mission_from_dict
from pacekeeper.report.foxglove_view import LiveView
from pacekeeper.report.live_gate import origin_allowed

pytestmark = pytest.mark.timeout(60)


@pytest.fixture()
def live(mission_72_data):
    views = []

    def start(**kw):
        view = LiveView(mission_from_dict(mission_72_data), "127.0.0.1", 0, **kw)
        views.append(view)
        return view

    yield start
    for v in views:
        v.close()


def first_op(port: int, origin: str | None, path: str = "") -> dict:
    """Connect as a browser page from ``origin`` would (None: not a browser) and read the
    server's first message, its advertisement of itself."""
    from websockets.sync.client import connect

    with connect(f"ws://127.0.0.1:{port}{path}", subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"],
                 origin=origin, open_timeout=5) as ws:
        return json.loads(ws.recv(timeout=5))


def test_a_page_from_a_foreign_site_gets_no_live_data(live):
    from websockets.exceptions import InvalidStatus

    view = live()
    for origin in ("https://evil.example", "null", "http://localhost.evil.example", "https://app.foxglove.dev.evil.example"):
        with pytest.raises(InvalidStatus) as err:
            first_op(view.port, origin)
        assert err.value.response.status_code == 403
    assert view.gate.refused == 4


def test_the_foxglove_server_behind_the_gate_answers_no_page_that_goes_around_it(live):
    """Its own loopback port speaks TLS on a certificate only the gate trusts: a page aimed at it
    directly, with any Origin, fails the handshake as a browser does (plain ws:// or a wss://
    that checks the certificate), and nothing of the fleet comes back."""
    import ssl

    from websockets.sync.client import connect

    view = live()
    upstream = view.server.port
    assert upstream != view.port
    for origin in ("https://evil.example", "https://app.foxglove.dev", None):
        for url, tls in ((f"ws://127.0.0.1:{upstream}", None), (f"wss://127.0.0.1:{upstream}", ssl.create_default_context())):
            with pytest.raises(Exception) as err:
                with connect(url, ssl=tls, subprotocols=["foxglove.sdk.v1"], origin=origin, open_timeout=5) as ws:
                    ws.recv(timeout=5)
            assert not isinstance(err.value, TimeoutError), err.value
    assert first_op(view.port, "https://app.foxglove.dev")["op"] == "serverInfo"  # the gate still relays


def test_the_foxglove_app_local_pages_and_scripts_get_the_fleet(live):
    view = live()
    for origin in (None, "https://app.foxglove.dev", "http://localhost:8080", "http://127.0.0.1:3000"):
        assert first_op(view.port, origin)["op"] == "serverInfo"
    assert view.gate.refused == 0


def test_with_a_token_only_who_gives_it_is_let_in(live):
    from websockets.exceptions import InvalidStatus

    view = live(token="s3cret", origins=("https://ops.example",))
    assert first_op(view.port, "https://ops.example", "/?token=s3cret")["op"] == "serverInfo"
    for origin, path in (("https://ops.example", ""), ("https://ops.example", "/?token=wrong"),
                         (None, "/?token=s3crex"), ("https://app.foxglove.dev", "/?token=s3cret")):
        with pytest.raises(InvalidStatus):
            first_op(view.port, origin, path)
    assert view.gate.refused == 4


def test_origin_rules():
    allowed = ("https://app.foxglove.dev", "http://localhost", "http://10.0.0.5:8080")
    assert origin_allowed(None, allowed)
    assert origin_allowed("HTTPS://App.Foxglove.Dev", allowed)
    assert origin_allowed("http://localhost:5173", allowed)  # no port in the entry: any
    assert origin_allowed("http://10.0.0.5:8080", allowed) and not origin_allowed("http://10.0.0.5:8081", allowed)
    assert not origin_allowed("https://localhost", allowed)  # another scheme
    assert not origin_allowed("null", allowed) and not origin_allowed("http://[::1", allowed)
