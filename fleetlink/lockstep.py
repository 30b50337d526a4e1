"""Lockstep mission time: tick ``k`` starts only when every live participant has done tick ``k-1``.

A simulated fleet on a busy host must not fly a different mission because a process was slow
(docs/network.md, time). As in SITL with an external physics engine, mission time then moves
only when every participant has done its step: the clock authority grants tick ``k`` over
Zenoh (``clock/grant``), each participant runs exactly its tick ``k`` and reports it done
(``clock/done/<name>``), and tick ``k+1`` is granted when every live participant is done.

- **Membership** comes from liveliness (``clock/member/<name>``) and from what each member did:
  at tick ``k`` the authority waits for the live members that did tick ``k-1``. A killed one
  leaves at once; one that does not report within ``step_timeout_s`` of real time misses the
  tick, as a frozen process would, and is waited for again once it reports a later tick.
- **MAVLink stays real** (UDP sockets, signed), and is made deterministic by counting: every
  participant reports how many messages it sent on each channel during its tick, the grant of
  the next tick carries those counts, and each receiver takes exactly that many before its
  step, so what a vehicle applies at tick ``k`` is what was sent at tick ``k-1``, whatever the
  scheduler did.
- Message delay, jitter, loss and partitions stay in mission time (the inbox).
- **Start-up** has two ticks of its own once every member is ready (``READY``): in ``DRAIN``
  every receiver empties its links of what came before the mission, and nobody sends; in
  ``PRIME`` the simulated vehicles (frozen since the epoch) send where they are, counted; tick
  0 then starts from the same state on every run.

``LockstepClock`` has ``MissionClock``'s interface, so the processes' tick loops are unchanged:
``sleep_until(k dt)`` reports tick ``k-1`` done and waits for the grant of tick ``k``.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from .runtime import RuntimeFault
from .wire import DoneMsg, GrantMsg, WireError, decode_done, decode_grant, encode_done, encode_grant

log = logging.getLogger("pacekeeper.lockstep")

STEP_TIMEOUT_S = 10.0  # real seconds a participant may take for one tick before it misses it
READY, DRAIN, PRIME = -3, -2, -1  # the start-up ticks: reported ready; links drained; vehicles primed
AUTHORITY_LOST_S = 60.0  # real seconds without a grant: the clock authority is gone
IDLE_EVERY_S = 0.05
HISTORY_TICKS = 4096  # grants' counts a participant keeps: what it is owed after a stop


class LockstepError(RuntimeFault):
    """The lockstep clock cannot go on (its authority is gone, or a participant never joined)."""


# --- MAVLink channels: who sent how many messages to whom ------------------------------------------


def to_vehicle(sysid, port: str, source_port: int | None = None) -> str:
    """Messages into vehicle ``sysid``'s ``port`` (``companion`` or ``gcs``) from a sender's UDP
    port: the vehicle counts each sender's own, and answers one it is not owed anything by (an
    agent restarting) as it comes."""
    return f"mav>{sysid}:{port}" + ("" if source_port is None else f":{int(source_port)}")


def to_port(sender: str, port: int) -> str:
    """Messages from ``sender`` (``mav<sysid>``, ``adsb``) to a UDP port on this host (a vehicle's
    telemetry to its agent or to the ground station, the obstacle's ADS-B): keyed by the
    receiver's port, so a restarted receiver is not owed what was sent to the one it replaced."""
    return f"{sender}>{int(port)}"


FLUSH_S = 0.02  # real seconds a receiver drains what is left from before the mission (nobody sends then)


class Owed:
    """What one receiving link is owed by the grants, read before each step (lockstep).

    ``read(n)`` reads at most ``n`` valid messages (``None``: all there are), without blocking,
    and returns how many. ``drain`` (the ``DRAIN`` tick) empties the link of what came before
    the mission, when nobody sends."""

    def __init__(self, channel: str, read: Callable[[int | None], int], monotonic: Callable[[], float] = time.monotonic):
        self.channel, self.read, self.monotonic = channel, read, monotonic
        self.owed = 0
        self.short = 0  # messages still owed at a deadline: lost, or a sender that went away

    def drain(self) -> int:
        got, until = 0, self.monotonic() + FLUSH_S
        while self.monotonic() < until:
            got += self.read(None)
            time.sleep(0.001)
        self.owed = 0
        return got

    def catch_up(self) -> None:
        """Read the whole backlog at once; what it holds beyond what is owed is credited."""
        got = self.read(None)
        self.owed -= got

    def settle(self, counts: dict, deadline_s: float, k: int | None = None) -> None:
        self.owed += int(counts.get(self.channel, 0))
        while self.owed > 0:
            self.owed -= self.read(self.owed)
            if self.owed <= 0:
                break
            if self.monotonic() > deadline_s:
                self.short += self.owed
                log.warning("lockstep: tick %s: %s: %d messages never came", k, self.channel, self.owed)
                self.owed = 0
                break
            time.sleep(0.0002)


def on_key(key: str) -> str:
    """Messages published on a Zenoh key: the link keeps their order to each receiver, but a
    receiver's callbacks need not run before the next grant's, so it waits for them by count."""
    return f"z:{key}"


class CountedTransport:
    """A transport whose every publish is counted by key (lockstep), the rest passed through."""

    def __init__(self, inner, sent: "SentCounts"):
        self.inner, self.sent = inner, sent

    def publish(self, key: str, payload: bytes) -> None:
        self.inner.publish(key, payload)
        self.sent.add(on_key(key))

    def __getattr__(self, name):
        return getattr(self.inner, name)


def arrivals(channel: str, arrived: Callable[[], int], monotonic: Callable[[], float] = time.monotonic) -> "Owed":
    """An ``Owed`` link over a running count of arrivals (a Zenoh subscription's samples): the
    messages are taken in by the subscription itself, this only waits until they are there."""
    taken = [arrived()]

    def read(n):
        have = arrived() - taken[0]
        got = have if n is None else min(n, have)
        taken[0] += got
        return got

    return Owed(channel, read, monotonic)


@dataclass
class SentCounts:
    """Messages a process sent on each channel since it last reported (thread-safe)."""

    _counts: dict = field(default_factory=lambda: defaultdict(int))
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def add(self, channel: str, n: int = 1) -> None:
        with self._lock:
            self._counts[channel] += n

    def take(self) -> dict:
        with self._lock:
            out, self._counts = dict(self._counts), defaultdict(int)
            return out


# --- a participant --------------------------------------------------------------------------------


class LockstepClock:
    """A participant's mission clock on granted ticks (``MissionClock``'s interface).

    ``now_s`` is the granted tick's time (``-dt`` before tick 0, so start-up loops that wait for
    mission time 0 fall through to ``sleep_until(0)``, which goes through the start-up ticks).
    ``idle`` is called about every 50 ms while waiting (the ground station announces the epoch
    with it, for a process that starts or restarts); ``on_drain`` in the ``DRAIN`` tick (empty the links),
    ``on_prime`` in ``PRIME``. ``sent`` holds the MAVLink messages this process sent; each
    report hands them to the authority."""

    def __init__(self, transport, keys, name: str, dt_s: float, *, monotonic: Callable[[], float] = time.monotonic,
                 lost_s: float = AUTHORITY_LOST_S, step_timeout_s: float = STEP_TIMEOUT_S):
        self.transport, self.keys, self.name, self.dt_s = transport, keys, name, dt_s
        self.monotonic, self.lost_s = monotonic, lost_s
        # how long a receiver waits for the MAVLink messages a tick is owed: within the step's budget
        self.step_timeout_s = 0.5 * step_timeout_s
        self.speedup = 1.0  # for code that converts mission to real time: in lockstep there is none
        self.epoch_s = 0.0
        self.sent = SentCounts()
        self.idle: Callable[[], None] | None = None
        self.on_drain: Callable[[], None] | None = None
        self.on_prime: Callable[[], None] | None = None
        self.before_report: Callable[[], None] | None = None  # adds what was sent to ``sent``
        self.grant: GrantMsg | None = None
        self.rejected = 0
        # False for a member that joined a mission under way (a restart): it takes what has come
        # before each step instead of what the grants say it is owed, and what it sends over
        # MAVLink is not counted, as in realtime. Its joining time is the host's anyway, and the
        # counts of a link it set up during the mission left it waiting out its step budget for
        # messages it had read before it counted them (5 s a tick, measured)
        self.counted = True
        self._reported = READY - 1  # the last tick reported done
        self._settled = PRIME  # the last tick whose links were settled
        self._history: dict[int, dict] = {}  # each grant's counts, by tick (what each tick is owed)
        self._cond = threading.Condition()
        transport.lossless()  # every message counted must come: none dropped by a full queue
        self._sub = transport.subscribe(keys.clock_grant, self._on_grant)
        self._token = transport.declare_token(keys.clock_member(name))

    def _on_grant(self, key: str, payload: bytes) -> None:
        try:
            msg = decode_grant(payload)
        except WireError:
            self.rejected += 1
            return
        with self._cond:
            if msg.seq not in self._history and not msg.end:
                self._history[msg.seq] = msg.counts
                while len(self._history) > HISTORY_TICKS:
                    self._history.pop(next(iter(self._history)))
            if self.grant is None or msg.seq > self.grant.seq or (msg.end and not self.grant.end):
                self.grant = msg
                self._cond.notify_all()

    @property
    def granted_k(self) -> int | None:
        with self._cond:
            return None if self.grant is None else self.grant.seq

    @property
    def ended(self) -> bool:
        with self._cond:
            return self.grant is not None and self.grant.end

    def now_s(self) -> float:
        k = self.granted_k
        return -self.dt_s if k is None or k < 0 else k * self.dt_s

    def counts(self) -> dict:
        """The MAVLink messages sent during the tick before the granted one, by channel."""
        with self._cond:
            return {} if self.grant is None else dict(self.grant.counts)

    def report(self, k: int) -> None:
        """Tick ``k`` done (``READY``, ``DRAIN``, ``PRIME``: the start-up), with what was sent meanwhile."""
        if k <= self._reported:
            return
        self._reported = k
        if self.before_report is not None:
            self.before_report()
        self.transport.publish(self.keys.clock_done(self.name), encode_done(DoneMsg(k, self.name, self.sent.take())))

    def sleep_until(self, t_s: float) -> float:
        """Report the tick before ``t_s`` done and wait for the grant of ``t_s``'s tick; returns 0
        (a lockstep tick is never late; a participant that missed ticks sees ``now_s`` ahead)."""
        k = round(t_s / self.dt_s)
        if k >= 0 and self._reported < PRIME:
            self.start_up()
        self.report(k - 1)
        self._wait(k)
        return 0.0

    def start_up(self) -> None:
        """Ready, then the ``DRAIN`` and ``PRIME`` ticks (the authority grants them once every
        member is ready)."""
        self.report(READY)
        self._wait(DRAIN)
        if self.on_drain is not None:
            self.on_drain()
        self.report(DRAIN)
        self._wait(PRIME)
        # read before reporting PRIME: once every member has, tick 0 may be granted at once, and a
        # fresh member that read the grant after its report took itself for a restart (the
        # ground station skipped tick 0, recorded nothing for it, and read its links uncounted:
        # a run under heavy load differed from the idle one from the first row)
        joined = self.granted_k
        if self.on_prime is not None:
            self.on_prime()
        self.report(PRIME)
        if joined is not None and joined >= 0:
            # joined a mission under way (a restart): the tick it found counts as done, and its
            # first is the next one, which the authority grants once it has said so
            self.report(joined)
            self.counted = False
            self._settled = joined + 1
            self._wait(joined + 1)

    def _wait(self, k: int) -> None:
        start = self.monotonic()
        last_grant_at = start
        with self._cond:
            while self.grant is None or (self.grant.seq < k and not self.grant.end):
                seen = None if self.grant is None else self.grant.seq
                first = self.grant is None or self.grant.seq < 0
                if self.idle is not None:  # waiting, at the start or while the clock is held
                    self._cond.release()
                    try:
                        self.idle()
                    finally:
                        self._cond.acquire()
                self._cond.wait(IDLE_EVERY_S)
                now = self.monotonic()
                if self.grant is not None and self.grant.seq != seen:
                    last_grant_at = now
                elif not first and now - last_grant_at > self.lost_s:
                    raise LockstepError(f"{self.name}: no tick granted for {self.lost_s:g} s: the clock authority is gone")

    def wait_beyond(self, k: int, timeout_s: float) -> int | None:
        """Wait up to ``timeout_s`` for a grant after tick ``k`` (or the end); the granted tick."""
        with self._cond:
            if self.grant is None or (self.grant.seq <= k and not self.grant.end):
                self._cond.wait(timeout_s)
            return None if self.grant is None else self.grant.seq

    def settle(self, links: list, k: int) -> None:
        """Before stepping tick ``k``: read what each ``Owed`` link is owed by the grants. After
        ticks this participant missed (it was stopped), its links are first emptied of the
        backlog, which is all older than what the tick is owed."""
        if not self.counted:  # joined under way: what has come, as in realtime
            self._settled = k
            for link in links:
                link.catch_up()
                link.owed = 0
            return
        with self._cond:
            ticks = range(self._settled + 1, k + 1)
            known = all(j in self._history for j in ticks)
            counts: dict[str, int] = defaultdict(int)
            for j in ticks if known else (k,):
                for ch, n in self._history.get(j, {}).items():
                    counts[ch] += n
        deadline = self.monotonic() + self.step_timeout_s
        self._settled = k
        for link in links:
            if not known:  # grants it never saw (a long stop): the backlog is all older than this tick
                link.catch_up()
            link.settle(counts, deadline, k)

    def finish(self, k_end: int) -> None:
        """The last tick done."""
        self.report(k_end)

    def close(self) -> None:
        self._sub.undeclare()
        self._token.undeclare()


# --- the authority --------------------------------------------------------------------------------


@dataclass
class RoundStats:
    """Where a tick's round goes (real seconds), for bench/lockstep.py: from the grant to the
    first report (the barrier's latency plus the quickest step), to the last (the slowest
    participant's step), and who was last how often."""

    rounds: int = 0
    total_s: float = 0.0
    worst_s: float = 0.0
    first_total_s: float = 0.0
    last_total_s: float = 0.0
    last_by: dict = field(default_factory=lambda: defaultdict(int))

    def add(self, s: float, first_s: float | None = None, last_s: float | None = None, last: str | None = None) -> None:
        self.rounds += 1
        self.total_s += s
        self.worst_s = max(self.worst_s, s)
        self.first_total_s += first_s if first_s is not None else s
        self.last_total_s += last_s if last_s is not None else s
        if last is not None:
            self.last_by[last] += 1


def release_waits(text: str | None) -> list[tuple[str, str]]:
    """What the launcher's release of a held tick asks the authority to wait for first, as
    ``[(kind, member)]``: comma-separated ``back:NAME`` (or a bare ``NAME``) and ``gone:NAME``."""
    out = []
    for item in (text or "").split(","):
        kind, _, name = item.strip().rpartition(":")
        if name:
            out.append(("gone" if kind == "gone" else "back", name))
    return out


def release_held_tick(note_dir: Path, k: int, waits: list[tuple[str, str]]) -> None:
    """The launcher's side of a held tick: the fault is applied, the authority may grant ``k``
    once what ``waits`` names is so (``lockstep-go-<k>`` in the clock's note directory)."""
    go = Path(note_dir) / f"lockstep-go-{k}"
    tmp = go.with_suffix(".tmp")
    tmp.write_text(",".join(f"{kind}:{name}" for kind, name in waits))
    tmp.replace(go)  # the authority never reads half a release


class TickAuthority:
    """Grants ticks 0..``k_end`` to ``members`` over ``transport`` (docs/network.md, time).

    ``hold_at``: ticks before whose grant it stops and waits for the launcher (a process fault
    applied at an exact tick): it writes ``lockstep.json`` with ``held_at`` and goes on when
    ``release(k, waits)`` is called (or the file ``lockstep-go-<k>`` appears in ``note_dir``,
    holding ``waits``), first waiting for what ``waits`` names (``release_waits``): a resumed
    member to have done tick ``k-1``, a killed one to have left."""

    def __init__(self, transport, keys, dt_s: float, k_end: int, members: list[str], *,
                 step_timeout_s: float = STEP_TIMEOUT_S, start_timeout_s: float = 300.0,
                 note_dir: Path | None = None, hold_at: tuple[int, ...] = (),
                 monotonic: Callable[[], float] = time.monotonic):
        self.transport, self.keys, self.dt_s, self.k_end = transport, keys, dt_s, k_end
        self.expected = list(members)
        self.step_timeout_s, self.start_timeout_s = step_timeout_s, start_timeout_s
        self.note_dir = Path(note_dir) if note_dir is not None else None
        self.hold_at = set(hold_at)
        self.monotonic = monotonic
        self._cond = threading.Condition()
        self.last_done: dict[str, int] = {}
        self.live: set[str] = set()
        self.pending_counts: dict[str, int] = defaultdict(int)
        self.misses: dict[str, int] = defaultdict(int)
        self.joins: dict[str, int] = defaultdict(int)
        self.rejected = 0
        self.rounds = RoundStats()
        self._round = None  # [granted at, first report after, last report after, last reporter]
        self.k = READY
        self.started_real_s: float | None = None
        self.wall_s: float | None = None
        self._released: dict[int, str | None] = {}
        self._last_grant: bytes | None = None
        self._republished_at = -math.inf
        transport.lossless()  # a grant is never dropped for a participant busy for a moment
        self._subs = [transport.subscribe(keys.clock_done(m), self._on_done(m)) for m in self.expected]
        self._alive = transport.watch_alive(keys.clock_member_all, self._on_alive)

    def _on_alive(self, key: str, alive: bool) -> None:
        name = key.rsplit("/", 1)[-1]
        if name not in self.expected:
            return  # the router's ACL lets only fleet processes declare; unknown names are ignored
        with self._cond:
            if alive:
                self.live.add(name)
                self.joins[name] += 1
            else:
                self.live.discard(name)
            self._cond.notify_all()

    def _on_done(self, name: str):
        expected_key = self.keys.clock_done(name)

        def handler(key: str, payload: bytes) -> None:
            try:
                if key != expected_key:
                    raise WireError("wrong_key")
                msg = decode_done(payload)
                if msg.name != name:
                    raise WireError("unknown_sender")
            except WireError:
                with self._cond:
                    self.rejected += 1
                return
            with self._cond:
                if msg.seq > self.k + 1:
                    self.rejected += 1  # a tick not granted yet: nobody can have done it
                    return
                for ch, n in msg.sent.items():
                    self.pending_counts[ch] += n
                self.last_done[name] = max(self.last_done.get(name, -9), msg.seq)
                if msg.seq == self.k and self._round is not None:
                    after = self.monotonic() - self._round[0]
                    if self._round[1] is None:
                        self._round[1] = after
                    self._round[2:] = [after, name]
                self._cond.notify_all()

        return handler

    def _waited(self, k: int) -> list[str]:
        """Who tick ``k`` waits for: the live members that did tick ``k-1``, and have not done ``k``."""
        return [m for m in self.expected if m in self.live and self.last_done.get(m, -9) >= k - 1
                and self.last_done.get(m, -9) < k]

    def release(self, k: int, wait_for: str | None = None) -> None:
        with self._cond:
            self._released[k] = wait_for
            self._cond.notify_all()

    def _note(self, data: dict) -> None:
        if self.note_dir is None:
            return
        path = self.note_dir / "lockstep.json"
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(data))
        tmp.replace(path)

    def _republish(self) -> None:
        """The last grant again, for a participant that joined after it (a restarted process)."""
        if self._last_grant is not None and self.monotonic() - self._republished_at > 0.2:
            self._republished_at = self.monotonic()
            self.transport.publish(self.keys.clock_grant, self._last_grant)

    def _settled(self, kind: str, who: str, k: int) -> bool:
        """back: a resumed (or reconnected) member has done tick ``k-1``; gone: a killed one has
        left (its liveliness, which the router sees go with its socket)."""
        if kind == "gone":
            return who not in self.live
        return who in self.live and self.last_done.get(who, -9) >= k - 1

    def _hold(self, k: int) -> None:
        """Wait for the launcher before granting ``k``."""
        self._note({"k": k - 1, "held_at": k})
        go = self.note_dir / f"lockstep-go-{k}" if self.note_dir is not None else None
        with self._cond:
            while k not in self._released:
                if go is not None and go.exists():
                    self._released[k] = go.read_text().strip() or None
                    break
                self._cond.wait(0.01)
            waits = release_waits(self._released[k])
            deadline = self.monotonic() + self.start_timeout_s
            for kind, who in waits:
                while not self._settled(kind, who, k):
                    if self.monotonic() > deadline:
                        log.warning("lockstep: %s did not %s for tick %d: going on", who,
                                    "leave" if kind == "gone" else "come back", k)
                        break
                    self._republish()
                    self._cond.wait(0.01)

    def start(self) -> None:
        """Wait until every expected member is live and ready, then the start-up ticks."""
        deadline = self.monotonic() + self.start_timeout_s
        with self._cond:
            while True:
                missing = [m for m in self.expected if not (m in self.live and self.last_done.get(m, -9) >= READY)]
                if not missing:
                    break
                if self.monotonic() > deadline:
                    raise LockstepError(f"lockstep: not ready after {self.start_timeout_s:g} s: {', '.join(missing)}")
                self._cond.wait(0.05)
        self.started_real_s = self.monotonic()
        for k in (DRAIN, PRIME):
            self._grant(k)
            self._collect(k, self.monotonic() + self.start_timeout_s)

    def _collect(self, k: int, deadline: float) -> None:
        """Wait until every member that tick ``k`` waits for has done it, or ``deadline``."""
        with self._cond:
            while True:
                waiting = self._waited(k)
                if not waiting:
                    return
                if self.monotonic() > deadline:
                    for m in waiting:
                        self.misses[m] += 1
                    log.warning("lockstep: tick %d: %s did not report within %g s: it misses the tick",
                                k, ", ".join(waiting), self.step_timeout_s)
                    return
                self._cond.wait(0.05)

    def _grant(self, k: int, end: bool = False) -> None:
        with self._cond:
            counts, self.pending_counts = dict(self.pending_counts), defaultdict(int)
            self.k = k
        self._last_grant = encode_grant(GrantMsg(k, counts, end))
        self.transport.publish(self.keys.clock_grant, self._last_grant)

    def run(self) -> dict:
        """Tick 0 to ``k_end``, then the end; returns the statistics (also in ``lockstep.json``)."""
        self.start()
        last_note = -math.inf
        for k in range(self.k_end + 1):
            if k in self.hold_at:
                self._hold(k)
            t0 = self.monotonic()
            with self._cond:
                self._round = [t0, None, None, None]
            self._grant(k)
            self._collect(k, t0 + self.step_timeout_s)
            with self._cond:
                _, first, last, who = self._round
                self._round = None
            self.rounds.add(self.monotonic() - t0, first, last, who)
            if self.monotonic() - last_note > 0.2:
                last_note = self.monotonic()
                self._note({"k": k})
        self._grant(self.k_end, end=True)  # the same tick, said to be the last: nobody steps past it
        self.wall_s = self.monotonic() - (self.started_real_s or self.monotonic())
        stats = self.stats()
        self._note({"k": self.k_end, "done": True, **stats})
        return stats

    def stats(self) -> dict:
        with self._cond:
            return {"mode": "lockstep", "ticks": self.k_end + 1, "wall_s": self.wall_s,
                    "step_timeout_s": self.step_timeout_s, "misses": dict(self.misses),
                    "joins": dict(self.joins), "rejected": self.rejected,
                    "round_mean_s": self.rounds.total_s / max(1, self.rounds.rounds), "round_worst_s": self.rounds.worst_s,
                    "first_report_mean_s": self.rounds.first_total_s / max(1, self.rounds.rounds),
                    "last_report_mean_s": self.rounds.last_total_s / max(1, self.rounds.rounds),
                    "last_to_report": {m: round(n / max(1, self.rounds.rounds), 3)
                                       for m, n in sorted(self.rounds.last_by.items(), key=lambda kv: -kv[1])}}

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self._alive.undeclare()


class SentSince:
    """Turns links' running counts of messages sent into per-report deltas by channel."""

    def __init__(self):
        self._last: dict = {}

    def add(self, sent: SentCounts, channel: str | None, key, total: int) -> None:
        delta = total - self._last.get(key, 0)
        self._last[key] = total
        if channel is not None and delta > 0:
            sent.add(channel, delta)
