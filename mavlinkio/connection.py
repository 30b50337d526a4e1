"""A MAVLink 2 connection written as every MAVLink tool writes it, opened by pymavlink's mavutil.

``udpin:HOST:PORT`` (listen; answer whoever sent last), ``udpout:HOST:PORT`` (send there; the
old ``HOST:PORT`` form means this), ``tcp:HOST:PORT`` (client, as to ArduPilot SITL's 5760),
``tcpin:HOST:PORT`` (wait for the autopilot to connect) and a serial ``DEVICE[,BAUD]`` (a
telemetry radio, ``/dev/ttyUSB0,57600``). mavutil owns the sockets and the serial port; here
are the codec (ours, so that signing cannot be locked out: ``mavlinkio.signing``), reading with
a deadline, commands with their acknowledgement, and a link that is reopened, never fatal, when
the autopilot is not there yet or goes away.
"""

from __future__ import annotations

import contextlib
import ipaddress
import io
import logging
import math
import select
import time
from dataclasses import dataclass

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from .signing import signed_codec, stamp, wall_ticks

log = logging.getLogger("pacekeeper.mavlink")

REOPEN_EVERY_S = 1.0  # real seconds between two attempts to open a link that is not there
DEFAULT_BAUD = 57600  # SiK telemetry radios
MAX_READ_PER_POLL = 2000  # messages read in one poll, so a flood cannot stall the caller


class LinkUrlError(ValueError):
    """A connection string that names no MAVLink link."""


@dataclass(frozen=True)
class LinkUrl:
    kind: str  # udpin | udpout | tcp | tcpin | serial
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = DEFAULT_BAUD

    @property
    def device_string(self) -> str:
        """What ``mavutil.mavlink_connection`` takes."""
        return self.device if self.kind == "serial" else f"{self.kind}:{self.host}:{self.port}"

    def __str__(self) -> str:
        return f"{self.device},{self.baud}" if self.kind == "serial" else self.device_string


def _loopback(host: str | None) -> bool:
    """Whether ``host`` names this machine's loopback (127.0.0.0/8, ::1 or localhost)."""
    if host in ("localhost", None):
        return host == "localhost"
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def parse_link_url(text: str) -> LinkUrl:
    """``udpin:H:P``, ``udpout:H:P``, ``udp:H:P`` (= udpin, as MAVProxy reads it), ``tcp:H:P``,
    ``tcpin:H:P``, ``H:P`` (= udpout), or a serial ``DEVICE[,BAUD]`` (a path starting with ``/``
    or ``COM``)."""
    s = str(text).strip()
    if not s:
        raise LinkUrlError("an empty MAVLink connection string")
    if s.startswith("/") or s.upper().startswith("COM"):
        device, _, baud = s.partition(",")
        try:
            rate = int(baud) if baud else DEFAULT_BAUD
        except ValueError:
            raise LinkUrlError(f"{s!r}: the baud rate after ',' must be an integer") from None
        if rate <= 0:
            raise LinkUrlError(f"{s!r}: the baud rate must be positive")
        return LinkUrl("serial", device=device, baud=rate)
    kind, rest = "udpout", s
    head, sep, tail = s.partition(":")
    if sep and head in ("udpin", "udpout", "udp", "tcp", "tcpin"):
        kind, rest = ("udpin" if head == "udp" else head), tail
    host, sep, port = rest.rpartition(":")
    if not sep or not host:
        raise LinkUrlError(f"{s!r}: expected udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT, "
                           "HOST:PORT or a serial DEVICE[,BAUD]")
    try:
        number = int(port)
    except ValueError:
        raise LinkUrlError(f"{s!r}: the port must be an integer") from None
    if not 0 < number < 65536:
        raise LinkUrlError(f"{s!r}: port {number} out of range")
    return LinkUrl(kind, host=host, port=number)


class MavConnection:
    """One MAVLink 2 link to a vehicle (or, for a GCS, to its GCS port), with our signed codec."""

    def __init__(self, url: str | LinkUrl, *, sysid: int = 255, compid: int = mavlink.MAV_COMP_ID_MISSIONPLANNER,
                 signing_key: bytes | None = None, monotonic=time.monotonic):
        self.url = url if isinstance(url, LinkUrl) else parse_link_url(url)
        self.addr = str(self.url)
        self.sysid, self.compid, self.signing_key = sysid, compid, signing_key
        self.monotonic = monotonic
        self.mav = signed_codec(sysid, compid, signing_key)  # with a key: nothing unsigned, forgeries move nothing
        self.conn = None
        self.inbox: list = []
        self.bad_data = 0
        self.send_errors = 0
        self.last_send_error: str | None = None
        self.opens = 0
        self._last_open_try = -math.inf
        # lockstep (fleetlink/lockstep.py): while gated, ``poll`` reads nothing from the link and
        # only ``take`` does, so a step sees exactly the messages its tick is owed
        self.gated = False
        self.sent = 0  # messages written (lockstep counts them per tick)
        self._open()

    # --- the link -----------------------------------------------------------------------------

    def _open(self) -> bool:
        self._last_open_try = self.monotonic()
        u = self.url
        try:
            with contextlib.redirect_stdout(io.StringIO()):  # mavutil prints its retries
                conn = mavutil.mavlink_connection(u.device_string, baud=u.baud, source_system=self.sysid,
                                                  source_component=self.compid, retries=0, autoreconnect=False)
        except Exception as exc:  # refused, no such device, unknown host: tried again later
            if self.opens == 0 and self.conn is None:
                log.info("MAVLink link %s not open yet: %s", self.addr, exc)
            self.last_send_error = str(exc)
            return False
        if u.kind == "udpout" and _loopback(u.host):
            # a vehicle on this machine: the client's socket on loopback too, not on every
            # interface (an unbound UDP socket takes 0.0.0.0 at its first send)
            with contextlib.suppress(OSError):
                conn.port.bind(("127.0.0.1", 0))
        conn.mav = self.mav  # our codec, shared over reopenings: signing timestamps carry on
        conn.first_byte = False  # never let mavutil swap the codec for one of its own
        self.conn = conn
        self.opens += 1
        if self.opens > 1:
            log.warning("MAVLink link %s open again", self.addr)
        return True

    def _broken(self, exc: BaseException) -> None:
        log.warning("MAVLink link %s lost (%s): reopening", self.addr, exc)
        self._close_conn()

    def _close_conn(self) -> None:
        conn, self.conn = self.conn, None
        if conn is not None:
            with contextlib.suppress(Exception), contextlib.redirect_stdout(io.StringIO()):
                conn.close()

    def _ensure_open(self) -> bool:
        if self.conn is None and self.monotonic() - self._last_open_try >= REOPEN_EVERY_S:
            self._open()
        return self.conn is not None

    @property
    def is_open(self) -> bool:
        return self.conn is not None

    @property
    def local_address(self) -> tuple | None:
        """Where this end of a UDP or TCP link sends from (None before the first datagram)."""
        port = getattr(self.conn, "port", None)
        try:
            return port.getsockname() if port is not None else None
        except OSError:
            return None

    # --- sending ------------------------------------------------------------------------------

    def send(self, msg) -> None:
        stamp(self.mav)
        self.send_raw(msg.pack(self.mav))

    def send_raw(self, data: bytes) -> None:
        if not self._ensure_open():
            self.send_errors += 1
            return
        try:
            self.conn.write(data)
            self.sent += 1
        except OSError as exc:  # no route for now: counted; the missing heartbeats report the loss
            self.send_errors += 1
            self.last_send_error = exc.strerror or str(exc)
            if self.url.kind in ("tcp", "serial"):
                self._broken(exc)

    # --- receiving ----------------------------------------------------------------------------

    def _drain(self, limit: int | None = None) -> list:
        out = []
        if not self._ensure_open():
            return out
        for _ in range(MAX_READ_PER_POLL):
            if limit is not None and len(out) >= limit:
                break
            try:
                m = self.conn.recv_msg()  # (not wrapped per message: redirecting stdout is process-wide)
            except Exception as exc:  # a reset TCP link, an unplugged radio, garbage pymavlink chokes on
                if self.url.kind in ("tcp", "serial"):
                    self._broken(exc)
                else:
                    self.bad_data += 1
                break
            if m is None:
                break
            if m.get_type() == "BAD_DATA":
                self.bad_data += 1
            else:
                out.append(m)
        return out

    def _wait(self, timeout_s: float) -> None:
        fd = getattr(self.conn, "fd", None) if self.conn is not None else None
        if fd is None:
            time.sleep(timeout_s)
            return
        try:
            select.select([fd], [], [], timeout_s)
        except (OSError, ValueError):
            time.sleep(timeout_s)

    def take(self, limit: int | None) -> list:
        """At most ``limit`` valid messages (None: all that are there), at once, gated or not."""
        got = self._drain(limit)
        self.inbox.extend(got)
        return got

    def poll(self, timeout_s: float = 0.0, *, full: bool = False) -> list:
        """What has arrived: returns as soon as something has (after draining the link), or after
        ``timeout_s``; ``full=True`` collects for the whole ``timeout_s``. Gated: nothing."""
        if self.gated:
            return []
        out = []
        deadline = self.monotonic() + timeout_s
        while True:
            got = self._drain()
            out.extend(got)
            if got and not full:
                break
            wait = deadline - self.monotonic()
            if wait <= 0:
                break
            self._wait(min(wait, 0.05))
        self.inbox.extend(out)
        return out

    def wait_for(self, kind: str, timeout_s: float = 5.0, predicate=None):
        """The first message of ``kind`` (and matching ``predicate``) within ``timeout_s``."""
        deadline = self.monotonic() + timeout_s
        while True:
            for i, m in enumerate(self.inbox):
                if m.get_type() == kind and (predicate is None or predicate(m)):
                    return self.inbox.pop(i)
            left = deadline - self.monotonic()
            if left <= 0:
                return None
            self.poll(min(0.05, left))

    def latest(self, kind: str, timeout_s: float = 2.0):
        """The newest ``kind`` message after dropping everything already received."""
        self.poll(0.0)
        self.inbox.clear()
        first = self.wait_for(kind, timeout_s)
        self.poll(0.0)
        newer = [m for m in self.inbox if m.get_type() == kind]
        return newer[-1] if newer else first

    def command(self, target: int, cmd: int, *params, timeout_s: float = 3.0):
        """COMMAND_LONG; the matching COMMAND_ACK, or None."""
        p = list(params) + [0.0] * (7 - len(params))
        self.inbox = [m for m in self.inbox if m.get_type() != "COMMAND_ACK"]
        self.send(self.mav.command_long_encode(target, 1, cmd, 0, *p))
        return self.wait_for("COMMAND_ACK", timeout_s, lambda m: m.command == cmd)

    def close(self) -> None:
        self._close_conn()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class SetupError(RuntimeError):
    """An autopilot could not be given its signing key."""


def setup_signing(url: str, key: bytes, *, timeout_s: float = 30.0, sysid: int = 255) -> int:
    """Give an autopilot its MAVLink 2 signing key (SETUP_SIGNING, as MAVProxy's ``signing
    setup`` sends it) over ``url``, a link the user trusts; the autopilot's system id. Nothing
    acknowledges SETUP_SIGNING: it is sent a few times, and the link then checked signed (an
    AUTOPILOT_VERSION asked for with the key must come back)."""
    with MavConnection(url, sysid=sysid) as plain:
        hb = plain.wait_for("HEARTBEAT", timeout_s, lambda m: m.autopilot != mavlink.MAV_AUTOPILOT_INVALID)
        if hb is None:
            raise SetupError(f"{url}: no autopilot heartbeat within {timeout_s:g} s")
        target = hb.get_srcSystem()
        for _ in range(3):
            plain.send(plain.mav.setup_signing_encode(target, hb.get_srcComponent(), list(key), wall_ticks()))
            time.sleep(0.1)
    with MavConnection(url, sysid=sysid, signing_key=key) as signed:
        for _ in range(3):
            ack = signed.command(target, mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
            if ack is not None and ack.result == mavlink.MAV_RESULT_ACCEPTED:
                return target
    raise SetupError(f"{url}: the autopilot does not answer a link signed with the new key")
