"""What a receiver holds of the fleet: validated, fault-injected, freshness-checked copies.

Each ``Inbox`` subscribes to exact keys only. A sample is accepted only if it arrives on the key
expected for that sender, decodes, passes the wire checks, names the sender the key names, and
carries a newer ``seq`` than the last accepted one. Then the receiving side's seeded fault
model for that directed link decides whether it is lost and how long it is held back (delay).
Everything else is dropped, counted by reason and logged (rate-limited), and never touches the
state the law reads.
"""

from __future__ import annotations

import logging
import math
import threading
import zlib
from collections import defaultdict, deque
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from coordination.faults import FaultSpec, LinkFaultModel
from coordination.mission import GROUND_STATION

from .transport import Transport
from .wire import (PaceMsg, StateMsg, WireError, decode_pace, decode_sensor, decode_state)

log = logging.getLogger("fleetlink.inbox")


def link_rng(seed: int, src: str, dst: str) -> np.random.Generator:
    """The fault stream of one directed link: depends only on the seed and the two names."""
    return np.random.default_rng([seed, zlib.crc32(src.encode()), zlib.crc32(dst.encode())])


@dataclass
class LinkCounters:
    received: int = 0  # samples that reached the receiver on its subscription
    delivered: int = 0  # accepted and handed to the law (after fault injection)
    dropped: int = 0  # lost by the fault model
    rejected: dict = field(default_factory=lambda: defaultdict(int))  # invalid, by reason
    stale: int = 0  # ticks on which the held copy was too old to use

    def as_dict(self) -> dict:
        return {"received": self.received, "delivered": self.delivered, "dropped": self.dropped,
                "rejected": dict(self.rejected), "rejected_total": sum(self.rejected.values()), "stale": self.stale}


class _Channel:
    """One directed link sender -> this receiver."""

    def __init__(self, src: str, dst: str, faults: FaultSpec, seed: int):
        self.src = src
        # no faults declared: skip the model (it would only say "delivered, no delay")
        self.model = LinkFaultModel([src], [dst], faults, link_rng(seed, src, dst)) if faults.any else None
        self.counters = LinkCounters()
        self.last_seq = -1
        self.pending: list = []  # (due mission time, msg)
        self.held = None  # newest delivered message
        self.bucket = math.inf  # messages this sender may still send now (token bucket; full at first)
        self.bucket_t_s = -math.inf


# A sender ticks at the mission rate. Its budget refills at RATE_FACTOR times that rate and holds
# up to RATE_BURST_S mission seconds of it: a sender catching up after a stall (its late ticks
# back to back), or a backlog delivered at once after the receiver's own stall, stays within it
# (a compose run on 2 cores delivered over 50 at once); beyond it a flood is dropped undecoded.
RATE_FACTOR = 4.0
RATE_BURST_S = 2.0
# A message stamped further ahead of the receiver's own clock than this is refused: a forged far-
# future seq or time would otherwise lock the real sender out (old_seq) or look fresh for ever.
AHEAD_S = 1.0


class Inbox:
    """Copies of the neighbours' states (and, for a leader, the pace) for one receiver."""

    def __init__(
        self,
        transport: Transport,
        keys,
        receiver: str,
        neighbours: list[str],
        known_ids: list[str],
        faults: FaultSpec,
        seed: int,
        now_s: Callable[[], float],
        *,
        pace: bool = False,
        local_senders: frozenset = frozenset(),
        from_ground_station: dict | None = None,
        dt_s: float | None = None,
    ):
        """``local_senders``: neighbours hosted by the same process, whose states the host hands
        over with ``deliver`` instead of through a subscription (the same checks and faults
        apply; it spares zenoh a local subscription, whose cost per put grows with their number).
        ``dt_s``: the mission's tick, which every sender's ``seq`` counts; with it, a ``seq``
        ahead of the receiver's own tick is refused and each sender's rate is accounted."""
        self.keys, self.receiver, self.now_s, self.dt_s = keys, receiver, now_s, dt_s
        # What a sender sent in the receiver's last tick or later (its seq) is read by no step,
        # and comes or not before the receiver closes as the scheduler has it: it is neither kept
        # nor counted, so the counters of a lockstep run are the same on any machine.
        self.last_tick: int | None = None  # the receiver's last tick: its ``run`` sets it
        self.rate_burst = RATE_FACTOR * RATE_BURST_S / dt_s if dt_s else math.inf
        self.known = set(known_ids)
        self._lock = threading.Lock()
        self.arrivals: dict[str, int] = defaultdict(int)  # samples that came on each subscribed key (lockstep)
        self.channels = {nb: _Channel(nb, receiver, faults, seed) for nb in neighbours}
        self.pace_channel = _Channel(GROUND_STATION, receiver, faults, seed) if pace else None
        self._log_budget = 20  # log the first few rejections in full, then only count them
        self._local = {nb: self._state_handler(nb) for nb in neighbours if nb in local_senders}
        self._subs = [transport.subscribe(keys.state(nb), self._state_handler(nb)) for nb in neighbours
                      if nb not in self._local]
        # The ground station's proxy of each neighbour, used only while the neighbour's own state
        # is not fresh: a vehicle whose agent is down stays in the sum where it really is.
        self.proxies = {nb: _Channel(f"{nb}@{GROUND_STATION}", receiver, faults, seed) for nb in neighbours}
        self._subs += [transport.subscribe(keys.proxy(nb), self._state_handler(nb, proxy=True)) for nb in neighbours]
        self.proxied_ticks = 0  # ticks on which a proxy stood in for a neighbour
        self.overridden_ticks = 0  # ... stood in over a fresh word of the neighbour's own (disputed)
        if pace:
            self._subs.append(transport.subscribe(keys.pace, self._gs_handler(self.pace_channel, keys.pace, decode_pace)))
        # Further ground-station messages this receiver reads (name -> (key, decoder)): the same
        # checks, seq rule and fault model of the ground station -> receiver link as the pace,
        # so a partition that cuts the pace cuts them too.
        self.gs_channels = {}
        self._gs_keys = {name: key for name, (key, _) in (from_ground_station or {}).items()}
        for name, (key, decode) in (from_ground_station or {}).items():
            self.gs_channels[name] = _Channel(GROUND_STATION, receiver, faults, seed)
            self._subs.append(transport.subscribe(key, self._gs_handler(self.gs_channels[name], key, decode)))

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self._subs = []

    def subscribed_keys(self) -> list[str]:
        """The keys this inbox hears over the link (not those handed over by its host)."""
        keys = [self.keys.state(nb) for nb in self.channels if nb not in self._local]
        keys += [self.keys.proxy(nb) for nb in self.channels]
        if self.pace_channel is not None:
            keys.append(self.keys.pace)
        return keys + [self._gs_keys[name] for name in self.gs_channels]

    def arrived(self, key: str) -> int:
        with self._lock:
            return self.arrivals[key]

    def deliver(self, sender: str, key: str, payload: bytes) -> None:
        """A co-located neighbour's state, handed over by the host (see ``local_senders``)."""
        self._local[sender](key, payload)

    # --- receive side (transport threads) ---------------------------------------------------------

    def _reject(self, ch: _Channel, reason: str, detail: str = "") -> None:
        ch.counters.rejected[reason] += 1
        if self._log_budget > 0:
            self._log_budget -= 1
            log.warning("%s: dropped a message from %s: %s %s", self.receiver, ch.src, reason, detail)

    def _state_handler(self, nb: str, *, proxy: bool = False):
        """Neighbour ``nb``'s state on its own key, or the ground station's proxy of it."""
        return self._handler(self.proxies[nb] if proxy else self.channels[nb],
                             self.keys.proxy(nb) if proxy else self.keys.state(nb), decode_state, sender=nb)

    def _gs_handler(self, ch: _Channel, expected_key: str, decode):
        """One of the ground station's messages (the pace, the safe state, the obstacle estimate)."""
        return self._handler(ch, expected_key, decode)

    def _handler(self, ch: _Channel, expected_key: str, decode, sender: str | None = None):
        """Exact key, decodes, names the sender its key names (states), newer seq: or it is dropped."""

        def handler(key: str, payload: bytes) -> None:
            with self._lock:
                ch.counters.received += 1
                self.arrivals[expected_key] += 1
                if key != expected_key:
                    return self._reject(ch, "wrong_key", key)
                if self.dt_s is not None and not self._within_rate(ch):
                    return self._reject(ch, "rate", f"over {RATE_FACTOR:g}x the tick rate")
                try:
                    msg = decode(payload)
                except WireError as exc:
                    return self._reject(ch, exc.reason, str(exc))
                if sender is not None and msg.id != sender:
                    reason = "not_neighbour" if msg.id in self.known else "unknown_sender"
                    return self._reject(ch, reason, f"id {msg.id!r} on {sender}'s key")
                self._accept(ch, msg)

        return handler

    def from_ground_station(self, name: str, t_s: float):
        """The newest delivered message of one of the ``from_ground_station`` kinds, however old."""
        with self._lock:
            ch = self.gs_channels[name]
            self._release(ch, t_s)
            return ch.held

    def _within_rate(self, ch: _Channel) -> bool:
        now, burst = self.now_s(), self.rate_burst
        if math.isfinite(ch.bucket_t_s) and now > ch.bucket_t_s:
            ch.bucket = ch.bucket + (now - ch.bucket_t_s) * RATE_FACTOR / self.dt_s
        ch.bucket = min(burst, ch.bucket)
        ch.bucket_t_s = now
        if ch.bucket < 1.0:
            return False
        ch.bucket -= 1.0
        return True

    def _accept(self, ch: _Channel, msg) -> None:
        now = self.now_s()
        if msg.t_s > now + AHEAD_S:
            return self._reject(ch, "future", f"t {msg.t_s:.3f} s at {now:.3f} s")
        if self.dt_s is not None and msg.seq * self.dt_s > now + AHEAD_S + self.dt_s:
            return self._reject(ch, "seq_ahead", f"seq {msg.seq} at {now:.3f} s")
        # after the checks: a forged far-ahead seq is still refused and counted, never taken for this
        if self.last_tick is not None and msg.seq >= self.last_tick:
            ch.counters.received -= 1  # sent for no step of this receiver's (``last_tick``)
            return
        if msg.seq <= ch.last_seq:
            return self._reject(ch, "old_seq", f"{msg.seq} <= {ch.last_seq}")
        ch.last_seq = msg.seq
        if ch.model is None:
            ch.pending.append((msg.t_s, msg))
            return
        delivered, delay = ch.model.sample(msg.t_s)
        if not delivered[0]:
            ch.counters.dropped += 1
            return
        ch.pending.append((msg.t_s + float(delay[0]), msg))

    # --- read side (the control loop) -------------------------------------------------------------

    def _release(self, ch: _Channel, t_s: float) -> None:
        if not ch.pending:
            return
        keep = []
        for due, msg in ch.pending:
            if due <= t_s + 1e-9:
                if ch.held is None or msg.seq > ch.held.seq:
                    ch.held = msg
                ch.counters.delivered += 1
            else:
                keep.append((due, msg))
        ch.pending = keep

    def neighbours(self, t_s: float, freshness_s: float) -> dict[str, StateMsg]:
        """The neighbour states fresh at mission time ``t_s`` (older copies leave the sum)."""
        out = {}
        with self._lock:
            for nb, ch in self.channels.items():
                self._release(ch, t_s)
                px = self.proxies[nb]
                self._release(px, t_s)  # nothing to do while no proxy comes (a healthy fleet)
                if px.held is not None and px.held.overrides and t_s - px.held.t_s <= freshness_s:
                    out[nb] = px.held  # its agent is disputed: the ground station's word stands
                    self.overridden_ticks += 1
                    continue
                if ch.held is not None and t_s - ch.held.t_s <= freshness_s:
                    out[nb] = ch.held
                    continue
                ch.counters.stale += 1
                if px.held is not None and t_s - px.held.t_s <= freshness_s:
                    out[nb] = px.held
                    self.proxied_ticks += 1
        return out

    def latest(self, t_s: float) -> dict[str, StateMsg]:
        """Newest held copy of every neighbour, however old (for rejoining)."""
        with self._lock:
            for ch in self.channels.values():
                self._release(ch, t_s)
            return {nb: ch.held for nb, ch in self.channels.items() if ch.held is not None}

    def pace(self, t_s: float) -> PaceMsg | None:
        if self.pace_channel is None:
            return None
        with self._lock:
            self._release(self.pace_channel, t_s)
            return self.pace_channel.held

    def counters(self) -> dict[str, dict]:
        with self._lock:
            out = {f"{nb}->{self.receiver}": ch.counters.as_dict() for nb, ch in self.channels.items()}
            out.update({f"{px.src}->{self.receiver}": px.counters.as_dict() for px in self.proxies.values()
                        if px.counters.received})
            if self.pace_channel is not None:
                out[f"{GROUND_STATION}->{self.receiver}"] = self.pace_channel.counters.as_dict()
            for name, ch in self.gs_channels.items():
                out[f"{GROUND_STATION}:{name}->{self.receiver}"] = ch.counters.as_dict()
            return out


class LatestValue:
    """The newest valid message on one exact key (epoch, obstacle sensor).

    ``get(until_s)`` is the newest stamped no later than ``until_s``: in lockstep a fast sender's
    next message may already be here when the receiver steps (seen: the obstacle's report for
    tick k+1 read at tick k in one run of two, 1.2e-5 s of gamma apart), and the receiver must
    step on the one it is owed."""

    KEEP = 8  # messages kept for ``until_s``: a sender is at most one tick ahead in lockstep

    def __init__(self, transport: Transport, key: str, decode, name: str):
        self.key, self.decode, self.name = key, decode, name
        self._lock = threading.Lock()
        self._recent: deque = deque(maxlen=self.KEEP)  # newest last
        self.rejected: dict = defaultdict(int)
        self.received = 0
        self._sub = transport.subscribe(key, self._on)

    def arrived(self, key: str | None = None) -> int:
        with self._lock:
            return self.received

    def _on(self, key: str, payload: bytes) -> None:
        with self._lock:
            self.received += 1
            if key != self.key:
                self.rejected["wrong_key"] += 1
                return
            try:
                msg = self.decode(payload)
            except WireError as exc:
                self.rejected[exc.reason] += 1
                return
            if self._recent and msg.seq <= self._recent[-1].seq:
                self.rejected["old_seq"] += 1
                return
            self._recent.append(msg)

    def get(self, until_s: float | None = None):
        with self._lock:
            for msg in reversed(self._recent):
                if until_s is None or msg.t_s <= until_s + 1e-9:
                    return msg
            return None

    def close(self) -> None:
        self._sub.undeclare()


__all__ = ["Inbox", "LatestValue", "GROUND_STATION", "link_rng", "decode_sensor"]
