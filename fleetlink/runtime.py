"""Process plumbing shared by the networked runners: the mission clock, tick pacing, records."""

from __future__ import annotations

import csv
import logging
import math
import shutil
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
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

    def as_dict(self) -> dict:
        return {"ticks": self.ticks, "late_ticks": self.late, "late_threshold_s": self.LATE_S,
                "worst_late_s": self.worst_late_s, "skipped_ticks": self.skipped, "freezes": self.freezes,
                "worst_lag_s": self.worst_lag_s, "lag_threshold_s": self.lag_threshold_s,
                "lag_events": self.lag_events}


def frozen_s(mission) -> float:
    """Behind schedule by more than this (mission seconds), a process has been frozen rather
    than slow (a busy machine stalls a tick by a few tens of ms): its copies are long stale."""
    return max(4.0 * mission.network.freshness_s, 25.0 * mission.dt_s)


@dataclass
class CsvRecorder:
    """Rows appended to a CSV file and flushed every ``flush_every`` rows, so a crash keeps them."""

    path: Path
    columns: tuple
    flush_every: int = 200
    _fh: object = field(default=None, init=False, repr=False)
    _writer: object = field(default=None, init=False, repr=False)
    _pending: int = field(default=0, init=False, repr=False)

    def __post_init__(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = self.path.open("w", newline="", encoding="utf-8")
        self._writer = csv.writer(self._fh, lineterminator="\n")
        self._writer.writerow(self.columns)

    def add(self, row) -> None:
        self._writer.writerow(row)
        self._pending += 1
        if self._pending >= self.flush_every:
            self._fh.flush()
            self._pending = 0

    def close(self) -> None:
        if self._fh is not None and not self._fh.closed:
            self._fh.flush()
            self._fh.close()


AGENT_COLUMNS = ("k", "t_s", "vehicle", "role", "gamma", "gamma_dot", "gamma_ddot", "chi_i", "pace",
                 "x_m", "y_m", "z_m", "target_x_m", "target_y_m", "target_z_m", "neighbours_fresh", "pace_stale",
                 "safe_state")


def record_row(rec, vid: str, role: str) -> tuple:
    """One AGENT_COLUMNS row of a tick record (ENU metres)."""
    p, q = rec.pos_enu_m[0], rec.target_enu_m[0]
    return (rec.k, fmt(rec.t_s), vid, role, fmt(rec.gamma), fmt(rec.gamma_dot), fmt(rec.gamma_ddot), fmt(rec.chi_i),
            fmt(rec.pace), fmt(p[0]), fmt(p[1]), fmt(p[2]), fmt(q[0]), fmt(q[1]), fmt(q[2]), rec.neighbours_fresh,
            int(rec.pace_stale), rec.safe_state)


def first_tick(now_s: float, dt: float) -> int:
    """Tick 0 for a process ready before mission time 0 (or within half a tick of it), else the next due one."""
    return 0 if now_s <= 0.5 * dt else math.ceil(now_s / dt - 1e-9)


def agent_record_path(parts: Path, vid: str, incarnation: int) -> Path:
    """Where one incarnation of one agent records: ``parts/agent-<id>-<incarnation>.csv``."""
    return Path(parts) / f"agent-{vid}-{incarnation}.csv"


def agent_incarnations(parts: Path) -> dict[str, list[int]]:
    """Vehicle id -> the incarnations that have records in ``parts`` (ids may contain '-')."""
    out: dict[str, list[int]] = {}
    for path in Path(parts).glob("agent-*-*.csv"):
        vid, _, inc = path.stem[len("agent-"):].rpartition("-")
        if inc.isdigit():
            out.setdefault(vid, []).append(int(inc))
    return out


def last_recorded_position(parts: Path, vid: str, before_incarnation: int) -> tuple[float, float, float] | None:
    """Where an earlier incarnation of ``vid``'s agent last recorded its vehicle (ENU), or None:
    without MAVLink the agent is its vehicle's simulator too, and a restarted one must find the
    vehicle where the dead one left it, not at the start of its path."""
    for inc in range(before_incarnation - 1, -1, -1):
        path = agent_record_path(parts, vid, inc)
        try:
            lines = path.read_text(encoding="utf-8").splitlines()
        except OSError:
            continue
        header = lines[0].split(",") if lines else []
        for line in reversed(lines[1:]):  # the last whole row (a killed writer may leave half of one)
            cells = line.split(",")
            if len(cells) != len(header):
                continue
            try:
                pos = tuple(float(cells[header.index(c)]) for c in ("x_m", "y_m", "z_m"))
            except ValueError:
                continue
            if all(math.isfinite(x) for x in pos):
                return pos
    return None


class RunDirError(RuntimeFault):
    """A run directory that cannot be used: a non-empty directory that holds no earlier run."""


RUN_DIR_MARKERS = ("mission.yaml", "parts")  # what tells a run directory from any other directory


def clear_run_dir(run_dir: Path, mission_yaml: str, *, keep: tuple[str, ...] = ()) -> Path:
    """A run directory for a new run: everything an earlier run left there removed (its summary,
    figures, logs, records: never a mix of two runs), but files of ``parts/`` matching a ``keep``
    pattern; the resolved mission written in it. A non-empty directory that is not a run
    directory is refused rather than emptied. Returns the mission file's path."""
    run_dir = Path(run_dir)
    if run_dir.is_dir() and any(run_dir.iterdir()) and not any((run_dir / m).exists() for m in RUN_DIR_MARKERS):
        raise RunDirError(f"{run_dir} is not empty and holds no earlier run: give a new or empty run directory")
    parts = run_dir / "parts"
    parts.mkdir(parents=True, exist_ok=True)
    for old in [*(p for p in run_dir.iterdir() if p != parts),
                *(p for p in parts.iterdir() if not any(p.match(pattern) for pattern in keep))]:
        if old.is_dir() and not old.is_symlink():
            shutil.rmtree(old)
        else:
            old.unlink()
    path = run_dir / "mission.yaml"
    path.write_text(mission_yaml, encoding="utf-8")
    return path


def install_stop_signals() -> None:
    """SIGTERM and SIGINT behave like Ctrl-C, so ``finally`` blocks close sessions and flush
    records. SIGINT explicitly too: a process started from a background shell job inherits it
    ignored, and Python then installs no handler, so the launcher's SIGINT went unheard and its
    vehicles were SIGKILLed and reported failed (a fresh-clone run started with `&`)."""

    def handler(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


def wait_for(predicate: Callable[[], object], timeout_s: float, what: str, poll_s: float = 0.01):
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise RuntimeFault(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(poll_s)


def fmt(x: float) -> str:
    return "" if x != x else f"{x:.9g}"  # NaN -> empty cell
