"""Who is in the fleet, as the ground station sees it: each process's liveliness token (joined,
left) and each agent's telemetry (fresh, stale), and the fleet's events they make."""

from __future__ import annotations

import logging
import math
import threading
from typing import Callable

from fleetlink.inbox import GROUND_STATION

log = logging.getLogger("pacekeeper.ground_station")


class FleetEvents:
    """The fleet's events in the order they happened, on mission time (``None`` before the
    epoch); added from the link's threads and the tick's."""

    def __init__(self, now_s: Callable[[], float]):
        self.now_s = now_s
        self.events: list[dict] = []
        self._lock = threading.Lock()
        self._shown = 0

    def add(self, kind: str, who: str, why: str | None = None) -> None:
        with self._lock:
            t_s = self.now_s()  # -inf before the mission has an epoch (the fleet starting up)
            ev = {"t_s": round(t_s, 3) if math.isfinite(t_s) else None, "event": kind, "who": who}
            if why:
                ev["why"] = why
            self.events.append(ev)
        log.info("fleet: %s %s%s", who, kind, f" ({why})" if why else "")

    def __iter__(self):
        return iter(self.all())

    def all(self) -> list[dict]:
        with self._lock:
            return list(self.events)

    def unshown(self) -> list[dict]:
        """The events since the last call (the live view's)."""
        with self._lock:
            new, self._shown = self.events[self._shown:], len(self.events)
            return new


class FleetWatch:
    """The processes' liveliness and the remote agents' telemetry (5x rarer than their states,
    trusted for nothing but "it is alive"). ``quiet``: a restarted station, which does not say
    that the fleet it finds joined."""

    def __init__(self, mission, transport, keys, remote: list[str], now_s: Callable[[], float], events: FleetEvents,
                 *, quiet: bool = False):
        self.mission, self.keys, self.remote, self.now_s, self.events = mission, keys, remote, now_s, events
        self.quiet = quiet
        self.alive: dict[str, bool] = {}
        self.stale: set[str] = set()
        self.last_heard: dict[str, float] = {}
        self.unknown_alive = 0
        self._known = set(mission.ids) | {GROUND_STATION} | ({mission.obstacle.id} if mission.obstacle else set())
        self._subs = [transport.subscribe(keys.telemetry(v), self._telemetry_handler(v)) for v in remote]
        self._alive_sub = transport.watch_alive(keys.alive_all, self._on_alive)

    def _telemetry_handler(self, vid: str):
        expected = self.keys.telemetry(vid)

        def handler(key: str, payload: bytes) -> None:
            if key == expected:
                self.last_heard[vid] = self.now_s()

        return handler

    def _on_alive(self, key: str, alive: bool) -> None:
        who = key.rsplit("/", 1)[-1]
        if who not in self._known or key != self.keys.alive(who):
            # a token nobody in the mission declares: counted, never an event or a ready process
            self.unknown_alive += 1
            if self.unknown_alive <= 5:
                log.warning("ignored a liveliness token of an unknown process: %s", key)
            return
        if self.alive.get(who) != alive:
            self.alive[who] = alive
            if not (self.quiet and alive) and (alive or not self._mission_over()):
                self.events.add("joined" if alive else "left", who)

    def _mission_over(self) -> bool:
        """From the last tick but one: a process that has done the last tick leaves, and the
        station may see it go before its own clock has that tick's grant (two subscriptions,
        no order between them: 79.98 s in one run, 80.0 s in another). Its going is the
        mission's end, not a fleet event."""
        return self.now_s() >= self.mission.duration_s - self.mission.dt_s - 1e-9

    def missing(self, expected: list[str]) -> list[str]:
        return [w for w in expected if not self.alive.get(w)]

    def check_staleness(self, t_s: float) -> None:
        """An agent whose telemetry is older than its freshness and 5 ticks is stale (an event),
        and fresh again (another) once it is heard."""
        horizon = self.mission.network.freshness_s + 5 * self.mission.dt_s  # telemetry comes every 5 ticks
        for vid, heard in list(self.last_heard.items()):
            stale = t_s - heard > horizon
            if stale and vid not in self.stale:
                self.stale.add(vid)
                self.events.add("stale", vid)
            elif not stale and vid in self.stale:
                self.stale.discard(vid)
                self.events.add("fresh", vid)

    def down(self, vid: str) -> bool:
        return vid in self.stale or self.alive.get(vid) is False

    def gone(self, vid: str) -> bool:
        return self.alive.get(vid) is False

    def take_up(self, t_s: float) -> None:
        """A restart's first tick: every remote agent counted as heard now, so one that stays
        silent goes stale; what changes from here on is said."""
        self.quiet = False
        for vid in self.remote:
            self.last_heard.setdefault(vid, t_s)

    def close(self) -> None:
        self._alive_sub.undeclare()
        for sub in self._subs:
            sub.undeclare()
