"""Records and the run directory (docs/architecture.md): CSV recorders, the columns of each
record, where an agent's incarnations write, and a fresh run directory."""

from __future__ import annotations

import csv
import math
import shutil
from dataclasses import dataclass, field
from pathlib import Path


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

    def flush(self) -> None:
        if self._fh is not None and not self._fh.closed:
            self._fh.flush()
            self._pending = 0

    def close(self) -> None:
        if self._fh is not None and not self._fh.closed:
            self._fh.flush()
            self._fh.close()


# A vehicle's truth record, as the merge reads it (pacekeeper/report/merge.py: read_truth): the
# host's monotonic time of each sample and the position and velocity in ENU. The simulated
# vehicle writes its own (with its armed state and mode after these); the ground station writes
# an external autopilot's, from its telemetry.
TRUTH_COLUMNS = ("mono_s", "x_m", "y_m", "z_m", "vx_mps", "vy_mps", "vz_mps")

AGENT_COLUMNS = ("k", "t_s", "vehicle", "role", "gamma", "gamma_dot", "gamma_ddot", "chi_i", "pace",
                 "x_m", "y_m", "z_m", "target_x_m", "target_y_m", "target_z_m", "neighbours_fresh", "pace_stale",
                 "safe_state")


def record_row(rec, vid: str, role: str) -> tuple:
    """One AGENT_COLUMNS row of a tick record (ENU metres)."""
    p, q = rec.pos_enu_m[0], rec.target_enu_m[0]
    return (rec.k, fmt(rec.t_s), vid, role, fmt(rec.gamma), fmt(rec.gamma_dot), fmt(rec.gamma_ddot), fmt(rec.chi_i),
            fmt(rec.pace), fmt(p[0]), fmt(p[1]), fmt(p[2]), fmt(q[0]), fmt(q[1]), fmt(q[2]), rec.neighbours_fresh,
            int(rec.pace_stale), rec.safe_state)


# A compose deployment gives every container but the ground station a folder of its own,
# ``parts/<service>/``, mounted as that container's ``parts/`` and writable by it alone; the
# ground station (the judge) writes ``parts/`` itself. A record is read from the folder of the
# container that writes it and from no other, so an agent cannot put a vehicle's truth, the
# obstacle's record or the clock's where the merge reads them (docs/security.md). A local run
# has ``parts/`` alone, all of it read.
ROUTER_RECORDS = ("lockstep.json",)


def written_by(service: str, name: str) -> bool:
    """Whether record ``name`` is one that container ``service`` writes: ``<service>.csv``,
    ``<service>-<n>.csv`` (an agent's incarnations), ``counters-<service>[-<n>].json``, and the
    router's clock notes."""
    if service == "router":
        return name in ROUTER_RECORDS
    stem = name.rsplit(".", 1)[0]
    for s in (stem, stem[len("counters-"):] if stem.startswith("counters-") else None):
        if s is not None and (s == service or (s.startswith(service + "-") and s[len(service) + 1:].isdigit())):
            return True
    return False


@dataclass(frozen=True)
class Parts:
    """The records of a run: ``parts/`` and, in a compose run, each container's own folder in it."""

    root: Path

    def glob(self, pattern: str) -> list[Path]:
        own = sorted(p for p in Path(self.root).glob(pattern) if p.is_file())
        theirs = sorted(p for d in self.folders() for p in d.glob(pattern) if p.is_file() and written_by(d.name, p.name))
        return own + theirs

    def find(self, name: str) -> Path | None:
        """Where record ``name`` is (``parts/`` first), or None."""
        if (Path(self.root) / name).is_file():
            return Path(self.root) / name
        return next((d / name for d in self.folders() if written_by(d.name, name) and (d / name).is_file()), None)

    def folders(self) -> list[Path]:
        root = Path(self.root)
        return sorted(d for d in root.iterdir() if d.is_dir()) if root.is_dir() else []


def agent_record_path(parts: Path, vid: str, incarnation: int) -> Path:
    """Where one incarnation of one agent records: ``parts/agent-<id>-<incarnation>.csv``."""
    return Path(parts) / f"agent-{vid}-{incarnation}.csv"


def agent_incarnations(parts: Path) -> dict[str, list[int]]:
    """Vehicle id -> the incarnations that have records in ``parts`` (ids may contain '-')."""
    out: dict[str, list[int]] = {}
    for path in Parts(Path(parts)).glob("agent-*-*.csv"):
        vid, _, inc = path.stem[len("agent-"):].rpartition("-")
        if inc.isdigit():
            out.setdefault(vid, []).append(int(inc))
    return out


def last_rows(path: Path | None, columns: tuple[str, ...], n: int = 1) -> list[tuple[float, ...]]:
    """The last ``n`` whole rows of a CSV record whose ``columns`` are all finite numbers, oldest
    first (a killed writer may leave half of its last row, or none of its last flush)."""
    if path is None:
        return []
    try:
        lines = Path(path).read_text(encoding="utf-8").splitlines()
    except OSError:
        return []
    header = lines[0].split(",") if lines else []
    if not all(c in header for c in columns):
        return []
    out: list[tuple[float, ...]] = []
    for line in reversed(lines[1:]):
        cells = line.split(",")
        if len(cells) != len(header):
            continue
        try:
            row = tuple(float(cells[header.index(c)]) for c in columns)
        except ValueError:
            continue
        if all(math.isfinite(x) for x in row):
            out.append(row)
            if len(out) == n:
                break
    return out[::-1]


def last_recorded_position(parts: Path, vid: str, before_incarnation: int) -> tuple[float, float, float] | None:
    """Where an earlier incarnation of ``vid``'s agent last recorded its vehicle (ENU), or None:
    without MAVLink the agent is its vehicle's simulator too, and a restarted one must find the
    vehicle where the dead one left it, not at the start of its path."""
    for inc in range(before_incarnation - 1, -1, -1):
        rows = last_rows(Parts(Path(parts)).find(agent_record_path(parts, vid, inc).name), ("x_m", "y_m", "z_m"))
        if rows:
            return rows[-1]
    return None


STATION_COLUMNS_HEAD = ("k", "t_s", "pace", "pace_raw", "pace_o", "s_obstacle_s", "gamma_leader", "avoidance_active")


def station_record_path(parts: Path, incarnation: int) -> Path:
    """Where one incarnation of the ground station records its ticks: ``parts/ground_station.csv``,
    then ``ground_station-<n>.csv`` for each restart."""
    return Path(parts) / ("ground_station.csv" if incarnation == 0 else f"ground_station-{incarnation}.csv")


def station_counters_path(parts: Path, incarnation: int) -> Path:
    return Path(parts) / ("counters-ground_station.json" if incarnation == 0
                          else f"counters-ground_station-{incarnation}.json")


def station_records(parts: Path) -> list[Path]:
    """Every incarnation's tick record, in the order they ran."""
    found = [(0, p) for p in [Parts(Path(parts)).find("ground_station.csv")] if p is not None]
    for p in Parts(Path(parts)).glob("ground_station-*.csv"):
        inc = p.stem.rpartition("-")[2]
        if inc.isdigit():
            found.append((int(inc), p))
    return [p for _, p in sorted(found)]


@dataclass(frozen=True)
class StationResume:
    """What a restarted ground station takes up from its earlier incarnations' record: the last
    tick it decided, the pace and its rate there (eq. 19-20's state, which the leaders have
    flown on since), and its last obstacle estimate (``t_s``, ``s_s``, ``pace_o``; None without one)."""

    k: int
    pace: float
    pace_dot: float
    obstacle: tuple[float, float, float] | None


def station_resume(parts: Path, dt_s: float) -> StationResume | None:
    """The newest earlier incarnation's last two whole rows (None: it recorded none)."""
    for path in reversed(station_records(parts)):
        rows = last_rows(path, ("k", "t_s", "pace"), 2)
        if not rows:
            continue
        k, _, pace = rows[-1]
        pace_dot = (rows[-1][2] - rows[0][2]) / ((rows[-1][0] - rows[0][0]) * dt_s) if len(rows) == 2 else 0.0
        # the last row with an estimate (none before the first trusted report): a second read
        # of a file of at most one mission, once per restart
        est = last_rows(path, ("t_s", "s_obstacle_s", "pace_o"))
        return StationResume(int(k), pace, pace_dot, est[-1] if est else None)
    return None


class RunDirError(RuntimeError):
    """A run directory that cannot be used: a non-empty directory that holds no earlier run."""


RUN_DIR_MARKERS = ("mission.yaml", "parts")  # what tells a run directory from any other directory


def clear_run_dir(run_dir: Path, mission_yaml: str, *, keep: tuple[str, ...] = (), keep_folders: bool = False) -> Path:
    """A run directory for a new run: everything an earlier run left there removed (its summary,
    figures, logs, records: never a mix of two runs), but files of ``parts/`` matching a ``keep``
    pattern; the resolved mission written in it. ``keep_folders``: the folders in ``parts/``
    (compose containers' own, mounted in them: removing one would cut its container off) are
    emptied the same way, not removed. A non-empty directory that is not a run directory is
    refused rather than emptied. Returns the mission file's path."""
    run_dir = Path(run_dir)
    if run_dir.is_dir() and any(run_dir.iterdir()) and not any((run_dir / m).exists() for m in RUN_DIR_MARKERS):
        raise RunDirError(f"{run_dir} is not empty and holds no earlier run: give a new or empty run directory")
    parts = run_dir / "parts"
    parts.mkdir(parents=True, exist_ok=True)
    folders = [d for d in parts.iterdir() if d.is_dir() and not d.is_symlink()] if keep_folders else []
    records = [p for d in [parts, *folders] for p in d.iterdir() if p not in folders]
    for old in [*(p for p in run_dir.iterdir() if p != parts),
                *(p for p in records if not any(p.match(pattern) for pattern in keep))]:
        if old.is_dir() and not old.is_symlink():
            shutil.rmtree(old)
        else:
            old.unlink()
    path = run_dir / "mission.yaml"
    path.write_text(mission_yaml, encoding="utf-8")
    return path



def fmt(x: float) -> str:
    return "" if x != x else f"{x:.9g}"  # NaN -> empty cell
