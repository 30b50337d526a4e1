"""Process plumbing shared by the networked runners: the mission clock, tick pacing and its
statistics, stop signals. The records and the run directory are ``records.run_dir``."""

from __future__ import annotations

import logging
import math
import os
import signal
import threading
import time
from dataclasses import dataclass, field
from typing import Callable

log = logging.getLogger("pacekeeper")


class RuntimeFault(RuntimeError):
    """A networked process cannot go on (no epoch, link lost for good)."""


@dataclass
class MissionClock:
    """Mission time ``(clock + offset - epoch) * speedup``.

    ``monotonic`` is this process's clock (the host's monotonic clock, or its UTC mapping with
    any injected fault: fleetlink/clock.py), ``epoch_s`` mission time 0 on the reference clock
    (the ground station's), ``offset`` the estimated reference-minus-own offset (0 for the
    ground station itself, and for processes that share its clock)."""

    epoch_s: float
    speedup: float
    monotonic: Callable[[], float] = time.monotonic
    sleep: Callable[[float], None] = time.sleep
    offset: Callable[[], float] = lambda: 0.0

    def now_s(self) -> float:
        return (self.monotonic() + self.offset() - self.epoch_s) * self.speedup

    def sleep_until(self, t_s: float) -> float:
        """Sleep until mission time ``t_s``; returns how late the tick starts [real seconds]
        (<= 0: on time), measured after the sleep: a process stopped while asleep wakes late."""
        due = self.epoch_s + t_s / self.speedup - self.offset()
        wait = due - self.monotonic()
        if wait > 0:
            self.sleep(wait)
            return self.monotonic() - due
        return -wait


@dataclass
class TickStats:
    ticks: int = 0
    late: int = 0  # ticks started more than LATE_S after their due time
    worst_late_s: float = 0.0
    skipped: int = 0  # ticks jumped over after a freeze (see AgentHost.skip_ahead)
    freezes: list = field(default_factory=list)  # [{"t_s": resumed at, "behind_s": mission seconds lost}]
    # Lag: how far behind the mission clock a tick runs (mission seconds). Beyond the mission's
    # safety.max_lag_s the process is lagging: an event, and what it says is stale to the others.
    lag_threshold_s: float = float("inf")
    worst_lag_s: float = 0.0
    lag_events: list = field(default_factory=list)  # [{"t_s": tick, "lag_s": how far behind}]
    # ticks a realtime agent ran more than 2 ticks behind its schedule, falling behind, and the episodes
    behind: int = 0
    behind_episodes: list = field(default_factory=list)  # [{"t_s": the episode's first tick}]
    LATE_S: float = 0.002
    _lagging: bool = field(default=False, repr=False)

    def note(self, late_s: float, lag_s: float | None = None, t_s: float | None = None) -> bool:
        """One tick, ``late_s`` real seconds after its due time and ``lag_s`` mission seconds
        behind the mission clock; True when this tick starts a lag episode."""
        self.ticks += 1
        if late_s > self.LATE_S:
            self.late += 1
        self.worst_late_s = max(self.worst_late_s, late_s)
        if lag_s is None:
            return False
        self.worst_lag_s = max(self.worst_lag_s, lag_s)
        if lag_s > self.lag_threshold_s and not self._lagging:
            self._lagging = True
            self.lag_events.append({"t_s": round(t_s if t_s is not None else 0.0, 3), "lag_s": round(lag_s, 3)})
            return True
        if lag_s <= 0.5 * self.lag_threshold_s:  # hysteresis: one episode, not one event per tick
            self._lagging = False
        return False

    def note_freeze(self, t_s: float, behind_s: float, skipped: int) -> None:
        """A stall the process cannot make up (see AgentHost.skip_ahead): in the record, so a
        coordination error it causes is explained by the scheduler, not blamed on the law."""
        self.skipped += skipped
        self.freezes.append({"t_s": round(t_s, 3), "behind_s": round(behind_s, 3)})

    def note_behind(self, t_s: float, starts: bool) -> None:
        self.behind += 1
        if starts:
            self.behind_episodes.append({"t_s": round(t_s, 3)})

    def as_dict(self) -> dict:
        return {"ticks": self.ticks, "late_ticks": self.late, "late_threshold_s": self.LATE_S,
                "worst_late_s": self.worst_late_s, "skipped_ticks": self.skipped, "freezes": self.freezes,
                "worst_lag_s": self.worst_lag_s, "lag_threshold_s": self.lag_threshold_s,
                "lag_events": self.lag_events, "behind_ticks": self.behind,
                "behind_episodes": self.behind_episodes}


def frozen_s(mission) -> float:
    """Behind schedule by more than this (mission seconds), a process has been frozen rather
    than slow (a busy machine stalls a tick by a few tens of ms): its copies are long stale."""
    return max(4.0 * mission.network.freshness_s, 25.0 * mission.dt_s)


def first_tick(now_s: float, dt: float) -> int:
    """Tick 0 for a process ready before mission time 0 (or within half a tick of it), else the next due one."""
    return 0 if now_s <= 0.5 * dt else math.ceil(now_s / dt - 1e-9)


def install_stop_signals() -> None:
    """SIGTERM and SIGINT behave like Ctrl-C, so ``finally`` blocks close sessions and flush
    records. SIGINT explicitly too: a process started from a background shell job inherits it
    ignored, and Python then installs no handler, so the launcher's SIGINT went unheard and its
    vehicles were SIGKILLed and reported failed (a fresh-clone run started with `&`). A process
    the launcher started also stops this way once the launcher is gone (``_stop_with_launcher``)."""

    def handler(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    _stop_with_launcher()


PARENT_ENV = "PACEKEEPER_PARENT_PID"  # set by the launcher for the processes it starts
PARENT_CHECK_S = 0.5


def _stop_with_launcher() -> None:
    """A process the launcher started stops (SIGTERM to itself: the same clean exit) once the
    launcher is gone, however it went: a SIGKILLed launcher had left its router and vehicles
    running, each using CPU, until someone found them. Only with ``PACEKEEPER_PARENT_PID``:
    a process a user starts by hand, or a container's, lives on its own."""
    try:
        parent = int(os.environ.get(PARENT_ENV, ""))
    except ValueError:
        return
    if os.getppid() != parent:
        return  # not started by that launcher (an inherited variable)

    def watch():
        while os.getppid() == parent:
            time.sleep(PARENT_CHECK_S)
        os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=watch, name="launcher-watch", daemon=True).start()


def wait_for(predicate: Callable[[], object], timeout_s: float, what: str, poll_s: float = 0.01):
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise RuntimeFault(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(poll_s)


