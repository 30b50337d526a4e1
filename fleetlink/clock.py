"""Clocks across machines (docs/network.md, time): each process's own clock, clock faults
injected through it, and the estimate of its offset to the ground station's clock by an
NTP-like exchange over the link.

The time scale is UTC as the host's system clock keeps it (Unix seconds, so leap seconds are
smeared or stepped by NTP, not counted), read through ``CLOCK_MONOTONIC``. A process maps the
monotonic clock to UTC once, when it starts, so its clock never steps during a mission even if
NTP steps the system clock. The ground station's clock is the mission's reference. It announces
the epoch (mission time 0) on its clock. Every other process estimates ``offset = ground
station clock - own clock`` and reads mission time as ``(own clock + offset - epoch) * speedup``.

The exchange is NTP's (RFC 5905, on-wire): the client stamps ``t1`` on sending, the ground
station ``t2`` on receipt and ``t3`` on replying, the client ``t4`` on receipt:

    offset = ((t2 - t1) + (t3 - t4)) / 2        delay = (t4 - t1) - (t3 - t2)

and the true offset lies within ``delay / 2`` of that estimate whatever the asymmetry of the
path. Of the last samples it keeps the one with the least delay, NTP's clock filter, and
carries it on to now by the drift: the robust (Theil-Sen) slope of the least delayed sample of
each 4 s over the last two minutes. The
uncertainty is half the best round trip plus the drift since that sample, at no less than a
quartz clock's.
"""

from __future__ import annotations

import logging
import math
import re
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .wire import (ClockReplyMsg, ClockRequestMsg, WireError, decode_clock_reply, decode_clock_request,
                   encode_clock_reply, encode_clock_request)


class ClockError(ValueError):
    """A clock fault that cannot be parsed, or an offset that cannot be estimated."""


def utc_clock(monotonic: Callable[[], float] = time.monotonic,
              wall: Callable[[], float] = time.time) -> Callable[[], float]:
    """This host's UTC (Unix seconds) through the monotonic clock, mapped once now."""
    base = wall() - monotonic()
    return lambda: monotonic() + base


@dataclass(frozen=True)
class ClockFault:
    """A process's clock off by ``offset_s`` and running fast by ``drift_ppm`` (parts per million)."""

    target: str
    offset_s: float = 0.0
    drift_ppm: float = 0.0

    _SPEC = re.compile(r"^clock:([^+\-@\s]+)((?:[+-]\d+(?:\.\d*)?(?:e-?\d+)?(?:s|ms))?)((?:@[+-]?\d+(?:\.\d*)?ppm)?)$")

    @classmethod
    def parse(cls, spec: str) -> "ClockFault":
        """``clock:ID+0.5s``, ``clock:ID-300ms``, ``clock:ID@200ppm`` or both, ``clock:ID+0.5s@-50ppm``."""
        m = cls._SPEC.match(spec.strip())
        if not m or not (m.group(2) or m.group(3)):
            raise ClockError(f"{spec!r}: expected clock:ID+OFFSET(s|ms), clock:ID@DRIFTppm or both, "
                             "e.g. clock:robot1+0.5s or clock:robot2@200ppm")
        offset = 0.0
        if m.group(2):
            value = m.group(2)
            offset = float(value[:-2]) / 1e3 if value.endswith("ms") else float(value[:-1])
        drift = float(m.group(3)[1:-3]) if m.group(3) else 0.0
        if abs(offset) > 3600 or abs(drift) > 1e5:
            raise ClockError(f"{spec!r}: an offset within an hour and a drift within 100000 ppm")
        return cls(m.group(1), offset, drift)

    def spec(self) -> str:
        out = f"clock:{self.target}"
        if self.offset_s:
            out += f"{self.offset_s:+g}s"
        if self.drift_ppm:
            out += f"@{self.drift_ppm:g}ppm"
        return out

    def apply(self, clock: Callable[[], float]) -> "FaultyClock":
        return FaultyClock(clock, self)


class FaultyClock:
    """``clock`` as a fault makes it read: off by the fault's offset, and running at ``1 + drift``
    from the moment it is made. Callable like the clock it wraps."""

    def __init__(self, clock: Callable[[], float], fault: ClockFault):
        self.base, self.fault = clock, fault
        self._t0 = clock()
        self._rate = fault.drift_ppm * 1e-6

    def deviation_s(self, t_base: float | None = None) -> float:
        """How far this clock reads from the one it wraps, now (or at ``t_base`` on that clock)."""
        t = self.base() if t_base is None else t_base
        return self.fault.offset_s + self._rate * (t - self._t0)

    def true_offset_s(self) -> float:
        """The offset a perfect estimate would find to a reference that reads like the wrapped
        clock (the ground station on the same host): minus the deviation."""
        return -self.deviation_s()

    def __call__(self) -> float:
        t = self.base()
        return t + self.deviation_s(t)


@dataclass(frozen=True)
class ClockSample:
    t1: float  # client sends (client clock)
    t2: float  # server receives (server clock)
    t3: float  # server replies (server clock)
    t4: float  # client receives (client clock)

    @property
    def offset_s(self) -> float:
        return 0.5 * ((self.t2 - self.t1) + (self.t3 - self.t4))

    @property
    def delay_s(self) -> float:
        return max(0.0, (self.t4 - self.t1) - (self.t3 - self.t2))


# The filter keeps this many samples; the drift it assumes at the least is this (a quartz clock
# is within tens of ppm; a measured drift above it is used instead).
WINDOW = 16
DRIFT_FLOOR = 50e-6
# The drift is fitted on the least delayed sample of each DRIFT_BUCKET_S of the own clock, over
# the last DRIFT_BUCKETS of them (about two minutes): NTP's minimum filter on a long baseline. On
# the window alone (8 s) a loaded host's asymmetry of a millisecond read -379 ppm for -200.
DRIFT_BUCKET_S = 4.0
DRIFT_BUCKETS = 32


@dataclass
class OffsetEstimate:
    """The filtered offset to the reference clock, from the samples of the exchange (pure)."""

    samples: list = field(default_factory=list)
    accepted: int = 0
    rejected: int = 0
    fit: tuple | None = None  # (best offset, its t4, its delay, drift), updated by add
    minima: list = field(default_factory=list)  # [(bucket, its least delayed sample)] for the drift

    def add(self, sample: ClockSample) -> bool:
        """A sample; an impossible one (negative round trip, non-finite) is counted and dropped."""
        values = (sample.t1, sample.t2, sample.t3, sample.t4)
        if not all(math.isfinite(v) for v in values) or sample.t4 < sample.t1 or sample.t3 < sample.t2:
            self.rejected += 1
            return False
        self.samples.append(sample)
        del self.samples[:-WINDOW]
        self.accepted += 1
        bucket = math.floor(sample.t4 / DRIFT_BUCKET_S)
        if self.minima and self.minima[-1][0] == bucket:
            if sample.delay_s < self.minima[-1][1].delay_s:
                self.minima[-1] = (bucket, sample)
        else:
            self.minima.append((bucket, sample))
            del self.minima[:-DRIFT_BUCKETS]
        best = min(self.samples, key=lambda x: x.delay_s)
        # one immutable tuple, replaced whole: readers on other threads need no lock, and a read
        # on every tick (or every message) costs two multiplications, not a fit
        self.fit = (best.offset_s, best.t4, best.delay_s, self._drift())
        return True

    @property
    def ready(self) -> bool:
        return self.fit is not None

    def drift(self) -> float:
        return self.fit[3] if self.fit is not None else 0.0

    def _drift(self) -> float:
        """The offset's rate of change (s/s), or 0 with fewer than three samples: the median of
        the pairwise slopes (Theil-Sen) of the buckets' least delayed samples, or, before there
        are four buckets, of the least delayed half of the window. A sample's offset
        is off by up to half its round trip's asymmetry, so on a loaded host the slow samples
        carry the error: a least-squares slope over all of them read +118 ppm for a clock
        running 200 ppm slow, with every offset still within 5 ms."""
        if len(self.samples) < 3:
            return 0.0
        if len(self.minima) >= 4:  # 12 s of baseline or more: the buckets' minima
            use = [x for _, x in self.minima]
        else:
            cut = sorted(x.delay_s for x in self.samples)[max(2, (len(self.samples) - 1) // 2)]
            use = [x for x in self.samples if x.delay_s <= cut]
        t = np.array([x.t4 for x in use])
        y = np.array([x.offset_s for x in use])
        i, j = np.triu_indices(t.size, 1)
        dt = t[j] - t[i]
        ok = dt > 0
        return float(np.median((y[j] - y[i])[ok] / dt[ok])) if ok.any() else 0.0

    def offset_s(self, now: float | None = None) -> float:
        """The offset at ``now`` (client clock): the best sample carried on by the measured drift."""
        offset, t4, _, drift = self.fit
        if now is None or len(self.samples) < 3:
            return offset
        return offset + drift * (now - t4)

    def uncertainty_s(self, now: float) -> float:
        """How far the true offset can be from ``offset_s(now)``: half the best round trip,
        and the drift since it was taken at the larger of the measured drift and DRIFT_FLOOR."""
        fit = self.fit
        if fit is None:
            return math.inf
        _, t4, delay, drift = fit
        return 0.5 * delay + max(abs(drift), DRIFT_FLOOR) * max(0.0, now - t4)


# --- the exchange over the link --------------------------------------------------------------

log = logging.getLogger("pacekeeper.clock")

SYNC_PERIOD_S = 0.5  # real seconds between requests once synchronised
SYNC_FIRST_PERIOD_S = 0.02  # ... and while the first samples come in
SYNC_FIRST_SAMPLES = 4
SYNC_TIMEOUT_S = 60.0  # no reply for this long at start (real seconds): the agent does not start


class ClockServer:
    """The ground station's side: answers every request on its reference clock at once."""

    def __init__(self, transport, keys, clock: Callable[[], float]):
        self.transport, self.keys, self.clock = transport, keys, clock
        self.served: dict[str, int] = {}
        self.rejected = 0
        self._sub = transport.subscribe(keys.clock_request_all, self._on_request)

    def _on_request(self, key: str, payload: bytes) -> None:
        t2 = self.clock()
        try:
            req = decode_clock_request(payload)
        except WireError:
            self.rejected += 1
            return
        vid = key.rsplit("/", 1)[-1]
        self.served[vid] = self.served.get(vid, 0) + 1
        reply = ClockReplyMsg(req.seq, req.t1, t2, self.clock())
        self.transport.publish(self.keys.clock_reply(vid), encode_clock_reply(reply))

    def close(self) -> None:
        self._sub.undeclare()


class ClockSync:
    """A process's side: requests on a thread of its own, every reply stamped on receipt, the
    filtered offset (``OffsetEstimate``) read by the mission clock."""

    def __init__(self, transport, keys, name: str, clock: Callable[[], float], *,
                 period_s: float = SYNC_PERIOD_S, sleep: Callable[[float], None] = time.sleep):
        self.transport, self.keys, self.name, self.clock = transport, keys, name, clock
        self.period_s = period_s
        self.estimate = OffsetEstimate()
        self.sent = 0
        self.unanswered = 0
        self._pending: dict[int, float] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._sleep = sleep
        self._sub = transport.subscribe(keys.clock_reply(name), self._on_reply)
        self._thread = threading.Thread(target=self._loop, name=f"clock-sync-{name}", daemon=True)
        self._thread.start()

    def _request(self) -> None:
        with self._lock:
            self.sent += 1
            seq = self.sent
            t1 = self.clock()
            self._pending[seq] = t1
            for old in [s for s in self._pending if s < seq - 2 * WINDOW]:
                del self._pending[old]
                self.unanswered += 1
        self.transport.publish(self.keys.clock_request(self.name), encode_clock_request(ClockRequestMsg(seq, t1)))

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                self._request()
            except Exception as exc:  # a transport closing under us at the end of the mission
                log.debug("clock request failed: %s", exc)
            self._stop.wait(SYNC_FIRST_PERIOD_S if self.estimate.accepted < SYNC_FIRST_SAMPLES else self.period_s)

    def _on_reply(self, key: str, payload: bytes) -> None:
        t4 = self.clock()
        try:
            rep = decode_clock_reply(payload)
        except WireError:
            with self._lock:
                self.estimate.rejected += 1
            return
        with self._lock:
            t1 = self._pending.pop(rep.seq, None)
            if t1 is None or t1 != rep.t1:  # not ours, a replay, or one we gave up on
                self.estimate.rejected += 1
                return
            self.estimate.add(ClockSample(t1, rep.t2, rep.t3, t4))

    def wait_ready(self, timeout_s: float = SYNC_TIMEOUT_S, *, while_waiting: Callable[[], None] | None = None) -> None:
        """Block until the first samples are in; ``ClockError`` naming the ground station if not."""
        deadline = time.monotonic() + timeout_s
        while True:
            with self._lock:
                n = self.estimate.accepted
            if n >= SYNC_FIRST_SAMPLES:
                return
            if time.monotonic() > deadline:
                raise ClockError(
                    f"{self.name}: cannot estimate the offset to the ground station's clock: {n} replies to "
                    f"{self.sent} requests in {timeout_s:g} s (is the ground station up and reachable?); "
                    "not starting on a clock nobody has checked")
            if while_waiting is not None:
                while_waiting()
            self._sleep(0.05)

    def offset_s(self) -> float:
        """Read by the mission clock on every tick and every received message: lock-free."""
        e = self.estimate
        return e.offset_s(self.clock()) if e.ready else 0.0

    def uncertainty_s(self) -> float:
        return self.estimate.uncertainty_s(self.clock())

    def report(self) -> dict:
        with self._lock:
            now = self.clock()
            e = self.estimate
            return {"offset_s": e.offset_s(now) if e.ready else None, "uncertainty_s": e.uncertainty_s(now),
                    "drift_ppm": e.drift() * 1e6, "samples": e.accepted, "rejected": e.rejected,
                    "requests": self.sent, "unanswered": self.unanswered}

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._sub.undeclare()
