"""Fleet wire format: Zenoh key expressions and versioned msgpack payloads, with validation.

Every payload is a msgpack map carrying ``"v": SCHEMA``. ``decode_*`` return a typed message or
raise ``WireError`` with a short reason; receivers count and log the reason and drop the
message, so nothing malformed, spoofed, NaN or out of range reaches the law.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import msgpack

SCHEMA = 2  # 2: the safe state's hold is one string of ids (a list of them cost a decode per element)
DEFAULT_PREFIX = "pk"

# Sanity ranges: far outside anything a mission produces, tight enough to stop garbage.
GAMMA_RANGE_S = (-1e6, 1e6)
RATE_RANGE = (0.0, 3.0)
TIME_RANGE_S = (-1e3, 1e7)
POS_RANGE_M = 1e7
# The largest payload any message of ours needs (a safe state naming a few hundred vehicles is a
# few kB); anything bigger is dropped undecoded. (zenoh 1.10's transport/link/rx/max_message_size
# did not stop a 10 MB put reaching a subscriber here, so this check is the cap.)
MAX_PAYLOAD_BYTES = 16 * 1024
MAX_HOLD_IDS = 10_000


# What each kind may cost to decode, checked before and during msgpack's work: its payload size,
# and msgpack's own caps on container and string lengths (a sender's fields are a flat map; the
# only arrays are a sensor's two 3-vectors). A within-cap bomb then costs about a real state's
# decode (bench/wire_rejection.py), not 190 times it.
@dataclass(frozen=True)
class KindLimits:
    max_bytes: int
    max_array_len: int = 0
    max_map_len: int = 16
    max_str_len: int = 128


LIMITS = {
    "state": KindLimits(256),
    "pace": KindLimits(192),
    "epoch": KindLimits(192),
    "clock_req": KindLimits(128),
    "clock_rep": KindLimits(192),
    "sensor": KindLimits(256, max_array_len=3),
    "obstacle": KindLimits(192),
    # lockstep: channel -> messages sent during the tick before (a few per vehicle and key)
    "grant": KindLimits(MAX_PAYLOAD_BYTES, max_map_len=MAX_HOLD_IDS),
    "done": KindLimits(4096, max_map_len=256),
    # sized by the fleet: one string of ids (written by the ground station alone, router ACL)
    "safe": KindLimits(MAX_PAYLOAD_BYTES, max_str_len=MAX_PAYLOAD_BYTES),
}


class WireError(ValueError):
    """A payload that must be dropped; ``reason`` is a short counter name."""

    def __init__(self, reason: str, detail: str = ""):
        self.reason = reason
        super().__init__(f"{reason}: {detail}" if detail else reason)


@dataclass(frozen=True)
class Keys:
    """Key expressions of one mission (docs/network.md, keys)."""

    prefix: str
    mission: str

    @property
    def root(self) -> str:
        return f"{self.prefix}/{self.mission}"

    def state(self, vid: str) -> str:
        return f"{self.root}/agent/{vid}/state"

    def telemetry(self, vid: str) -> str:
        return f"{self.root}/agent/{vid}/telemetry"

    @property
    def pace(self) -> str:
        return f"{self.root}/pace"

    def obstacle(self, oid: str) -> str:
        return f"{self.root}/obstacle/{oid}"

    def sensor(self, oid: str) -> str:
        """Raw obstacle measurements from the obstacle simulator (until sensing moves to MAVLink)."""
        return f"{self.root}/sensor/{oid}"

    def proxy(self, vid: str) -> str:
        """A vehicle's state as the ground station measures it (its own telemetry, placed on its
        path), while its agent is down, frozen or stale."""
        return f"{self.root}/proxy/{vid}/state"

    @property
    def safe(self) -> str:
        """The safe state: which vehicles hold (docs/law.md, safe state)."""
        return f"{self.root}/safe"

    @property
    def epoch(self) -> str:
        return f"{self.root}/epoch"

    def clock_request(self, vid: str) -> str:
        """An agent process's clock exchange with the ground station (fleetlink/clock.py), named
        by the first vehicle it hosts."""
        return f"{self.root}/clock/req/{vid}"

    @property
    def clock_request_all(self) -> str:
        return f"{self.root}/clock/req/*"

    def clock_reply(self, vid: str) -> str:
        return f"{self.root}/clock/rep/{vid}"

    @property
    def clock_grant(self) -> str:
        """Lockstep: the clock authority grants tick k (fleetlink/lockstep.py)."""
        return f"{self.root}/clock/grant"

    def clock_done(self, name: str) -> str:
        """Lockstep: participant ``name`` has done its tick."""
        return f"{self.root}/clock/done/{name}"

    def clock_member(self, name: str) -> str:
        """Lockstep: participant ``name`` is in the barrier (a liveliness token)."""
        return f"{self.root}/clock/member/{name}"

    @property
    def clock_member_all(self) -> str:
        return f"{self.root}/clock/member/*"

    def alive(self, name: str) -> str:
        return f"{self.root}/alive/{name}"

    @property
    def alive_all(self) -> str:
        return f"{self.root}/alive/*"


@dataclass(frozen=True)
class StateMsg:
    id: str
    seq: int
    t_s: float  # mission time of the sender's tick
    gamma: float
    gamma_dot: float
    role: str
    # on a proxy key only: the ground station's word over the agent's own, fresh or not (the
    # agent is disputed: its word is not where its vehicle is; docs/law.md)
    overrides: bool = False

    def gamma_at(self, t_s: float) -> float:
        """The sender's gamma carried on to mission time ``t_s`` at its own rate."""
        return self.gamma + self.gamma_dot * (t_s - self.t_s)


@dataclass(frozen=True)
class PaceMsg:
    seq: int
    t_s: float
    pace: float
    pace_dot: float


@dataclass(frozen=True)
class EpochMsg:
    seq: int
    epoch_utc_s: float  # mission time 0 on the ground station's clock (UTC, fleetlink/clock.py)
    speedup: float


@dataclass(frozen=True)
class ClockRequestMsg:
    seq: int
    t1: float  # the client's clock as it sends [UTC s]


@dataclass(frozen=True)
class ClockReplyMsg:
    seq: int
    t1: float  # echoed
    t2: float  # the ground station's clock on receipt
    t3: float  # ... and as it replies


@dataclass(frozen=True)
class SensorMsg:
    seq: int
    t_s: float
    pos_enu_m: tuple[float, float, float]
    vel_enu_mps: tuple[float, float, float]


@dataclass(frozen=True)
class SafeMsg:
    seq: int
    t_s: float
    hold: tuple[str, ...]  # the vehicles that hold now



def _pack(kind: str, fields: dict) -> bytes:
    return msgpack.packb({"v": SCHEMA, "type": kind, **fields}, use_bin_type=True)


def encode_state(m: StateMsg) -> bytes:
    d = {"id": m.id, "seq": m.seq, "t": m.t_s, "gamma": m.gamma, "gamma_dot": m.gamma_dot, "role": m.role}
    if m.overrides:  # only then: every other state is the bytes it always was
        d["over"] = True
    return _pack("state", d)


def encode_pace(m: PaceMsg) -> bytes:
    return _pack("pace", {"seq": m.seq, "t": m.t_s, "pace": m.pace, "pace_dot": m.pace_dot})


def encode_epoch(m: EpochMsg) -> bytes:
    return _pack("epoch", {"seq": m.seq, "epoch": m.epoch_utc_s, "speedup": m.speedup})


# Clock stamps are UTC seconds: within a century of 2026 either way
CLOCK_RANGE_S = (0.0, 5e9)


def encode_clock_request(m: ClockRequestMsg) -> bytes:
    return _pack("clock_req", {"seq": m.seq, "t1": m.t1})


def decode_clock_request(payload: bytes) -> ClockRequestMsg:
    d = _unpack(payload, "clock_req")
    return ClockRequestMsg(_seq(d), _num(d, "t1", *CLOCK_RANGE_S))


def encode_clock_reply(m: ClockReplyMsg) -> bytes:
    return _pack("clock_rep", {"seq": m.seq, "t1": m.t1, "t2": m.t2, "t3": m.t3})


def decode_clock_reply(payload: bytes) -> ClockReplyMsg:
    d = _unpack(payload, "clock_rep")
    return ClockReplyMsg(_seq(d), _num(d, "t1", *CLOCK_RANGE_S), _num(d, "t2", *CLOCK_RANGE_S),
                         _num(d, "t3", *CLOCK_RANGE_S))


def encode_sensor(m: SensorMsg) -> bytes:
    return _pack("sensor", {"seq": m.seq, "t": m.t_s, "pos": list(m.pos_enu_m), "vel": list(m.vel_enu_mps)})


def encode_map(kind: str, fields: dict) -> bytes:
    """Free-form messages (telemetry, obstacle estimates): same envelope, not read by the law."""
    return _pack(kind, fields)


def _unpack(payload: bytes, kind: str) -> dict:
    lim = LIMITS[kind]
    if len(payload) > lim.max_bytes:  # before msgpack sees it: no time or memory spent on it
        raise WireError("oversized", f"{len(payload)} bytes > {lim.max_bytes} for {kind}")
    try:
        data = msgpack.unpackb(payload, raw=False, strict_map_key=True, max_bin_len=0, max_ext_len=0,
                               max_array_len=lim.max_array_len, max_map_len=lim.max_map_len,
                               max_str_len=lim.max_str_len)
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise WireError("malformed", type(exc).__name__) from None
    if not isinstance(data, dict):
        raise WireError("malformed", "not a map")
    if data.get("v") != SCHEMA:
        raise WireError("schema", f"version {data.get('v')!r}")
    if data.get("type") != kind:
        raise WireError("malformed", f"type {data.get('type')!r}, expected {kind}")
    return data


def _num(data: dict, key: str, lo: float, hi: float) -> float:
    value = data.get(key)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise WireError("malformed", f"{key} is not a number")
    value = float(value)
    if not math.isfinite(value):
        raise WireError("non_finite", key)
    if not lo <= value <= hi:
        raise WireError("out_of_range", f"{key}={value!r}")
    return value


def _seq(data: dict) -> int:
    value = data.get("seq")
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise WireError("malformed", "seq")
    return value


def decode_state(payload: bytes) -> StateMsg:
    d = _unpack(payload, "state")
    vid, role = d.get("id"), d.get("role")
    if not isinstance(vid, str) or role not in ("leader", "follower"):
        raise WireError("malformed", "id/role")
    over = d.get("over", False)
    if not isinstance(over, bool):
        raise WireError("malformed", "over")
    return StateMsg(vid, _seq(d), _num(d, "t", *TIME_RANGE_S), _num(d, "gamma", *GAMMA_RANGE_S),
                    _num(d, "gamma_dot", *RATE_RANGE), role, over)


def encode_safe(m: SafeMsg) -> bytes:
    # one string, ids joined by ',' (never in an id, coordination.mission): one object to decode
    return _pack("safe", {"seq": m.seq, "t": m.t_s, "hold": ",".join(m.hold)})


def decode_safe(payload: bytes) -> SafeMsg:
    d = _unpack(payload, "safe")
    hold = d.get("hold")
    if not isinstance(hold, str):
        raise WireError("malformed", "hold")
    ids = tuple(hold.split(",")) if hold else ()
    if len(ids) > MAX_HOLD_IDS or not all(ids):
        raise WireError("malformed", "hold")
    return SafeMsg(_seq(d), _num(d, "t", *TIME_RANGE_S), ids)


@dataclass(frozen=True)
class ObstacleMsg:
    seq: int
    t_s: float
    s_s: float  # the obstacle's estimated virtual time (eq. 13)
    pace_o: float  # and pace (eq. 14)


def encode_obstacle(m: ObstacleMsg) -> bytes:
    return _pack("obstacle", {"seq": m.seq, "t": m.t_s, "s": m.s_s, "pace_o": m.pace_o})


def decode_obstacle(payload: bytes) -> ObstacleMsg:
    d = _unpack(payload, "obstacle")
    return ObstacleMsg(_seq(d), _num(d, "t", *TIME_RANGE_S), _num(d, "s", *GAMMA_RANGE_S), _num(d, "pace_o", *RATE_RANGE))


def decode_pace(payload: bytes) -> PaceMsg:
    d = _unpack(payload, "pace")
    return PaceMsg(_seq(d), _num(d, "t", *TIME_RANGE_S), _num(d, "pace", *RATE_RANGE), _num(d, "pace_dot", -10, 10))


def decode_epoch(payload: bytes) -> EpochMsg:
    d = _unpack(payload, "epoch")
    return EpochMsg(_seq(d), _num(d, "epoch", *CLOCK_RANGE_S), _num(d, "speedup", 1e-3, 1e3))


def decode_sensor(payload: bytes) -> SensorMsg:
    d = _unpack(payload, "sensor")
    pos, vel = d.get("pos"), d.get("vel")
    if not (isinstance(pos, list) and isinstance(vel, list) and len(pos) == 3 and len(vel) == 3):
        raise WireError("malformed", "pos/vel")
    p = tuple(_num({"x": x}, "x", -POS_RANGE_M, POS_RANGE_M) for x in pos)
    v = tuple(_num({"x": x}, "x", -1e3, 1e3) for x in vel)
    return SensorMsg(_seq(d), _num(d, "t", *TIME_RANGE_S), p, v)


# --- lockstep (fleetlink/lockstep.py) -------------------------------------------------------------

MAX_COUNT = 2**53


@dataclass(frozen=True)
class GrantMsg:
    seq: int  # the tick granted, k (mission time k dt; -2 and -1: the start-up's drain and prime)
    counts: dict  # MAVLink channel -> messages its sender had sent when it reported tick k-1 done
    end: bool = False  # the mission is over: no more ticks


@dataclass(frozen=True)
class DoneMsg:
    seq: int  # the tick done (-3 ready, -2 drained, -1 primed: the start-up)
    name: str
    sent: dict  # MAVLink channel -> messages sent on it so far


def _counts(d: dict, key: str) -> dict:
    value = d.get(key)
    if not isinstance(value, dict) or not all(
            isinstance(c, str) and isinstance(n, int) and not isinstance(n, bool) and 0 <= n <= MAX_COUNT
            for c, n in value.items()):
        raise WireError("malformed", key)
    return value


def encode_grant(m: GrantMsg) -> bytes:
    return _pack("grant", {"seq": m.seq, "counts": m.counts, "end": m.end})


def decode_grant(payload: bytes) -> GrantMsg:
    d = _unpack(payload, "grant")
    seq = d.get("seq")
    if not _tick(seq):
        raise WireError("malformed", "seq")
    return GrantMsg(seq, _counts(d, "counts"), bool(d.get("end")))


def encode_done(m: DoneMsg) -> bytes:
    return _pack("done", {"seq": m.seq, "name": m.name, "sent": m.sent})


def decode_done(payload: bytes) -> DoneMsg:
    d = _unpack(payload, "done")
    seq, name = d.get("seq"), d.get("name")
    if not _tick(seq) or not isinstance(name, str):
        raise WireError("malformed", "seq/name")
    return DoneMsg(seq, name, _counts(d, "sent"))


def _tick(value) -> bool:
    """A lockstep tick: 0, 1, ... or one of the start-up ticks (-3 ready, -2 drain, -1 prime)."""
    return isinstance(value, int) and not isinstance(value, bool) and -3 <= value <= MAX_COUNT
