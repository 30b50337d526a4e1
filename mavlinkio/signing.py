"""MAVLink 2 signing that a forger or a replayer cannot use (docs/security.md, MAVLink).

pymavlink's ``check_signature`` records a stream's timestamp *before* it checks the signature,
so one unsigned-key packet with a far-future timestamp locks out every later genuine one; here
the signature is checked first, and only a genuine packet moves a stream's timestamp.

Senders stamp with the wall clock (10 us since 2015-01-01, never going backwards), as the
MAVLink signing spec recommends, so a receiver that restarts can refuse everything stamped before
it came up. The receiver's timestamps persist in a small owner-only file, as ArduPilot keeps
its own in storage, so a replay stays refused even if the wall clock was set back.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink

SIGNING_EPOCH_UNIX_S = 1420070400  # 2015-01-01T00:00:00Z
TICKS_PER_S = 100_000  # the timestamp counts 10 us
NEW_STREAM_MAX_AGE_TICKS = 60 * TICKS_PER_S  # a new stream at most a minute behind us (pymavlink's rule)
RESTART_SKEW_TICKS = TICKS_PER_S // 2  # wall clocks of sender and receiver may differ by this much


class SigningError(ValueError):
    """A signing key file that cannot be used."""


def wall_ticks(now_unix_s: float | None = None) -> int:
    return int(((time.time() if now_unix_s is None else now_unix_s) - SIGNING_EPOCH_UNIX_S) * TICKS_PER_S)


def stamp(mav: mavlink.MAVLink) -> None:
    """Before sending: the next signature's timestamp is the wall clock, or one more than the last."""
    if mav.signing.sign_outgoing:
        mav.signing.timestamp = max(mav.signing.timestamp, wall_ticks())


def read_key(path: str | Path) -> bytes:
    """A 32-byte secret from a file of 64 hex digits (what ``write_key`` writes)."""
    try:
        text = Path(path).read_text().strip()
        key = bytes.fromhex(text)
    except (OSError, ValueError) as exc:
        raise SigningError(f"signing key {path}: {exc}") from None
    if len(key) != 32:
        raise SigningError(f"signing key {path}: {len(key)} bytes, expected 32 (64 hex digits)")
    return key


def new_key() -> bytes:
    return os.urandom(32)


class SignedMAVLink(mavlink.MAVLink):
    """pymavlink's codec with the signature checked before any timestamp is believed."""

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        secret = self.signing.secret_key
        h = hashlib.new("sha256")
        h.update(secret)
        h.update(msgbuf[:-6])
        if h.digest()[:6] != bytes(msgbuf[-6:]):
            return False  # forged: it moves nothing
        tlow, thigh = self.mav_sign_unpacker.unpack(msgbuf[-12:-6])
        timestamp = tlow + (thigh << 32)
        stream = (msgbuf[-13], srcSystem, srcComponent)
        last = self.signing.stream_timestamps.get(stream)
        if last is not None:
            if timestamp <= last:
                return False  # a replay, or older than what this stream already sent
        elif timestamp < self.signing.timestamp - NEW_STREAM_MAX_AGE_TICKS or timestamp <= self.floor_ticks:
            return False  # a new stream stamped before we came up (or long ago): a replay
        self.signing.stream_timestamps[stream] = timestamp
        self.signing.timestamp = max(self.signing.timestamp, timestamp)
        return True

    floor_ticks: int = 0  # nothing stamped at or before this is accepted from a new stream


def signed_codec(sysid: int, compid: int, key: bytes | None, *, floor_ticks: int = 0,
                 share: mavlink.MAVLink | None = None) -> mavlink.MAVLink:
    """A robust MAVLink 2 codec; with ``key``, it signs everything it sends and accepts only
    packets signed with ``key`` (nothing unsigned), stamped after ``floor_ticks``.

    ``share``: another codec of the same key (another port of the same vehicle) whose signing
    state this one uses: one timestamp and one table of streams per key, as ArduPilot keeps them
    (GCS_Signing.cpp), so a packet seen on one port is a replay on every other."""
    mav = SignedMAVLink(None, srcSystem=sysid, srcComponent=compid)
    mav.robust_parsing = True
    if share is not None and key is not None:
        if share.signing.secret_key != key:
            raise SigningError("a signing state can only be shared by codecs of the same key")
        mav.signing = share.signing
        mav.floor_ticks = floor_ticks
        return mav
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = wall_ticks()
        mav.signing.allow_unsigned_callback = None  # an unsigned packet is refused
        mav.floor_ticks = floor_ticks
    return mav


class SigningState:
    """A receiver's timestamps across restarts: its own and every stream's, in an owner-only file.

    On start the floor for a new stream is the later of what was saved and the wall clock at
    start (less a skew allowance): a packet captured before the restart is older than both."""

    def __init__(self, path: str | Path | None, *, save_every_s: float = 1.0):
        self.path = Path(path) if path else None
        self.save_every_s = save_every_s
        self._saved_at = -float("inf")
        self.saved: dict = {}
        if self.path is not None and self.path.exists():
            try:
                self.saved = json.loads(self.path.read_text())
            except (OSError, ValueError):
                self.saved = {}  # unreadable: the wall-clock floor alone still holds

    def floor_ticks(self) -> int:
        saved = int(self.saved.get("timestamp", 0) or 0)
        streams = [int(v) for v in (self.saved.get("streams") or {}).values()]
        return max([saved, wall_ticks() - RESTART_SKEW_TICKS] + streams)

    def save(self, codecs: list, *, force: bool = False) -> None:
        now = time.monotonic()
        if self.path is None or (not force and now - self._saved_at < self.save_every_s):
            return
        self._saved_at = now
        streams: dict = {}
        timestamp = 0
        for mav in codecs:
            timestamp = max(timestamp, mav.signing.timestamp)
            for (link, sys_, comp), ts in mav.signing.stream_timestamps.items():
                k = f"{link}:{sys_}:{comp}"
                streams[k] = max(streams.get(k, 0), ts)
        tmp = self.path.with_suffix(".tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        try:
            os.write(fd, json.dumps({"timestamp": timestamp, "streams": streams}).encode())
        finally:
            os.close(fd)
        os.replace(tmp, self.path)


def mission_signing_keys(mission, key_files: dict | None = None) -> dict:
    """Each real vehicle's signing secret: from its key file (``ID -> path``), else the mission's
    ``mavlink.signing_key_hex``, else none (unsigned)."""
    out = {}
    for i, v in enumerate(mission.resolved["vehicles"]):
        vid = v["id"]
        if key_files and vid in key_files:
            out[vid] = read_key(key_files[vid])
        elif (v.get("mavlink") or {}).get("signing_key_hex"):
            out[vid] = bytes.fromhex(v["mavlink"]["signing_key_hex"])
    return out
