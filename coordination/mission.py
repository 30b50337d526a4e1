"""Mission schema (version 1): validation of a parsed mission mapping into typed, immutable specs.

Pure: takes the mapping (already parsed from YAML by the caller) and a source name for errors.
Every error names the source, the field path and the reason, e.g.
``configs/m.yaml: gains.b: must be > 0 (got -1)``. Unknown fields are errors too, so a typo is
never silently ignored. Defaults are written back into the resolved mapping, so the run
directory's ``mission.yaml`` says everything the run used.
"""

from __future__ import annotations

import copy
import difflib
import functools
import math
from dataclasses import dataclass

from . import trajectories as tr
from .faults import DelaySpec, DownWindow, FaultSpec, LinkFault, LossSpec, Partition
from .graph import TOPOLOGIES, GraphError, topology_edges
from .law import Bounds, Gains, TrackingTerm
from .tuning import TRIAL_DELAY_S, TuningError, tune

GROUND_STATION = "ground_station"  # the station's name on the links, in faults and fault specs
SCHEMA_VERSION = 1
VEHICLE_MODELS = ("ideal", "first_order", "second_order", "unicycle")
_MISSING = object()


class MissionError(ValueError):
    """A mission that cannot be run, with the file, field and reason."""

    def __init__(self, source: str, field: str, reason: str):
        self.source, self.field, self.reason = source, field, reason
        super().__init__(f"{source}: {field}: {reason}" if field else f"{source}: {reason}")


class _Reader:
    """Reads one mapping of the mission, tracking the field path and filling defaults."""

    def __init__(self, data, path: str, source: str):
        self.source, self.path = source, path
        if not isinstance(data, dict):
            raise MissionError(source, path or "(top level)", f"must be a mapping, got {_tname(data)}")
        self.data = data
        self._seen: set[str] = set()

    def _field(self, key) -> str:
        return f"{self.path}.{key}" if self.path else str(key)

    def fail(self, key, reason: str):
        raise MissionError(self.source, self._field(key) if key is not None else self.path, reason)

    def raw(self, key, default=_MISSING):
        self._seen.add(key)
        if key not in self.data or self.data[key] is None:
            if default is _MISSING:
                near = difflib.get_close_matches(str(key), [str(k) for k in self.data if k != key], n=1, cutoff=0.75)
                self.fail(key, "missing required field" + (f" (there is {near[0]!r}: did you mean {str(key)!r}?)"
                                                           if near else ""))
            self.data[key] = copy.deepcopy(default)
        return self.data[key]

    def has(self, key) -> bool:
        return key in self.data and self.data[key] is not None

    def number(self, key, default=_MISSING, *, gt=None, ge=None, lt=None, le=None) -> float:
        value = self.raw(key, default)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.fail(key, f"must be a number, got {_tname(value)} {value!r}")
        value = float(value)
        if not math.isfinite(value):
            self.fail(key, f"must be finite, got {value!r}")
        for bound, ok, word in ((gt, lambda v, b: v > b, ">"), (ge, lambda v, b: v >= b, ">="),
                                (lt, lambda v, b: v < b, "<"), (le, lambda v, b: v <= b, "<=")):
            if bound is not None and not ok(value, bound):
                self.fail(key, f"must be {word} {bound:g} (got {value:g})")
        return value

    def integer(self, key, default=_MISSING, *, ge=None) -> int:
        value = self.raw(key, default)
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(key, f"must be an integer, got {_tname(value)} {value!r}")
        if ge is not None and value < ge:
            self.fail(key, f"must be >= {ge} (got {value})")
        return int(value)

    def string(self, key, default=_MISSING, *, choices=None) -> str:
        value = self.raw(key, default)
        if isinstance(value, bool) or not isinstance(value, (str, int)):
            self.fail(key, f"must be a string, got {_tname(value)} {value!r}")
        value = str(value)
        if choices is not None and value not in choices:
            self.fail(key, f"must be one of {', '.join(map(str, choices))} (got {value!r})")
        return value

    def boolean(self, key, default=_MISSING) -> bool:
        value = self.raw(key, default)
        if not isinstance(value, bool):
            self.fail(key, f"must be true or false, got {_tname(value)} {value!r}")
        return value

    def vector(self, key, default=_MISSING) -> list[float]:
        value = self.raw(key, default)
        if not isinstance(value, list) or len(value) not in (2, 3):
            self.fail(key, f"must be a list of 2 or 3 numbers, got {value!r}")
        for i, v in enumerate(value):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                self.fail(f"{key}[{i}]", f"must be a finite number, got {v!r}")
        return [float(v) for v in value] + ([0.0] if len(value) == 2 else [])

    def points(self, key, default=_MISSING) -> list[list[float]]:
        value = self.raw(key, default)
        if not isinstance(value, list):
            self.fail(key, f"must be a list of points, got {_tname(value)}")
        return [_Reader({"p": p}, self._field(f"{key}[{i}]"), self.source).vector("p") for i, p in enumerate(value)]

    def sub(self, key, default=_MISSING) -> "_Reader":
        return _Reader(self.raw(key, default), self._field(key), self.source)

    def items(self, key, default=_MISSING) -> list["_Reader"]:
        value = self.raw(key, default)
        if not isinstance(value, list):
            self.fail(key, f"must be a list, got {_tname(value)}")
        return [_Reader(v, f"{self._field(key)}[{i}]", self.source) for i, v in enumerate(value)]

    def done(self) -> None:
        unknown = sorted(str(k) for k in self.data if k not in self._seen)
        if unknown:
            near = difflib.get_close_matches(unknown[0], sorted(str(k) for k in self._seen), n=1, cutoff=0.6)
            self.fail(unknown[0], f"unknown field (did you mean {near[0]!r}?)" if near else
                      "unknown field (check the spelling; see docs/mission.md)")


def _tname(value) -> str:
    return {dict: "a mapping", list: "a list", str: "a string", bool: "a boolean", type(None): "nothing"}.get(
        type(value), type(value).__name__
    )


ROVER_LEAD_IN_S = 12.0  # a rover flown by velocity targets rolls this long before t = 0 (Mission.lead_in_s)

@dataclass(frozen=True)
class VehicleModel:
    type: str  # ideal | first_order | second_order
    max_speed_mps: float
    max_accel_mps2: float
    kp: float  # position gain [1/s] (first order), [1/s^2] (second order)
    kd: float  # velocity gain [1/s] (second order)
    max_yaw_rate_radps: float = math.inf  # unicycle turn-rate limit


@dataclass(frozen=True)
class VehicleSpec:
    id: str
    role: str  # leader | follower
    model: VehicleModel
    trajectory: tr.Trajectory
    gamma0_s: float
    gamma_dot0: float
    chi_i0: float
    virtual: bool  # a virtual leader (e.g. the ground station): coordinates, never moves a vehicle


@dataclass(frozen=True)
class PaceSchedule:
    """Commanded mission pace steps ``(t_s, pace)``; flown rate-limited by eq. 19-20."""

    points: tuple[tuple[float, float], ...]

    def target(self, t_s: float) -> float:
        value = self.points[0][1]
        for t, p in self.points:
            if t <= t_s:
                value = p
        return value


@dataclass(frozen=True)
class NetworkSpec:
    topology: str
    edges: tuple[tuple[str, str], ...]  # undirected
    freshness_s: float
    delay_compensation: bool
    faults: FaultSpec
    # A process whose offset to the ground station's clock is less certain than this flies on
    # nothing: it holds and reports itself stale (fleetlink/clock.py).
    clock_uncertainty_max_s: float = 0.05


@dataclass(frozen=True)
class ObstacleSpec:
    id: str
    trajectory: tr.Trajectory
    pace: PaceSchedule  # actual pace profile (unknown to the fleet)
    pace_ddot_max: float  # how fast the obstacle changes pace (eq. 15)
    pace_dev_max: float  # declared bound of eq. 15 on |pace_o - 1|
    horizon_s: float  # nominal time span searched for conflicts
    icao_address: int = 0x50_4B_01  # the only ADS-B transponder the ground station believes
    sensor_tolerance_m: float = 0.25  # a report further than this from the declared path is refused


@dataclass(frozen=True)
class AvoidanceSpec:
    enabled: bool
    switch_off_s: float | None
    case: int | None  # None: chosen from the geometry
    gamma_safe_s: float | None  # None: derived from the geometry and d_safe
    epsilon_s: float
    eta: float
    protect: tuple[str, ...]  # vehicles whose conflicts the ground station watches
    per_vehicle: dict  # id -> (case or None, gamma_safe_s or None), overriding the two above

    def for_vehicle(self, vid: str) -> tuple[int | None, float | None]:
        return self.per_vehicle.get(vid, (self.case, self.gamma_safe_s))


SAFETY_POLICIES = ("hold", "none")


@dataclass(frozen=True)
class SafetySpec:
    """The last resort (docs/law.md, safe state): when the vehicles' measured states predict a
    separation below ``d_safe_m + margin_m`` within ``horizon_s`` that the pace cannot prevent,
    the vehicles closing in hold (``policy: hold``) until resuming is predicted safe; and a
    protected vehicle that loses the ground station before its conflict holds clear of the
    obstacle's path. ``none`` turns both off (for comparison)."""

    policy: str = "hold"
    horizon_s: float = 2.0
    margin_m: float = 0.1
    # A vehicle this far (virtual seconds) from the fleet's schedule is an obstacle to the others
    # in the pace law, over this look-ahead (virtual seconds; docs/law.md, several obstacles).
    off_schedule_s: float = 0.5
    look_ahead_s: float = 20.0
    # A process this far behind the mission clock (mission seconds) is lagging: an event in the
    # summary, and the pace it sends is stale at the leaders (their hold-last rule and the
    # ground-station-loss hold then apply). None: max(4 freshness_s, 10 dt), set at load.
    max_lag_s: float | None = None
    # the vehicles off their schedule as obstacles to the others at all (false: the paper's law
    # alone, for comparison; the safe state still holds whoever comes too close)
    vehicle_conflicts: bool = True
    # An agent whose gamma is more than this (virtual seconds, beyond what the ages of its state
    # and of its vehicle's telemetry explain) from where its vehicle's own telemetry puts it on its
    # path, for dispute_after_s (mission seconds), is disputed: the fleet flies on the measured
    # gamma for it (docs/law.md, disputed states)
    dispute_s: float = 0.5
    dispute_after_s: float = 2.0


CLOCK_MODES = ("auto", "lockstep", "realtime")


@dataclass(frozen=True)
class ClockSpec:
    """How a networked run keeps mission time (docs/network.md, time): ``lockstep`` (every
    participant does each tick before the next is granted, so a slow host slows the run and
    never changes it) or ``realtime`` (each process on its own clock, ``--speedup`` times real
    time: real autopilots, tests of real-time behaviour). ``auto``: ``pacekeeper run`` and
    ``demo`` choose lockstep when every vehicle is simulated, realtime otherwise; a process
    started on its own (a deployment) runs realtime.
    ``step_timeout_s``: real seconds a lockstep participant may take for a tick before it
    misses it, as a frozen process would."""

    mode: str = "auto"
    step_timeout_s: float = 10.0

    @property
    def lockstep(self) -> bool:
        return self.mode == "lockstep"


@dataclass(frozen=True)
class Mission:
    version: int
    name: str
    source: str
    duration_s: float
    rate_hz: float
    record_hz: float
    seed: int
    d_safe_m: float
    gains: Gains
    bounds: Bounds
    pace: PaceSchedule
    vehicles: tuple[VehicleSpec, ...]
    network: NetworkSpec
    obstacle: ObstacleSpec | None
    avoidance: AvoidanceSpec
    resolved: dict  # the mapping with every default filled in
    safety: SafetySpec = SafetySpec()
    tracking: TrackingTerm = TrackingTerm()
    anti_windup: bool = True  # law.anti_windup: false runs eq. 18 exactly as the paper writes it
    clock: ClockSpec = ClockSpec()

    @property
    def ids(self) -> list[str]:
        return [v.id for v in self.vehicles]

    @property
    def dt_s(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def n_leaders(self) -> int:
        return sum(v.role == "leader" for v in self.vehicles)

    def vehicle(self, vid: str) -> VehicleSpec:
        try:
            return self._by_id[vid]
        except KeyError:
            raise KeyError(vid) from None

    @functools.cached_property
    def _by_id(self) -> dict[str, VehicleSpec]:
        """The vehicles by id (unique: the schema says so), made once: a 100-vehicle station
        looked a vehicle up 110 times a tick, each a search through the list."""
        return {v.id: v for v in self.vehicles}

    def mavlink(self, vid: str) -> dict:
        """Vehicle ``vid``'s resolved ``mavlink`` section (defaults filled in), a copy."""
        return dict(self.resolved["vehicles"][self.ids.index(vid)].get("mavlink") or {})

    def lead_in_s(self, vid: str) -> float:
        """Mission seconds before t = 0 vehicle ``vid`` starts along its path (the path carried
        backwards, at the starting rate): a car-like rover flown by velocity targets
        (``mavlink.rover_targets: velocity``) can neither hold a point (it circles inside its
        turning circle: ArduRover SITL 0.3 m off) nor start along a tangent from rest (it
        faced the wrong way and U-turned for 10 s, 1.6 m off). 0: it waits at its start, still;
        always in lockstep, where no mission time passes before t = 0."""
        if self.clock.lockstep:
            return 0.0
        return ROVER_LEAD_IN_S if self.mavlink(vid).get("rover_targets") == "velocity" else 0.0

    def neighbours(self, vid: str) -> list[str]:
        out = [b for a, b in self.network.edges if a == vid] + [a for a, b in self.network.edges if b == vid]
        order = {v: i for i, v in enumerate(self.ids)}
        return sorted(set(out), key=order.__getitem__)


def _trajectory(r: _Reader) -> tr.Trajectory:
    kind = r.string("type", choices=("circle", "hover", "line", "polyline", "bezier"))
    try:
        if kind == "circle":
            traj = tr.Circle(r.vector("center_m", [0.0, 0.0, 0.0]), r.number("radius_m", gt=0),
                             r.number("omega_radps"), r.number("phase_rad", 0.0))
            if traj.omega_radps == 0:
                r.fail("omega_radps", "must be non-zero")
        elif kind == "hover":
            traj = tr.Hover(r.vector("position_m"))
        elif kind == "line":
            if r.has("velocity_mps"):
                traj = tr.Line(r.vector("start_m"), r.vector("velocity_mps"))
            else:
                traj = tr.Line.between(r.vector("start_m"), r.vector("end_m"), r.number("speed_mps", gt=0))
        elif kind == "polyline":
            traj = tr.Polyline(r.points("waypoints_m"), r.number("speed_mps", gt=0))
        else:
            traj = tr.Bezier(r.points("control_points_m"), r.number("duration_s", gt=0))
    except tr.TrajectoryError as exc:
        r.fail(None, str(exc))
    r.done()
    return traj


def _schedule(r: _Reader, key: str, default, low: float, high: float) -> PaceSchedule:
    pts = []
    for item in r.items(key, default):
        t = item.number("t_s", ge=0)
        p = item.number("pace", gt=0)
        item.done()
        if pts and t <= pts[-1][0]:
            item.fail("t_s", f"times must increase (got {t:g} after {pts[-1][0]:g})")
        if not low <= p <= high:
            item.fail("pace", f"must lie in [{low:g}, {high:g}] (got {p:g})")
        pts.append((t, p))
    if not pts:
        r.fail(key, "needs at least one point")
    return PaceSchedule(tuple(pts))


def _loss(r: _Reader) -> LossSpec:
    model = r.string("model", "bernoulli", choices=("none", "bernoulli", "gilbert_elliott"))
    prob = {"ge": 0, "le": 1}
    if model == "gilbert_elliott":
        spec = LossSpec(model, 0.0, r.number("p_good_to_bad", **prob), r.number("p_bad_to_good", **prob),
                        r.number("loss_good", 0.0, **prob), r.number("loss_bad", 1.0, **prob))
    else:
        spec = LossSpec(model, r.number("p", 0.0, **prob))
    r.done()
    return spec


def _link_fault(r: _Reader) -> LinkFault:
    loss = _loss(r.sub("loss", {"model": "none"}))
    d = r.sub("delay", {"mean_s": 0.0, "jitter_s": 0.0})
    delay = DelaySpec(d.number("mean_s", 0.0, ge=0), d.number("jitter_s", 0.0, ge=0))
    d.done()
    return LinkFault(loss, delay)


def _network(r: _Reader, ids: list[str], seed: int, leaders: list[str]) -> NetworkSpec:
    known = set(ids)
    order = {v: i for i, v in enumerate(ids)}

    def vid(reader: _Reader, key, default=_MISSING):
        value = reader.string(key, default)
        if value not in known:
            reader.fail(key, f"unknown vehicle {value!r} (vehicles: {', '.join(ids)})")
        return value

    if r.has("edges"):
        topology = r.string("topology", "explicit", choices=("explicit",))
        edges = []
        raw = r.raw("edges")
        if not isinstance(raw, list):
            r.fail("edges", "must be a list of [a, b] pairs")
        for i, pair in enumerate(raw):
            if not isinstance(pair, list) or len(pair) != 2:
                r.fail(f"edges[{i}]", f"must be a pair [a, b], got {pair!r}")
            holder = _Reader({"a": pair[0], "b": pair[1]}, r._field(f"edges[{i}]"), r.source)
            a, b = vid(holder, "a"), vid(holder, "b")
            if a == b:
                r.fail(f"edges[{i}]", f"a vehicle cannot be its own neighbour ({a!r})")
            edges.append(tuple(sorted((a, b), key=order.__getitem__)))
        edges = sorted(set(edges), key=lambda e: (order[e[0]], order[e[1]]))
    else:
        topology = r.string("topology", "all_to_all", choices=TOPOLOGIES)
        hub = vid(r, "hub", leaders[0]) if topology == "star" else None
        p = r.number("random_p", 0.3, gt=0, le=1) if topology == "random" else 0.3
        try:
            idx = topology_edges(topology, ids, hub=hub, p=p, seed=seed)
        except GraphError as exc:
            r.fail("topology", str(exc))
        edges = [(ids[i], ids[j]) for i, j in idx]
    freshness = r.number("freshness_s", 0.5, gt=0)
    compensation = r.boolean("delay_compensation", True)
    clock_max = r.number("clock_uncertainty_max_s", 0.05, gt=0)
    f = r.sub("faults", {})
    default = _link_fault(f.sub("default", {}))
    per_link = {}
    for item in f.items("links", []):
        a, b = vid(item, "from"), vid(item, "to")
        per_link[(a, b)] = _link_fault(item)  # reads loss/delay, then checks unknown fields
    down = []
    for item in f.items("down", []):
        start, end = item.number("start_s", ge=0), item.number("end_s", ge=0)
        if end <= start:
            item.fail("end_s", f"must be after start_s ({end:g} <= {start:g})")
        src = vid(item, "from") if item.has("from") else None
        dst = vid(item, "to") if item.has("to") else None
        if src is None and dst is None:
            item.fail("from", "a down window needs from, to or both")
        down.append(DownWindow(start, end, src, dst, item.boolean("both_ways", True)))
        item.done()
    partitions = []
    for item in f.items("partitions", []):
        start, end = item.number("start_s", ge=0), item.number("end_s", ge=0)
        if end <= start:
            item.fail("end_s", f"must be after start_s ({end:g} <= {start:g})")
        groups_raw = item.raw("groups")
        if not isinstance(groups_raw, list) or not groups_raw:
            item.fail("groups", "must be a non-empty list of lists of vehicle ids")
        groups, seen = [], set()
        for gi, grp in enumerate(groups_raw):
            if not isinstance(grp, list) or not grp:
                item.fail(f"groups[{gi}]", "must be a non-empty list of vehicle ids")
            holder = _Reader({str(k): v for k, v in enumerate(grp)}, item._field(f"groups[{gi}]"), r.source)
            members = tuple(vid(holder, str(k)) for k in range(len(grp)))
            if seen & set(members):
                item.fail(f"groups[{gi}]", f"vehicle {sorted(seen & set(members))[0]!r} is in two groups")
            seen |= set(members)
            groups.append(members)
        partitions.append(Partition(start, end, tuple(groups)))
        item.done()
    f.done()
    r.done()
    spec = FaultSpec(default, per_link, tuple(down), tuple(partitions))
    return NetworkSpec(topology, tuple(edges), freshness, compensation, spec, clock_max)


def _icao(o) -> int:
    """A 24-bit ICAO address, as a number or a hex string ("504B01")."""
    raw = o.raw("icao_address", 0x50_4B_01)
    try:
        value = int(raw, 16) if isinstance(raw, str) else int(raw)
    except (TypeError, ValueError):
        o.fail("icao_address", f"{raw!r} is not a 24-bit ICAO address")
    if isinstance(raw, bool) or not 0 < value < 2**24:
        o.fail("icao_address", f"{raw!r} is not a 24-bit ICAO address")
    return value


def _connected(ids: list[str], edges) -> bool:
    adj = {v: set() for v in ids}
    for a, b in edges:
        adj[a].add(b)
        adj[b].add(a)
    seen, stack = {ids[0]}, [ids[0]]
    while stack:
        for nb in adj[stack.pop()] - seen:
            seen.add(nb)
            stack.append(nb)
    return len(seen) == len(ids)


def _mavlink_section(m: _Reader) -> None:
    """The vehicle's MAVLink side: model, system id, home, signing secret, failsafe timeout."""
    m.string("model", "multirotor", choices=("multirotor", "ground"))
    if m.has("sysid"):
        sysid = m.integer("sysid", ge=1)
        if sysid > 250:
            m.fail("sysid", f"must be at most 250 (got {sysid})")
    else:
        m.raw("sysid", None)
    home = m.sub("home", {})
    if home.has("lat_deg"):
        home.number("lat_deg", ge=-90, le=90)
    if home.has("lon_deg"):
        home.number("lon_deg", ge=-180, le=180)
    if home.has("alt_m"):
        home.number("alt_m")
    home.done()
    if m.has("signing_key_hex"):
        key = m.string("signing_key_hex")
        try:
            if len(bytes.fromhex(key)) != 32:
                raise ValueError
        except ValueError:
            m.fail("signing_key_hex", "must be 64 hex digits (a 32-byte MAVLink 2 signing secret)")
    m.number("setpoint_timeout_s", 1.0, gt=0)
    m.number("max_yaw_rate_radps", 2.84, gt=0)
    m.string("autopilot", "ardupilot", choices=("ardupilot", "px4"))
    m.number("ekf_init_s", 1.0, ge=0)
    m.string("at_end", "hold", choices=("hold", "land"))
    # what the agent sends an ArduPilot rover: position and velocity (the default), or velocity
    # only with its own correction (ArduRover drops the velocity of a target with a position)
    m.string("rover_targets", "position", choices=("position", "velocity"))
    for name, example in (("connection", "tcp:127.0.0.1:5760"), ("gcs_connection", "tcp:127.0.0.1:5762")):
        # an external autopilot, and the ground station's own link to it (syntax checked at load)
        if m.has(name) and not m.string(name).strip():
            m.fail(name, f"must be a MAVLink connection string such as {example}")
    if m.has("gcs_connection") and not m.has("connection"):
        m.fail("gcs_connection", "is the ground station's link to an external autopilot: give its connection too")
    m.done()


def _case_and_gamma_safe(a: _Reader) -> tuple[int | None, float | None]:
    case_raw = a.raw("case", "auto")
    if case_raw not in ("auto", 1, 2):
        a.fail("case", f"must be 1, 2 or auto (got {case_raw!r})")
    case = None if case_raw == "auto" else int(case_raw)
    gs_raw = a.raw("gamma_safe_s", "auto")
    if gs_raw == "auto":
        return case, None
    gamma_safe = a.number("gamma_safe_s")
    if gamma_safe == 0:
        a.fail("gamma_safe_s", "must be non-zero (its sign says the case)")
    if case == 1 and gamma_safe < 0:
        a.fail("gamma_safe_s", f"case 1 needs gamma_safe_s > 0 (got {gamma_safe:g})")
    if case == 2 and gamma_safe > 0:
        a.fail("gamma_safe_s", f"case 2 needs gamma_safe_s < 0 (got {gamma_safe:g})")
    return case, gamma_safe


def _tuned_gains(r: _Reader, ids, leaders, network: NetworkSpec, bounds: Bounds, dt_s: float) -> Gains:
    """``gains: auto``: tuned for the graph (coordination.tuning) and written back as numbers, so
    every process of a run reads the same gains from the resolved mission without tuning again."""
    index = {v: i for i, v in enumerate(ids)}
    if len(ids) < 2:
        gains = Gains(1.0, 1.5, 0.5)  # one vehicle: nothing to coordinate, the law is its own pace loop
    else:
        try:
            f = network.faults
            delay = max([TRIAL_DELAY_S] + [x.delay.mean_s + x.delay.jitter_s for x in (f.default, *f.per_link.values())])
            gains = tune(len(ids), [(index[a], index[b]) for a, b in network.edges],
                         [index[a] for a in leaders], bounds, dt_s, freshness_s=network.freshness_s,
                         delay_s=min(delay, network.freshness_s)).gains
        except TuningError as exc:
            r.fail("gains", f"auto: {exc}")
    r.data["gains"] = {"a": gains.a, "b": gains.b, "k": gains.k, "auto": True}
    return gains


def mission_from_dict(data, source: str = "<mission>") -> Mission:
    """Validate a parsed mission mapping; raise ``MissionError`` naming the field on any mistake."""
    data = copy.deepcopy(data)
    r = _Reader(data, "", source)
    version = r.integer("version")
    if version != SCHEMA_VERSION:
        r.fail("version", f"unsupported schema version {version} (this pacekeeper reads version {SCHEMA_VERSION})")
    name = r.string("name")
    if not name or any(c in name for c in "/*?$# "):
        r.fail("name", f"must be a non-empty key-safe name (no '/', '*', '?', '$', '#', space), got {name!r}")
    r.string("description", "")
    duration = r.number("duration_s", gt=0)
    rate = r.number("rate_hz", 50.0, gt=0, le=1000)
    record = r.number("record_hz", min(rate, 10.0), gt=0)
    if record > rate:
        r.fail("record_hz", f"cannot exceed rate_hz ({record:g} > {rate:g})")
    seed = r.integer("seed", 0, ge=0)
    d_safe = r.number("d_safe_m", gt=0)

    auto_gains = r.raw("gains") == "auto"
    gains = None
    if not auto_gains:
        g = r.sub("gains")
        gains = Gains(g.number("a", gt=0), g.number("b", gt=0), g.number("k", gt=0))
        if g.has("auto"):
            g.boolean("auto")  # a resolved ``gains: auto``: the tuned values, kept as they were
        g.done()
    b = r.sub("bounds")
    bounds = Bounds(
        b.number("gamma_dot_max", gt=0, lt=1), b.number("gamma_ddot_max", gt=0),
        b.number("pace_dot_max", gt=0, lt=1), b.number("pace_ddot_max", gt=0),
    )
    b.done()
    ini = r.sub("initial", {})
    gamma0 = ini.number("gamma_s", 0.0)
    gdot0 = ini.number("gamma_dot", 1.0, gt=0)
    chi0 = ini.number("chi_i", 1.0, gt=0)
    ini.done()
    lo, hi = 1 - bounds.pace_dot_max, 1 + bounds.pace_dot_max
    p = r.sub("pace", {})
    pace = _schedule(p, "schedule", [{"t_s": 0.0, "pace": 1.0}], lo, hi)
    p.done()

    vehicles = []
    seen_ids: set[str] = set()
    for v in r.items("vehicles"):
        vid = v.string("id")
        if not vid or any(c in vid for c in "/*?$#, "):
            v.fail("id", f"must be a non-empty key-safe name (no '/', '*', '?', '$', '#', ',', space), got {vid!r}")
        if vid in seen_ids:
            v.fail("id", f"duplicate vehicle id {vid!r}")
        seen_ids.add(vid)
        role = v.string("role", choices=("leader", "follower"))
        virtual = v.boolean("virtual", False)
        m = v.sub("model", {"type": "ideal"})
        mtype = m.string("type", choices=VEHICLE_MODELS)
        if mtype == "ideal":
            model = VehicleModel(mtype, math.inf, math.inf, 0.0, 0.0)
        elif mtype == "first_order":
            model = VehicleModel(mtype, m.number("max_speed_mps", gt=0), math.inf, m.number("kp", 1.0, gt=0), 0.0)
        elif mtype == "unicycle":  # a ground robot: heading and forward speed (Turtlebot3-like defaults)
            model = VehicleModel(mtype, m.number("max_speed_mps", 0.22, gt=0), m.number("max_accel_mps2", 0.5, gt=0),
                                 0.0, 0.0, m.number("max_yaw_rate_radps", 2.84, gt=0))
        else:
            model = VehicleModel(mtype, m.number("max_speed_mps", gt=0), m.number("max_accel_mps2", gt=0),
                                 m.number("kp", 2.0, gt=0), m.number("kd", 2.5, gt=0))
        m.done()
        traj = _trajectory(v.sub("trajectory"))
        vi = v.sub("initial", {})
        vehicles.append(VehicleSpec(
            vid, role, model, traj,
            vi.number("gamma_s", gamma0), vi.number("gamma_dot", gdot0, gt=0), vi.number("chi_i", chi0, gt=0),
            virtual,
        ))
        vi.done()
        _mavlink_section(v.sub("mavlink", {}))
        v.done()
    if not vehicles:
        r.fail("vehicles", "needs at least one vehicle")
    ids = [v.id for v in vehicles]
    known_ids = set(ids)
    leaders = [v.id for v in vehicles if v.role == "leader"]
    if not leaders:
        r.fail("vehicles", "needs at least one vehicle with role: leader (only leaders know the pace)")

    network = _network(r.sub("network", {}), ids, seed, leaders)
    if len(ids) > 1 and not _connected(ids, network.edges):
        r.fail("network", "the graph is not connected: some vehicles can never coordinate (eq. 10 fails)")
    if auto_gains:
        gains = _tuned_gains(r, ids, leaders, network, bounds, 1.0 / rate)

    obstacle = None
    if r.has("obstacle"):
        o = r.sub("obstacle")
        otraj = _trajectory(o.sub("trajectory"))
        dev = o.number("pace_dev_max", 0.5, gt=0, lt=1)
        obstacle = ObstacleSpec(
            o.string("id", "obstacle"), otraj,
            _schedule(o, "pace_profile", [{"t_s": 0.0, "pace": 1.0}], 1 - dev, 1 + dev),
            o.number("pace_ddot_max", 0.1, gt=0), dev, o.number("horizon_s", duration, gt=0),
            _icao(o), o.number("sensor_tolerance_m", 0.25, gt=0),
        )
        o.done()

    a = r.sub("avoidance", {"enabled": False})
    enabled = a.boolean("enabled", obstacle is not None)
    if enabled and obstacle is None:
        a.fail("enabled", "avoidance needs an obstacle section")
    switch_off = a.number("switch_off_s", ge=0) if a.has("switch_off_s") else a.raw("switch_off_s", None)
    case, gamma_safe = _case_and_gamma_safe(a)
    per_vehicle = {}
    overrides = a.raw("vehicles", {})
    if not isinstance(overrides, dict):
        a.fail("vehicles", "must map vehicle ids to {case, gamma_safe_s}")
    for vid_key, entry in overrides.items():
        if vid_key not in known_ids:
            a.fail(f"vehicles.{vid_key}", f"unknown vehicle {vid_key!r}")
        vr = _Reader(entry, a._field(f"vehicles.{vid_key}"), source)
        per_vehicle[str(vid_key)] = _case_and_gamma_safe(vr)
        vr.done()
    epsilon = a.number("epsilon_s", 0.3, gt=0)
    eta = a.number("eta", 0.1, gt=0, lt=1)
    default_protect = [v.id for v in vehicles if not v.virtual]
    protect_raw = a.raw("protect", default_protect)
    if not isinstance(protect_raw, list):
        a.fail("protect", "must be a list of vehicle ids")
    holder = _Reader({str(i): x for i, x in enumerate(protect_raw)}, a._field("protect"), source)
    protect = []
    for i in range(len(protect_raw)):
        value = holder.string(str(i))
        if value not in known_ids:
            a.fail(f"protect[{i}]", f"unknown vehicle {value!r}")
        protect.append(value)
    a.done()
    avoidance = AvoidanceSpec(enabled, switch_off, case, gamma_safe, epsilon, eta, tuple(protect), per_vehicle)
    sr = r.sub("safety", {})
    safety = SafetySpec(sr.string("policy", "hold", choices=SAFETY_POLICIES), sr.number("horizon_s", 2.0, gt=0),
                        sr.number("margin_m", 0.1, ge=0), sr.number("off_schedule_s", 0.5, gt=0),
                        sr.number("look_ahead_s", 20.0, gt=0),
                        sr.number("max_lag_s", max(4.0 * network.freshness_s, 10.0 / rate), gt=0),
                        sr.boolean("vehicle_conflicts", True), sr.number("dispute_s", 0.5, gt=0),
                        sr.number("dispute_after_s", 2.0, ge=0))
    sr.done()
    lr = r.sub("law", {})
    tr_r = lr.sub("tracking", {})
    tracking = TrackingTerm(tr_r.number("gain_per_m", 0.5, ge=0), tr_r.number("deadband_m", 0.25, ge=0))
    tr_r.done()
    anti_windup = lr.boolean("anti_windup", True)
    lr.done()
    cr = r.sub("clock", {})
    clock = ClockSpec(cr.string("mode", "auto", choices=CLOCK_MODES), cr.number("step_timeout_s", 10.0, gt=0))
    cr.done()
    for item in r.items("process_faults", []):
        action = item.string("action", choices=("kill", "stop", "pause", "clock"))
        target = item.string("target")
        if action == "clock":  # the agent's clock off and drifting from the start (fleetlink/clock.py)
            if target not in known_ids or vehicles[ids.index(target)].virtual:
                item.fail("target", f"unknown or virtual agent {target!r} (the ground station's clock is the reference)")
            offset = item.number("offset_s", 0.0)
            drift = item.number("drift_ppm", 0.0)
            if abs(offset) > 3600 or abs(drift) > 1e5:
                item.fail("offset_s", "an offset within an hour and a drift within 100000 ppm")
            if offset == 0 and drift == 0:
                item.fail("offset_s", "a clock fault needs offset_s, drift_ppm or both")
            item.done()
            continue
        at = item.number("at_s", ge=0)
        if item.has("restart_s"):
            item.number("restart_s", gt=at)
        else:
            item.raw("restart_s", None)
        if action == "kill" and target == GROUND_STATION:
            pass  # a ground station killed (and restarted: it takes the mission up from its record)
        elif action in ("kill", "pause") and (target not in known_ids or vehicles[ids.index(target)].virtual):
            item.fail("target", f"unknown or virtual agent {target!r}")
        if action == "pause" and not item.has("restart_s"):
            item.fail("restart_s", "a pause needs the time it resumes")
        if action == "stop" and target != GROUND_STATION:
            item.fail("target", "only the ground_station can be stopped")
        item.done()
    r.done()
    return Mission(version, name, source, duration, rate, record, seed, d_safe, gains, bounds, pace,
                   tuple(vehicles), network, obstacle, avoidance, data, safety, tracking, anti_windup, clock)
