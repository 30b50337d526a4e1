"""Fast deterministic single-process simulator of whole missions, vectorised over vehicles and
over runs.

Simulated time only; the clock is the tick counter. Each tick (length ``dt = 1 / rate_hz``):

1. every vehicle publishes its state; the seeded fault model decides, per directed link,
   whether the message is lost and how long it travels (``coordination.faults``);
2. messages that have arrived replace the receiver's copy of that neighbour if newer; a copy
   older than ``freshness_s`` leaves the law's sum (optionally extrapolated by its age with
   the neighbour's gamma_dot: delay compensation);
3. the ground station (virtual leader) estimates the obstacle's virtual time and pace from its
   measured position and speed (eq. 13-14) and runs the avoidance law; the mission pace is
   limited by eq. 19-20;
4. ``coordination.law.step`` advances every gamma (eq. 18, bounds eq. 5-6; zero-order hold on
   gamma_ddot, exact double integration over the tick: see the law's docstring);
5. vehicle models track ``p_i(gamma_i)`` with feed-forward ``p_i'(gamma_i) gamma_dot_i``
   (ideal, or first/second-order trackers with speed/acceleration limits, explicit Euler).

Batching (``simulate_batch``): the runs of a batch are one block-diagonal fleet. Their vehicles
and links sit end to end in the same arrays, so one numpy operation steps every run; each run
keeps its own seed (its own generator, ``LinkFaultModel.combined``), faults, graph, obstacle,
pace schedule, gains and avoidance switch. Every operation is elementwise or reduces within one
run, so a run's numbers are bit for bit those it has alone (``simulate`` is a batch of one, two
with the run without avoidance). Work that is the same for runs sharing an obstacle or a pace
schedule (the obstacle's motion and estimate, the conflicts) is done once for them.

Per-receiver neighbour sums use a CSR matrix over the directed links (sparse for large N).
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import scipy.sparse as sp

from coordination import law
from coordination.avoidance import limit_paces
from coordination.conflicts import conflicts_for
from coordination.faults import LinkFaultModel, block_rows
from coordination.graph import PE_BIN_S, PE_MAX_N, LinkSchedule
from coordination.mission import GROUND_STATION, Mission
from coordination.mission_pace import ConflictTable, decide_paces
from coordination.obstacle import Conflict, ObstacleEstimate, estimate_obstacle
from coordination.safety import GroundStationLoss, hold_needs, update_holds
from coordination.station_core import OBSTACLE_EVERY, OFF_SCHEDULE_S, PAIR_EVERY
from coordination.vehicle_conflicts import off_schedule_look, off_schedule_mask, pair_terms
from coordination.tracking import UnicycleGroup, track
from coordination.trajectories import TrajectoryBank
from sim.errors import BatchError

# Above this many vehicles pairwise separation is not computed every tick (O(N^2)).
SEPARATION_MAX_N = 300
TRACK_LINKS_MAX = 400  # per-link counters in the summary for fleets up to this many links
TOL = 1e-9
KERNELS = ("auto", "numba", "numpy")


@dataclass
class Options:
    avoidance: bool | None = None  # None: as the mission says
    progress: Callable[[float], None] | None = None  # called with the fraction done
    record: bool = True
    baseline: bool = True  # also run without avoidance, for the paper's light-blue line
    kernel: str = "auto"  # numba (sim/kernels.py), numpy (the reference), auto: numba when installed
    # the ground station's safe state (coordination.safety) on the vehicles' truth; None: as the
    # mission's safety.policy says. The run without avoidance never holds: it shows the conflict.
    safe_state: bool | None = None


@dataclass
class Record:
    """Recorded time series: arrays of shape (steps,) or (steps, n)."""

    t_s: np.ndarray
    gamma: np.ndarray
    gamma_dot: np.ndarray
    gamma_ddot: np.ndarray
    chi_i: np.ndarray
    pace: np.ndarray
    pos_enu_m: np.ndarray  # (steps, n, 3)
    target_enu_m: np.ndarray  # (steps, n, 3)
    obstacle_distance_m: np.ndarray
    gamma_delta_s: np.ndarray  # per protected vehicle with a conflict, NaN otherwise
    obstacle_enu_m: np.ndarray  # (steps, 3)
    pace_o: np.ndarray


@dataclass
class SimResult:
    mission: Mission
    ids: list[str]
    roles: list[str]
    virtual: np.ndarray
    record: Record | None
    summary: dict
    conflicts: dict[str, Conflict] = field(default_factory=dict)
    baseline: "SimResult | None" = None


def simulate(mission: Mission, options: Options | None = None) -> SimResult:
    """Run ``mission`` to ``duration_s``; deterministic for a given mission (and seed). With a
    conflict and avoidance on, the run without avoidance (``baseline``) flies in the same batch."""
    options = options or Options()
    avoid = mission.avoidance.enabled if options.avoidance is None else options.avoidance
    with_baseline = bool(options.baseline and _conflicts(mission) and mission.avoidance.enabled
                         and options.avoidance is not False)
    runs = [mission, mission] if with_baseline else [mission]
    safe = mission.safety.policy == "hold" if options.safe_state is None else options.safe_state
    results = simulate_batch(runs, avoidance=[avoid, False][:len(runs)], record=options.record,
                             progress=options.progress, kernel=options.kernel, safe_state=[safe, False][:len(runs)])
    result = results[0]
    if with_baseline:
        result.baseline = results[1]
        result.summary["without_avoidance"] = {
            "source": "the same mission, avoidance off and the safe state off",
            "options": {"avoidance": False, "safe_state": False},
            "min_obstacle_distance_m": result.baseline.summary["min_obstacle_distance_m"],
            "collision_free": result.baseline.summary["collision_free"],
        }
    return result


def simulate_batch(missions: list[Mission], *, avoidance: list[bool] | None = None, record: bool = False,
                   progress: Callable[[float], None] | None = None, kernel: str = "auto",
                   safe_state: list[bool] | None = None) -> list[SimResult]:
    """Every mission's run (in order), advanced together: runs with the same tick length,
    duration, record rate, anti-wind-up and fault-draw block (``faults.block_rows``) form one
    batch; each result is the one ``simulate`` gives that mission alone with ``baseline=False``.
    ``avoidance`` and ``safe_state``: per run, None as the mission says. ``kernel``: as
    ``Options.kernel``."""
    if kernel not in KERNELS:
        raise BatchError(f"kernel must be one of {', '.join(KERNELS)}, got {kernel!r}")
    if kernel == "numba" and not kernels_available():
        raise BatchError('kernel "numba" needs numba: python3 -m pip install -e ".[fast]"')
    fast = kernel == "numba" or (kernel == "auto" and kernels_available())
    if avoidance is None:
        avoidance = [m.avoidance.enabled for m in missions]
    if safe_state is None:
        safe_state = [m.safety.policy == "hold" for m in missions]
    if len(avoidance) != len(missions) or len(safe_state) != len(missions):
        raise BatchError(f"{len(missions)} missions but {len(avoidance)} avoidance and {len(safe_state)} "
                         "safe-state switches")
    groups: dict = {}
    links = [2 * len(m.network.edges) for m in missions]  # directed links per run
    for i, m in enumerate(missions):
        # runs of a batch share the tick, the length, the record and the fault draws' block size
        key = (m.rate_hz, m.duration_s, m.record_hz, m.anti_windup, block_rows(links[i]))
        groups.setdefault(key, []).append(i)
    results: list[SimResult | None] = [None] * len(missions)
    done = 0
    for (*_, block), group in groups.items():
        for members in _split(group, [links[i] * block for i in group]):
            def part(f, first=done, size=len(members)):
                progress((first + f * size) / len(missions))
            batch = _Batch([missions[i] for i in members], [bool(avoidance[i]) for i in members], fast,
                           [bool(safe_state[i]) for i in members])
            for i, r in zip(members, batch.run(record, part if progress is not None else None)):
                results[i] = r
            done += len(members)
    return results


BATCH_DRAWS_MAX = 1 << 24  # uniforms of one kind a batch's block may hold (64 MB of float32)


def _split(members: list[int], draws: list[int]) -> list[list[int]]:
    """Consecutive runs of a group in batches whose fault-draw blocks stay within BATCH_DRAWS_MAX
    (a run larger than that alone is a batch of its own)."""
    out, current, total = [], [], 0
    for i, d in zip(members, draws):
        if current and total + d > BATCH_DRAWS_MAX:
            out.append(current)
            current, total = [], 0
        current.append(i)
        total += d
    return out + ([current] if current else [])


def kernels_available() -> bool:
    """Whether the compiled kernels can run (numba installed); they are imported only when used,
    so a process that never simulates never loads the compiler."""
    return importlib.util.find_spec("numba") is not None


_CONFLICTS_KEPT = 32  # geometries whose conflicts a process keeps between batches (a sweep's tasks)
_conflicts_seen: dict[str, dict[str, Conflict]] = {}


def _conflicts(mission: Mission) -> dict[str, Conflict]:
    """``conflicts_for`` once per geometry: the runs of a sweep share it, and it is the costliest
    part of a run's set-up. It is pure in the fields of the key, so a process keeps the last few
    (each task of a sweep on a cluster is a batch of its own)."""
    if mission.obstacle is None or not mission.avoidance.protect:
        return {}
    key = repr((mission.obstacle, mission.avoidance, mission.d_safe_m, mission.duration_s,
                mission.bounds.gamma_dot_max, [(v.id, v.trajectory) for v in mission.vehicles]))
    if key not in _conflicts_seen:
        if len(_conflicts_seen) >= _CONFLICTS_KEPT:
            _conflicts_seen.pop(next(iter(_conflicts_seen)))
        _conflicts_seen[key] = conflicts_for(mission)
    return dict(_conflicts_seen[key])


@dataclass(frozen=True)
class _VehicleGains:
    """``law.Gains`` per vehicle (each run of a batch its own): what ``law.step`` reads."""

    a: np.ndarray
    b: np.ndarray
    k: np.ndarray


@dataclass(frozen=True)
class _VehicleBounds:
    """The vehicle bounds of ``law.Bounds`` (eq. 5-6) per vehicle, as ``law.step`` reads them."""

    gamma_dot_max: np.ndarray
    gamma_ddot_max: np.ndarray

    @property
    def gamma_dot_low(self) -> np.ndarray:
        return 1.0 - self.gamma_dot_max

    @property
    def gamma_dot_high(self) -> np.ndarray:
        return 1.0 + self.gamma_dot_max


def _segments(sizes) -> np.ndarray:
    return np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)


class _Batch:
    """The block-diagonal fleet of one batch and everything a tick needs, laid out once."""

    def __init__(self, missions: list[Mission], avoidance: list[bool], fast: bool, safe_state: list[bool] | None = None):
        self.missions, self.avoid, self.fast = missions, np.array(avoidance, dtype=bool), fast
        m0 = missions[0]
        self.R = R = len(missions)
        self.dt = dt = m0.dt_s
        self.steps = int(round(m0.duration_s / dt))
        self.rec_every = max(1, int(round(m0.rate_hz / m0.record_hz)))
        self.anti_windup = m0.anti_windup

        # --- vehicles, end to end --------------------------------------------------------------
        vehicles = [v for m in missions for v in m.vehicles]
        self.n_of = np.array([len(m.vehicles) for m in missions])
        self.voff = _segments(self.n_of)
        self.V = V = int(self.voff[-1])
        self.run_v = np.repeat(np.arange(R), self.n_of)
        self.is_leader = np.array([v.role == "leader" for v in vehicles])
        self.virtual = np.array([v.virtual for v in vehicles])
        self.state = law.CoordState(
            gamma=np.array([v.gamma0_s for v in vehicles], dtype=float),
            gamma_dot=np.array([v.gamma_dot0 for v in vehicles], dtype=float),
            chi_i=np.array([v.chi_i0 for v in vehicles], dtype=float),
            is_leader=self.is_leader,
        )
        self.leader = np.array([o + int(np.flatnonzero([v.role == "leader" for v in m.vehicles])[0])
                                for m, o in zip(missions, self.voff)])
        per_v = lambda f: np.array([f(m) for m in missions], dtype=float)[self.run_v]  # noqa: E731
        self.gains = _VehicleGains(per_v(lambda m: m.gains.a), per_v(lambda m: m.gains.b), per_v(lambda m: m.gains.k))
        self.bounds = _VehicleBounds(per_v(lambda m: m.bounds.gamma_dot_max), per_v(lambda m: m.bounds.gamma_ddot_max))
        self.pace_dot_max = np.array([m.bounds.pace_dot_max for m in missions])
        self.pace_ddot_max = np.array([m.bounds.pace_ddot_max for m in missions])

        # --- links, faults ---------------------------------------------------------------------
        src, dst, models = [], [], []
        for m, o in zip(missions, self.voff):
            ids = m.ids
            index = {vid: i for i, vid in enumerate(ids)}
            pairs = [(index[a], index[b]) for a, b in m.network.edges]
            directed = sorted(pairs + [(j, i) for i, j in pairs], key=lambda e: (e[1], e[0]))
            s_loc = np.array([e[0] for e in directed], dtype=np.int64)
            d_loc = np.array([e[1] for e in directed], dtype=np.int64)
            models.append(LinkFaultModel([ids[i] for i in s_loc], [ids[i] for i in d_loc], m.network.faults,
                                         np.random.default_rng(m.seed)))
            src.append(s_loc + o)
            dst.append(d_loc + o)
        self.L_of = np.array([len(s) for s in src])
        self.loff = _segments(self.L_of)
        self.E = E = int(self.loff[-1])
        self.src = np.concatenate(src) if E else np.zeros(0, dtype=np.int64)
        self.dst = np.concatenate(dst) if E else np.zeros(0, dtype=np.int64)
        self.run_l = np.repeat(np.arange(R), self.L_of)
        # sorted by (receiver, sender) within each run, and runs in order: CSR data order is link order
        self.matrix = sp.csr_matrix((np.ones(E), (self.dst, self.src)), shape=(V, V))
        self.matrix.sort_indices()
        self.unit = np.ones(E)
        self.counts = np.bincount(self.dst, minlength=V)
        self.degree = self.counts.astype(float)
        self.faults = LinkFaultModel.combined(models)
        self.ideal = np.array([not m.network.faults.any for m in missions])
        self.ideal_v = self.ideal[self.run_v]
        self.fresh_ticks = np.array([m.network.freshness_s / dt for m in missions])[self.run_l]
        self.compensate = np.array([m.network.delay_compensation for m in missions])[self.run_l]
        self.delay_ticks_max = int(np.ceil(self.faults.max_delay_s / dt - 1e-9)) if self.faults.has_delay else 0
        # eq. 10's mu is measured for runs of 2 to PE_MAX_N vehicles lasting 2 s or more
        self.pe_runs = (self.n_of > 1) & (self.n_of <= PE_MAX_N) & (self.steps * dt >= 2.0)

        # --- paths, vehicle models -------------------------------------------------------------
        self.bank = TrajectoryBank([v.trajectory for v in vehicles])
        self.target = np.zeros((V, 3))
        self.dpdg = np.zeros((V, 3))
        self.bank.evaluate(self.state.gamma, self.target, self.dpdg)
        self.pos = self.target.copy()
        self.vel = self.dpdg * self.state.gamma_dot[:, None]
        model_type = np.array([v.model.type for v in vehicles])
        self.vmax = np.array([v.model.max_speed_mps for v in vehicles])
        self.amax = np.array([v.model.max_accel_mps2 for v in vehicles])
        self.kp = np.array([v.model.kp for v in vehicles])
        self.kd = np.array([v.model.kd for v in vehicles])
        self.all_ideal = bool(np.all(model_type == "ideal"))
        self.model_groups = [(kind, np.flatnonzero(model_type == kind)) for kind in ("ideal", "first_order", "second_order")
                             if np.any(model_type == kind)]
        self.uni_idx = np.flatnonzero(model_type == "unicycle")
        self.unicycles = None
        if self.uni_idx.size:
            wmax = np.array([v.model.max_yaw_rate_radps for v in vehicles])
            u = self.uni_idx
            self.unicycles = UnicycleGroup(self.pos[u], self.dpdg[u] * self.state.gamma_dot[u, None], self.vmax[u],
                                           self.amax[u], wmax[u])
        ideal_run = np.array([all(v.model.type == "ideal" for v in m.vehicles) for m in missions])

        # --- obstacles (one track per distinct obstacle), conflicts, pace schedules ------------
        keys: dict = {}
        self.ob_group = np.array([-1 if m.obstacle is None else keys.setdefault(repr(m.obstacle), len(keys))
                                  for m in missions])
        self.obstacles = [None] * len(keys)
        for m, g in zip(missions, self.ob_group):
            if g >= 0:
                self.obstacles[g] = m.obstacle
        self.has_ob = self.ob_group >= 0
        self.conflicts = [_conflicts(m) for m in missions]
        entries = []
        for r, (m, cs) in enumerate(zip(missions, self.conflicts)):
            index = {vid: i for i, vid in enumerate(m.ids)}
            entries += [(r, int(self.voff[r]) + index[vid], c, m.avoidance.epsilon_s, m.avoidance.eta)
                        for vid, c in cs.items()]
        self.table = ConflictTable.build(entries)
        # each run's conflicts as (vehicle id, entry of the table)
        self.conflict_entries: list[list] = [[] for _ in range(R)]
        for j, (r, vid) in enumerate((r, vid) for r, cs in enumerate(self.conflicts) for vid in cs):
            self.conflict_entries[r].append((vid, j))
        self.epsilon = np.array([m.avoidance.epsilon_s for m in missions])
        self.eta = np.array([m.avoidance.eta for m in missions])
        self.switch_off = np.array([np.inf if m.avoidance.switch_off_s is None else m.avoidance.switch_off_s
                                    for m in missions])
        pace_keys: dict = {}
        self.pace_group = np.array([pace_keys.setdefault(repr(m.pace), len(pace_keys)) for m in missions])
        self.paces = [None] * len(pace_keys)
        for m, g in zip(missions, self.pace_group):
            self.paces[g] = m.pace

        # --- metrics layout ------------------------------------------------------------------
        self.real_idx = np.flatnonzero(~self.virtual)
        self.run_real = self.run_v[self.real_idx]
        pairs_a, pairs_b, self.sep_runs, pair_sizes = [], [], [], []
        for r in range(R):
            mine = self.real_idx[self.run_real == r]
            if 1 < mine.size <= SEPARATION_MAX_N:
                iu, ju = np.triu_indices(mine.size, 1)
                pairs_a.append(mine[iu])
                pairs_b.append(mine[ju])
                self.sep_runs.append(r)
                pair_sizes.append(iu.size)
        self.sep_runs = np.array(self.sep_runs, dtype=np.int64)
        self.sep = (np.concatenate(pairs_a), np.concatenate(pairs_b)) if pairs_a else None
        self.pair_off = _segments(pair_sizes)
        self.pairs_uniform = len(set(pair_sizes)) == 1
        sep_run = np.zeros(R, dtype=bool)
        sep_run[self.sep_runs] = True
        self.positions_each_tick_run = ~ideal_run | self.has_ob | sep_run
        self.positions_each_tick = bool(np.any(self.positions_each_tick_run))
        self.track_lag = np.array([m.tracking.on for m in missions]) & self.positions_each_tick_run & ~ideal_run
        self.lag_delta = np.array([m.tracking.delta_mps for m in missions])[self.run_real]
        self.lag_gain = np.array([m.tracking.gain_per_m for m in missions])
        self.lag_deadband = np.array([m.tracking.deadband_m for m in missions])
        self._safe_layout(missions, [False] * R if safe_state is None else safe_state)

    def _safe_layout(self, missions: list[Mission], safe_state: list[bool]) -> None:
        """The ground station's safe state, for the runs that have it: the pairs of real vehicles
        it judges (a run's separation pairs, so up to SEPARATION_MAX_N vehicles), each pair's and
        each vehicle's threshold and horizon (coordination.safety.hold_needs)."""
        self.safe_run = np.array(safe_state, dtype=bool) & self.positions_each_tick_run
        self.safe_v = self.safe_run[self.run_v] & ~self.virtual
        self.any_safe = bool(np.any(self.safe_run))
        if not self.any_safe:
            return
        per_run = lambda f: np.array([f(m) for m in missions], dtype=float)  # noqa: E731
        horizon, margin, d_safe = (per_run(lambda m: m.safety.horizon_s), per_run(lambda m: m.safety.margin_m),
                                   per_run(lambda m: m.d_safe_m))
        a, b = self.sep if self.sep is not None else (np.zeros(0, dtype=np.int64),) * 2
        mine = self.safe_run[self.run_v[a]]
        self.safe_pairs = (a[mine], b[mine])
        pair_run = self.run_v[self.safe_pairs[0]]
        self.safe_pair_horizon, self.safe_pair_threshold = horizon[pair_run], (d_safe + margin)[pair_run]
        self.safe_horizon_v, self.safe_ob_threshold_v = horizon[self.run_v], d_safe[self.run_v]
        self.safe_margin_v = margin[self.run_v]

    def _off_schedule(self, state: law.CoordState):
        """Each conflict's gamma where its vehicle is more than OFF_SCHEDULE_S off its leader's in a
        run with the safe state (``StationCore``'s rule, ``vehicle_conflicts.off_schedule_mask``),
        and those vehicles; ``(None, None)`` while every such vehicle is with its leader."""
        table = self.table
        if not table.run.size:
            return None, None
        mine = state.gamma[table.vehicle]
        leader = state.gamma[self.leader][table.run]
        off = self.safe_run[table.run] & off_schedule_mask(mine, leader, OFF_SCHEDULE_S)
        if not off.any():
            return None, None
        off_v = np.zeros(self.V, dtype=bool)
        off_v[table.vehicle[off]] = True
        return np.where(off, mine, leader), off_v

    # ------------------------------------------------------------------------------------------
    def run(self, record: bool, progress) -> list[SimResult]:
        R, V, E, dt, steps = self.R, self.V, self.E, self.dt, self.steps
        state = self.state
        net = _Network(self)
        schedule = LinkSchedule(V, self.src, self.dst, dt, PE_BIN_S) if net.want_up else None
        all_up = np.ones(E, dtype=bool)

        obs = self.obstacles
        ob_s = [0.0] * len(obs)
        ob_pace = [o.pace.target(0.0) for o in obs]
        est = [ObstacleEstimate(0.0, 1.0) for _ in obs]
        ob_pos_g = np.full((len(obs), 3), np.nan)
        ob_pos_r = np.full((R, 3), np.nan)
        ob_vel_g, ob_vel_r = np.full((len(obs), 3), np.nan), np.full((R, 3), np.nan)
        safe = _SafeState(self) if self.any_safe else None
        pairs = _PairLook(self) if self.any_safe else None
        est_s, est_pace_o = np.zeros(R), np.ones(R)
        has_ob, ob_group = self.has_ob, self.ob_group
        pace = np.array([p.target(0.0) for p in self.paces])[self.pace_group]
        pace_targets = np.zeros(len(self.paces))
        table = self.table

        n_rec = steps // self.rec_every + 1
        rec = None
        if record:
            rec = Record(
                t_s=np.zeros(n_rec), gamma=np.zeros((n_rec, V)), gamma_dot=np.zeros((n_rec, V)),
                gamma_ddot=np.zeros((n_rec, V)), chi_i=np.zeros((n_rec, V)), pace=np.zeros((n_rec, R)),
                pos_enu_m=np.zeros((n_rec, V, 3)), target_enu_m=np.zeros((n_rec, V, 3)),
                obstacle_distance_m=np.full((n_rec, V), np.nan), gamma_delta_s=np.full((n_rec, V), np.nan),
                obstacle_enu_m=np.full((n_rec, R, 3), np.nan), pace_o=np.full((n_rec, R), np.nan),
            )
        max_coord_err = np.zeros(R)
        min_ob_dist = np.full(V, np.inf)
        track_err_max, track_err_sum, track_err_ticks = np.zeros(V), np.zeros(V), 0
        min_sep = np.full(R, np.inf)
        min_sep_pair = np.full(R, -1, dtype=np.int64)  # index into the pair arrays
        bound_violations, saturated_ticks = np.zeros(R, dtype=np.int64), np.zeros(R, dtype=np.int64)
        pace_err_last10 = np.zeros(R)
        worst = np.full(len(table.run), np.nan)  # gamma_delta's worst while the law acts, per conflict
        case2 = table.case == 2
        gdd = np.zeros(V)
        gamma_delta = np.full(V, np.nan)
        ob_vehicle = has_ob[self.run_v] & ~self.virtual
        progress_every = max(1, steps // 50)
        any_lag = bool(np.any(self.track_lag))
        real_idx, run_real = self.real_idx, self.run_real
        duration = self.missions[0].duration_s

        for k in range(steps + 1):
            t = k * dt
            # 1-2. exchange of states over the faulty network
            disagreement, up = net.exchange(k, t, state)
            if schedule is not None:
                schedule.add(all_up if up is None else up)

            # 3. obstacles and mission pace (the ground station of every run)
            for g, ob in enumerate(obs):
                ob_pos_g[g] = ob.trajectory.position_enu_m(ob_s[g])[0]
                ob_vel_g[g] = ob_vel = ob.trajectory.velocity_enu_mps(ob_s[g])[0] * ob_pace[g]
                if k == 0:
                    est[g] = ObstacleEstimate(ob_s[g], ob_pace[g])
                est[g] = estimate_obstacle(ob.trajectory, ob_pos_g[g], ob_vel, est[g])
            if obs:
                sel = ob_group[has_ob]
                ob_pos_r[has_ob] = ob_pos_g[sel]
                ob_vel_r[has_ob] = ob_vel_g[sel]
                est_s[has_ob] = np.array([e.s_s for e in est])[sel]
                est_pace_o[has_ob] = np.array([e.pace_o for e in est])[sel]
            for g, p in enumerate(self.paces):
                pace_targets[g] = p.target(t)
            schedule_pace = pace_targets[self.pace_group]
            if any_lag:
                lag = law.along_path_lag_m(self.dpdg[real_idx], self.target[real_idx] - self.pos[real_idx],
                                           self.lag_delta)
                worst_lag = np.full(R, -np.inf)
                np.maximum.at(worst_lag, run_real, np.where(np.isfinite(lag), lag, -np.inf))
                schedule_pace = schedule_pace - law.pace_reductions(worst_lag, self.track_lag, self.lag_gain,
                                                                    self.lag_deadband)
            active = self.avoid & (t < self.switch_off)
            # a station that watches its vehicles (the safe state's runs): a protected vehicle off the
            # fleet's schedule meets its conflict on its own gamma, and a vehicle its telemetry puts
            # off its schedule is an obstacle to the others (the station's rules, coordination/)
            entry_gamma, off_v = self._off_schedule(state) if self.any_safe else (None, None)
            if pairs is not None and k % PAIR_EVERY == 0:
                pairs.look(t, state, self.pos, self.vel)
            extra = pairs.extra if pairs is not None else None
            if table.run.size or extra is not None:
                raw_pace, deltas, _ = decide_paces(table, schedule_pace, state.gamma[self.leader], est_s, est_pace_o,
                                                   active, self.epsilon, self.eta, gamma_entry_s=entry_gamma,
                                                   extra=extra)
                gamma_delta[table.vehicle] = deltas
            else:
                raw_pace = schedule_pace  # no conflict: the schedule (decide_pace's first return)
            if k > 0:
                pace, _ = limit_paces(pace, raw_pace, self.pace_dot_max, self.pace_ddot_max, dt)

            # metrics on the state at time t
            if k * dt >= 1.0 - TOL:
                err = np.maximum.reduceat(state.gamma, self.voff[:-1]) - np.minimum.reduceat(state.gamma, self.voff[:-1])
                np.maximum(max_coord_err, err, out=max_coord_err)
            if t >= duration - 10.0 - TOL:
                np.maximum(pace_err_last10, np.maximum.reduceat(np.abs(state.gamma_dot - pace[self.run_v]),
                                                                self.voff[:-1]), out=pace_err_last10)
            if self.positions_each_tick:
                te = np.linalg.norm(self.pos - self.target, axis=1)
                np.fmax(track_err_max, te, out=track_err_max)
                track_err_sum += te
                track_err_ticks += 1
            if obs:
                ob_dist = np.linalg.norm(self.pos - ob_pos_r[self.run_v], axis=1)
                ob_dist[~ob_vehicle] = np.nan
                np.fmin(min_ob_dist, ob_dist, out=min_ob_dist)
            else:
                ob_dist = None
            if self.sep is not None:
                d = np.linalg.norm(self.pos[self.sep[0]] - self.pos[self.sep[1]], axis=1)
                seg_min = np.minimum.reduceat(d, self.pair_off[:-1])
                better = seg_min < min_sep[self.sep_runs]
                if np.any(better):
                    which = np.flatnonzero(better)
                    if self.pairs_uniform:
                        first = np.argmin(d.reshape(len(self.sep_runs), -1)[which], axis=1)
                    else:
                        first = np.array([np.argmin(d[self.pair_off[i]:self.pair_off[i + 1]]) for i in which])
                    runs = self.sep_runs[which]
                    min_sep[runs] = seg_min[which]
                    min_sep_pair[runs] = self.pair_off[which] + first
            if worst.size:
                acting = active[table.run]
                gd_now = gamma_delta[table.vehicle]
                worst = np.where(acting, np.where(case2, np.fmax(worst, gd_now), np.fmin(worst, gd_now)), worst)

            if rec is not None and k % self.rec_every == 0:
                r = k // self.rec_every
                rec.t_s[r] = t
                rec.gamma[r] = state.gamma
                rec.gamma_dot[r] = state.gamma_dot
                rec.gamma_ddot[r] = gdd
                rec.chi_i[r] = np.where(self.is_leader, np.nan, state.chi_i)
                rec.pace[r] = pace
                rec.pos_enu_m[r] = self.pos
                rec.target_enu_m[r] = self.target
                if ob_dist is not None:
                    rec.obstacle_distance_m[r] = ob_dist
                    rec.obstacle_enu_m[r] = ob_pos_r
                    rec.pace_o[r] = np.where(has_ob, est_pace_o, np.nan)
                rec.gamma_delta_s[r] = gamma_delta
            if progress is not None and k % progress_every == 0:
                progress(k / steps)
            if k == steps:
                break

            # the safe state: the agents take up the holds the ground station sent on the tick
            # before, and it decides the next on the vehicles' truth now (as over the network)
            if safe is not None:
                safe.take_up(self.pos, self.vel, k, t, state, net)
                safe.decide(t, self.pos, self.vel, self.dpdg, ob_pos_r[self.run_v], ob_vel_r[self.run_v], off_v)
                if safe.links is not None:  # what it sends them, through each run's faults
                    safe.links.send(k, safe.sent, est_s, est_pace_o if obs else None)

            # 4. coordination law (outside it, a held vehicle's tick of the safe state)
            before = state
            state, gdd = net.law_step(state, disagreement, pace[self.run_v], bound_violations, saturated_ticks)
            if safe is not None:
                state, gdd = safe.outside_law(before, state, gdd, dt)

            # obstacles move at their actual (unknown to the fleet) pace
            for g, ob in enumerate(obs):
                ob_target = ob.pace.target(t)
                step_max = ob.pace_ddot_max * dt
                ob_s[g] += ob_pace[g] * dt
                ob_pace[g] += float(np.clip(ob_target - ob_pace[g], -step_max, step_max))

            # 5. vehicles track their virtual targets (an ideal fleet with nothing to measure each
            # tick is only placed on its paths when it is recorded)
            if not self.positions_each_tick and (k + 1) % self.rec_every != 0 and k + 1 != steps:
                continue
            self.bank.evaluate(state.gamma, self.target, self.dpdg)
            ff = self.dpdg * state.gamma_dot[:, None]
            goal = self.target if safe is None else safe.goal(self.target, ff)  # a held vehicle stops
            if self.all_ideal:
                self.pos[:] = goal
                self.vel[:] = ff
            else:
                for kind, idx in self.model_groups:
                    self.pos[idx], self.vel[idx] = track(kind, self.pos[idx], self.vel[idx], goal[idx], ff[idx],
                                                         self.kp[idx], self.kd[idx], self.vmax[idx], self.amax[idx], dt)
                if self.unicycles is not None:
                    u = self.uni_idx
                    self.pos[u], self.vel[u] = self.unicycles.step(goal[u], ff[u], dt)

        if progress is not None:
            progress(1.0)
        self.state = state
        metrics = dict(max_coord_err=max_coord_err, min_ob_dist=min_ob_dist, track_err_max=track_err_max,
                       track_err_mean=track_err_sum / max(track_err_ticks, 1), min_sep=min_sep,
                       min_sep_pair=min_sep_pair, bound_violations=bound_violations, saturated=saturated_ticks,
                       pace_err_last10=pace_err_last10, worst=worst, pace=pace, net=net, schedule=schedule,
                       safe=safe)
        return [self._result(r, rec, metrics) for r in range(R)]

    # ------------------------------------------------------------------------------------------
    def _result(self, r: int, rec: Record | None, mx: dict) -> SimResult:
        m = self.missions[r]
        ids = m.ids
        v0, v1 = int(self.voff[r]), int(self.voff[r + 1])
        l0, l1 = int(self.loff[r]), int(self.loff[r + 1])
        n, n_links, steps = v1 - v0, l1 - l0, self.steps
        gamma = self.state.gamma[v0:v1]
        index = {vid: i for i, vid in enumerate(ids)}
        real = ~self.virtual[v0:v1]
        real_ids = [vid for vid, ok in zip(ids, real) if ok]
        has_ob = bool(self.has_ob[r])
        pe = mx["schedule"].links(l0, l1, v0, n).mu(1.0) if self.pe_runs[r] else None
        sent = n_links * (steps + 1)
        if self.ideal[r]:
            delivered, dropped_per_link, stale = sent, np.zeros(n_links, dtype=np.int64), 0
        else:
            delivered, stale, per_link = mx["net"].counts(r)
            dropped_per_link = None if per_link is None else (steps + 1) - per_link
        min_sep = float(mx["min_sep"][r])
        pair = None
        if np.isfinite(min_sep):
            j = int(mx["min_sep_pair"][r])
            pair = [ids[int(self.sep[0][j]) - v0], ids[int(self.sep[1][j]) - v0]]
        worst = {vid: mx["worst"][j] for vid, j in self.conflict_entries[r]}
        conflicts = self.conflicts[r]
        summary = {
            "mission": m.name,
            "runner": "sim",
            "seed": m.seed,
            "avoidance": bool(self.avoid[r]),
            "duration_s": m.duration_s,
            "rate_hz": m.rate_hz,
            "vehicles": n,
            "max_coordination_error_s": float(mx["max_coord_err"][r]),
            "final_coordination_error_s": float(gamma.max() - gamma.min()) if n > 1 else 0.0,
            "pace_tracking_error": float(mx["pace_err_last10"][r]),
            "final_pace": float(mx["pace"][r]),
            "d_safe_m": m.d_safe_m,
            "min_obstacle_distance_m": (
                {vid: float(mx["min_ob_dist"][v0 + index[vid]]) for vid in real_ids} if has_ob else {}
            ),
            "min_separation_m": min_sep if np.isfinite(min_sep) else None,
            "min_separation_pair": pair,
            "tracking_error_m": {vid: {"max": float(mx["track_err_max"][v0 + index[vid]]),
                                       "mean": float(mx["track_err_mean"][v0 + index[vid]])}
                                 for vid in real_ids},
            # the simulator's vehicle models are the truth, and it records them on every tick
            "record": {"complete": True, "truth": {vid: "model" for vid in real_ids}, "missing_ticks": {}},
            # the ground station's last resort, as the networked fleet's summary has it
            "safe_state": {"policy": m.safety.policy if self.safe_run[r] else "none",
                           "engagements": int(mx["safe"].engagements[r]) if mx["safe"] is not None else 0,
                           "held_ticks": {vid: int(mx["safe"].held_ticks[v0 + index[vid]]) if mx["safe"] is not None
                                          else 0 for vid in real_ids}},
            "bound_violations": int(mx["bound_violations"][r]),
            "saturated_steps": int(mx["saturated"][r]),
            "conflicts": {vid: c.summary(None if np.isnan(worst[vid]) else float(worst[vid]))
                          for vid, c in conflicts.items()},
            "pe_mu_measured": pe,
            "messages": {"sent": sent, "delivered": delivered, "dropped": sent - delivered, "stale_ticks": stale,
                         "links": n_links},
        }
        ob_ok = all(summary["min_obstacle_distance_m"][v] >= m.d_safe_m for v in real_ids) if has_ob else True
        sep_ok = summary["min_separation_m"] is None or summary["min_separation_m"] >= m.d_safe_m
        summary["collision_free"] = bool(ob_ok and sep_ok)
        summary["link_counters"] = {
            f"{ids[s - v0]}->{ids[d - v0]}": {"sent": int(steps + 1), "delivered": int(steps + 1 - dropped_per_link[e]),
                                              "dropped": int(dropped_per_link[e])}
            for e, (s, d) in enumerate(zip(self.src[l0:l1], self.dst[l0:l1]))
        } if n_links <= TRACK_LINKS_MAX and dropped_per_link is not None else None
        return SimResult(m, ids, [v.role for v in m.vehicles], self.virtual[v0:v1].copy(),
                         _run_record(rec, r, v0, v1, self.R == 1) if rec is not None else None, summary, conflicts)


class _SafeState:
    """The safe state of a batch's runs (docs/law.md, safe state), with the networked fleet's own
    code: the ground station's decision (``coordination.safety.hold_needs`` on the vehicles'
    truth, ``update_holds``' release) and the agents' ticks outside the law (``law.hold_steps``,
    ``law.braking_points_enu_m``). As over the network, a hold decided on tick ``k`` is taken up
    by the agents on tick ``k + 1``."""

    def __init__(self, b: "_Batch"):
        self.b = b
        V = b.V
        self.last_needed_s = np.full(V, np.nan)  # the station's holds
        self.sent = np.zeros(V, dtype=bool)  # what it sent on the last tick
        self.holding, self.resuming = np.zeros(V, dtype=bool), np.zeros(V, dtype=bool)  # the agents'
        self.hold_pos = np.full((V, 3), np.nan)
        self.engagements, self.held_ticks = np.zeros(b.R, dtype=np.int64), np.zeros(V, dtype=np.int64)
        # the station's links to the agents of the runs whose faults reach them (None: no run's do)
        self.links = _StationLinks.build(b)

    def take_up(self, pos: np.ndarray, vel: np.ndarray, k: int, t_s: float, state, net) -> None:
        """The agents' ``set_hold``: a vehicle that begins to hold stops where braking brings it.
        What each agent holds by: the station's word as it reached it (``_StationLinks``)."""
        b = self.b
        hold = self.sent if self.links is None else self.links.holds(k, t_s, self.sent, state, net)
        if not (hold.any() or self.holding.any()):
            return  # nobody holds, nobody begins to (the healthy fleet's every tick)
        begins = hold & ~self.holding
        if begins.any():
            self.hold_pos[begins] = law.braking_points_enu_m(pos[begins], vel[begins], b.amax[begins])
        self.resuming = (self.resuming | (self.holding & ~hold)) & ~hold
        self.holding = hold.copy()

    def decide(self, t_s: float, pos, vel, dpdg, ob_pos, ob_vel, off_v=None) -> None:
        """The station's tick: who must hold, on how the vehicles move now (a held one judged on
        the motion it would resume with, its path's at eq. 5's floor)."""
        b = self.b
        held = self.sent  # the station's holds: those it sent on the last tick
        any_held = bool(held.any())
        resume = np.where(held[:, None], dpdg * b.bounds.gamma_dot_low[:, None], vel) if any_held else None
        h = hold_needs(pos, vel, b.safe_pairs, horizon_s=b.safe_pair_horizon, threshold_m=b.safe_pair_threshold,
                       resume_enu_mps=resume, holding=held if any_held else None, obstacle_enu_m=ob_pos,
                       # off the fleet's schedule the pace cannot slow it: held with the margin, as by the station
                       obstacle_vel_enu_mps=ob_vel, obstacle_threshold_m=b.safe_ob_threshold_v if off_v is None
                       else b.safe_ob_threshold_v + np.where(off_v, b.safe_margin_v, 0.0),
                       obstacle_horizon_s=b.safe_horizon_v, all_finite=True)
        need = h.need & b.safe_v
        if not (any_held or need.any()):
            return  # nobody held and nobody must hold: the holds stay as they are (none)
        self.last_needed_s, began, _ = update_holds(self.last_needed_s, need, t_s)
        if began.any():
            self.engagements += np.bincount(b.run_v[began], minlength=b.R)
        self.sent = np.isfinite(self.last_needed_s)
        self.held_ticks += self.sent

    def outside_law(self, before: law.CoordState, after: law.CoordState, gdd: np.ndarray, dt_s: float):
        """The law's step, but a held or resuming vehicle's tick of the safe state instead."""
        out = self.holding | self.resuming
        if not out.any():
            return after, gdd
        bd = self.b.bounds
        g, gd, acc, resuming = law.hold_steps(before.gamma[out], before.gamma_dot[out], self.holding[out],
                                              bd.gamma_ddot_max[out], bd.gamma_dot_low[out], dt_s)
        state = law.CoordState(after.gamma.copy(), after.gamma_dot.copy(), after.chi_i.copy(), after.is_leader)
        state.gamma[out], state.gamma_dot[out], state.chi_i[out] = g, gd, before.chi_i[out]
        gdd = gdd.copy()
        gdd[out] = acc
        self.resuming[out] = resuming
        return state, gdd

    def goal(self, target: np.ndarray, ff: np.ndarray) -> np.ndarray:
        """Where each vehicle is driven: its target, or while holding where it stops (``ff`` set to
        zero for it, in place)."""
        if not self.holding.any():
            return target
        goal = target.copy()
        goal[self.holding] = self.hold_pos[self.holding]
        ff[self.holding] = 0.0
        return goal


class _PairLook:
    """The station's look at the vehicles off their schedule, every PAIR_EVERY ticks, in each run
    with the safe state: where each vehicle's truth puts it on its path, and the pace terms of
    the others against those off it (``vehicle_conflicts.off_schedule_look``, ``pair_terms``:
    the ground station's own code, one run at a time). ``extra``: the terms as ``decide_paces``
    takes them, kept between two looks (None: no run has any)."""

    def __init__(self, b: "_Batch"):
        self.b = b
        # the vehicles looked at: the real ones of the runs with the safe state and the rule on
        self.real = np.flatnonzero(b.safe_v & np.array([m.safety.vehicle_conflicts for m in b.missions])[b.run_v])
        self.off_s = np.array([m.safety.off_schedule_s for m in b.missions])
        self.extra = None

    def _near(self, state: law.CoordState, pos: np.ndarray) -> np.ndarray:
        """The runs one of whose vehicles may be off its schedule: its agent's gamma off the
        leader's plus its along-path lag behind its target (to first order, in virtual seconds)
        beyond half the bound. The look (a search along each vehicle's path, ~40 us a vehicle)
        would find none off it in the others: 2.4x the CPU of a 50-run batch of paper 7.2 when
        every run was looked at, with the same result."""
        b, v = self.b, self.real
        r = b.run_v[v]
        d = b.target[v] - pos[v]
        speed2 = np.einsum("ij,ij->i", b.dpdg[v], b.dpdg[v])
        lag_s = np.abs(np.einsum("ij,ij->i", d, b.dpdg[v])) / np.maximum(speed2, 1e-12)
        lag_s = np.where(speed2 > 1e-12, lag_s, np.inf)  # a standing stretch: no time scale, look
        margin = np.abs(state.gamma[v] - state.gamma[b.leader[r]]) + lag_s
        near = np.zeros(b.R, dtype=bool)
        near[r[margin > 0.5 * self.off_s[r]]] = True
        return np.flatnonzero(near)

    def look(self, t_s: float, state: law.CoordState, pos: np.ndarray, vel: np.ndarray) -> None:
        b = self.b
        runs, paces, cases = [], [], []
        for r in self._near(state, pos):
            m, v0 = b.missions[r], int(b.voff[r])
            real = [i for i in range(v0, int(b.voff[r + 1])) if not b.virtual[i]]
            ids = {i: m.ids[i - v0] for i in real}
            gamma_leader = float(state.gamma[b.leader[r]])
            where, off, rates = off_schedule_look(m, {ids[i]: (pos[i], vel[i]) for i in real},
                                                  {ids[i]: float(state.gamma[i]) for i in real}, gamma_leader)
            if not off:
                continue
            for term in pair_terms(m, off, where, m.safety.look_ahead_s, rates, m.pace.target(t_s)):
                runs.append(r)
                paces.append(term.pace)
                cases.append(term.case)
        self.extra = ((np.array(runs, dtype=np.int64), np.array(paces, dtype=float), np.array(cases, dtype=np.int64))
                      if runs else None)


class _StationLinks:
    """The ground station's links to the agents of the runs whose faults reach them, as each
    agent's inbox keeps them: the safe state's message every tick and the obstacle estimate every
    OBSTACLE_EVERY ticks, each lost, delayed or cut by the run's ``network.faults`` on the link
    ``ground_station -> vehicle`` (its own generator per run and channel: in distribution the
    fleet's, whose every link draws from its own). An agent holds by the newest word that reached
    it; once that is stale (``safety.max_lag_s``) by the fleet's own rule,
    ``coordination.safety.GroundStationLoss``, on the vehicle's gamma and its neighbours' rates
    (their rates now, where a neighbour's link copy is fresh: the fleet reads the copy)."""

    SAFE, OBSTACLE = 0, 1

    def __init__(self, b: "_Batch", vehicles: np.ndarray):
        self.b, self.v = b, vehicles  # the vehicles whose station link is faulty, in batch order
        n = vehicles.size
        row = np.full(b.V, -1, dtype=np.int64)  # each of them, its row here
        row[vehicles] = np.arange(n)
        self.models = []  # per channel: [(rows, combined model)] grouped by draw block
        for channel in (self.SAFE, self.OBSTACLE):
            groups: dict = {}
            for r in np.unique(b.run_v[vehicles]):
                m, mine = b.missions[r], vehicles[b.run_v[vehicles] == r]
                ids = [m.ids[i - int(b.voff[r])] for i in mine]
                model = LinkFaultModel([GROUND_STATION] * len(ids), ids, m.network.faults,
                                       np.random.default_rng([m.seed, 0x5A7E, channel]))
                groups.setdefault(model.block, []).append((row[mine], model))
            self.models.append([(np.concatenate([rows for rows, _ in g]), LinkFaultModel.combined([m for _, m in g]))
                                for g in groups.values()])
        self.stale_s = np.array([m.safety.max_lag_s for m in b.missions])[b.run_v[vehicles]]
        self.heard_t = np.full(n, np.nan)  # stamp of the newest safe-state message that reached it
        self.heard_seq = np.full(n, -1, dtype=np.int64)
        self.heard_hold = np.zeros(n, dtype=bool)
        self.ob_seq = np.full(n, -1, dtype=np.int64)
        self.ob = np.full((n, 3), np.nan)  # the newest estimate that reached it: (t_s, s_s, pace_o)
        self.pending: dict = {}  # due tick -> [(channel, rows, seq, values)]
        self.rules: dict = {}  # row -> GroundStationLoss, made when first needed
        self.judged = np.zeros(n, dtype=bool)  # stale on the last tick: the rule's, and told when fresh again
        self.in_links = {}

    @classmethod
    def build(cls, b: "_Batch") -> "_StationLinks | None":
        faulty = np.array([m.network.faults.any for m in b.missions])
        vehicles = np.flatnonzero(b.safe_v & faulty[b.run_v])
        return cls(b, vehicles) if vehicles.size else None

    def send(self, k: int, sent: np.ndarray, est_s: np.ndarray, est_pace_o: np.ndarray | None) -> None:
        """What the station sends on tick ``k``: the holds (stamped with the tick they are for), and
        on every OBSTACLE_EVERY-th tick the estimate (stamped with its own)."""
        dt = self.b.dt
        self._send(self.SAFE, k, (k + 1) * dt, sent[self.v])
        if est_pace_o is not None and k % OBSTACLE_EVERY == 0:
            r = self.b.run_v[self.v]
            self._send(self.OBSTACLE, k, k * dt, np.stack([np.full(self.v.size, k * dt), est_s[r], est_pace_o[r]], 1))

    def _send(self, channel: int, k: int, stamp_s: float, values: np.ndarray) -> None:
        dt = self.b.dt
        for rows, model in self.models[channel]:
            delivered, delay_s = model.sample(stamp_s)
            # read on the first tick at or after its stamp plus its delay, and never before the next
            due = np.maximum(k + 1, np.ceil((stamp_s + delay_s) / dt - 1e-9).astype(np.int64))
            due = np.broadcast_to(due, rows.shape)
            for d in np.unique(due[delivered]):
                sel = delivered & (due == d)
                self.pending.setdefault(int(d), []).append((channel, rows[sel], k, values[rows[sel]]))

    def holds(self, k: int, t_s: float, sent: np.ndarray, state, net) -> np.ndarray:
        """Who holds on tick ``k``: ``sent`` for the vehicles whose link is healthy, the word that
        reached the others, or their own rule once it is stale."""
        for channel, rows, seq, values in self.pending.pop(k, []):
            if channel == self.SAFE:
                newer = seq > self.heard_seq[rows]
                got = rows[newer]
                self.heard_seq[got], self.heard_t[got], self.heard_hold[got] = seq, (seq + 1) * self.b.dt, values[newer]
            else:
                newer = seq > self.ob_seq[rows]
                self.ob_seq[rows[newer]], self.ob[rows[newer]] = seq, values[newer]
        hold = sent.copy()
        hold[self.v] = self.heard_hold
        stale = t_s - self.heard_t > self.stale_s  # NaN (nothing heard yet): not stale, no hold
        judge = np.flatnonzero(stale | self.judged)
        self.judged = stale
        for i in judge:
            hold[self.v[i]] = self._rule(i, k, t_s, state, net)
        return hold

    def _rule(self, i: int, k: int, t_s: float, state, net) -> bool:
        b, v = self.b, int(self.v[i])
        r = int(b.run_v[v])
        m = b.missions[r]
        vid = m.ids[v - int(b.voff[r])]
        if i not in self.rules:
            self.rules[i] = GroundStationLoss(m, vid, vid in b.conflicts[r], float(self.stale_s[i]))
        safe = _Word(float(self.heard_t[i]), (vid,) if self.heard_hold[i] else ())
        ob = self.ob[i]
        estimate = (lambda: _Estimate(*ob)) if self.ob_seq[i] >= 0 else (lambda: None)
        hold, _ = self.rules[i].must_hold(k, t_s, safe, estimate, float(state.gamma[v]), float(state.gamma_dot[v]),
                                          lambda: self._rates(v, k, state, net))
        return hold

    def _rates(self, v: int, k: int, state, net) -> np.ndarray:
        b = self.b
        if v not in self.in_links:
            self.in_links[v] = np.flatnonzero(b.dst == v)
        e = self.in_links[v]
        fresh = b.ideal[b.run_l[e]] | (net.last_stamp[e] >= k - b.fresh_ticks[e])
        return state.gamma_dot[b.src[e[fresh]]]


@dataclass(frozen=True)
class _Word:
    t_s: float
    hold: tuple


@dataclass(frozen=True)
class _Estimate:
    t_s: float
    s_s: float
    pace_o: float


class _Network:
    """The links of a batch between ticks (copies held per link, messages in flight, counters) and
    the two steps that touch every link and every vehicle: the exchange and the law. ``fast``:
    the compiled kernels (sim/kernels.py); otherwise numpy, the reference they are tested against."""

    def __init__(self, b: "_Batch"):
        self.b = b
        V, E = b.V, b.E
        self.any_faulty = not bool(np.all(b.ideal))
        self.mixed = self.any_faulty and bool(np.any(b.ideal))
        self.hist_len = b.delay_ticks_max + 2
        self.hist_gamma, self.hist_gdot = np.zeros((self.hist_len, V)), np.zeros((self.hist_len, V))
        self.pending = np.full((b.delay_ticks_max + 1, E), -1, dtype=np.int64)
        self.last_stamp = np.full(E, -(10**9), dtype=np.int64)
        self.last_gamma, self.last_gdot = np.zeros(E), np.zeros(E)
        # per-link counts, for the summary's per-link counters of small fleets (and, in the numpy
        # path and with delays, the totals); per-run totals where the direct kernel keeps them
        self.link_delivered = np.zeros(E, dtype=np.int64)
        self.link_stale = np.zeros(E, dtype=np.int64)
        self.run_delivered, self.run_stale = np.zeros(b.R, dtype=np.int64), np.zeros(b.R, dtype=np.int64)
        self.direct = b.fast and not b.faults.has_delay
        self.per_link = bool(np.any(b.L_of <= TRACK_LINKS_MAX))
        self.want_up = bool(np.any(b.pe_runs))  # which links were fresh, for eq. 10's mu
        self.ones = np.ones(V)
        self.ideal_link = b.ideal[b.run_l]
        if b.fast:
            from sim import kernels

            self.kernels = kernels
            self.row_start = b.matrix.indptr.astype(np.int64)
            self.delivered, self.delay = np.ones(E, dtype=bool), np.zeros(E)
            self.no_cut = np.zeros(E, dtype=bool)
            self.empty_f32, self.empty_f64 = np.zeros(E, dtype=np.float32), np.zeros(E)
            self.compensate_v = np.array([m.network.delay_compensation for m in b.missions])[b.run_v]
            self.fresh_v = np.array([m.network.freshness_s / b.dt for m in b.missions])[b.run_v]
            self.up = np.ones(E, dtype=bool)
            bern, ge, p = b.faults.link_parameters[:3]
            # the specialised kernel's case: nothing but Bernoulli loss and down windows, no ideal run
            # beside faulty ones, no per-link counts or fresh flags wanted
            self.bernoulli = (self.direct and self.any_faulty and not self.mixed and not np.any(ge)
                              and bool(np.all(bern | (p == 0.0))) and not self.per_link and not self.want_up)
        else:
            self.bernoulli = False

    def counts(self, r: int):
        """Run ``r``'s messages delivered and stale link-ticks, and its per-link deliveries (None
        where only totals were kept)."""
        b = self.b
        l0, l1 = int(b.loff[r]), int(b.loff[r + 1])
        if self.direct:
            return int(self.run_delivered[r]), int(self.run_stale[r]), \
                (self.link_delivered[l0:l1] if self.per_link else None)
        return int(self.link_delivered[l0:l1].sum()), int(self.link_stale[l0:l1].sum()), self.link_delivered[l0:l1]

    def exchange(self, k: int, t: float, state: law.CoordState):
        """(disagreement per vehicle, which links were fresh: None when every link was)."""
        return self._exchange_fast(k, t, state) if self.b.fast else self._exchange_numpy(k, t, state)

    def _exchange_numpy(self, k: int, t: float, state: law.CoordState):
        b, faults = self.b, self.b.faults
        if not self.any_faulty or self.mixed:
            b.matrix.data = b.unit
            dis_ideal = b.degree * state.gamma - b.matrix @ state.gamma
            if not self.any_faulty:
                return dis_ideal, None
        delivered, delay_s = faults.sample(t)
        self.link_delivered += delivered
        last_stamp, last_gamma, last_gdot = self.last_stamp, self.last_gamma, self.last_gdot
        if faults.has_delay:
            hist_len, pending = self.hist_len, self.pending
            slot = k % hist_len
            self.hist_gamma[slot] = state.gamma
            self.hist_gdot[slot] = state.gamma_dot
            d_ticks = np.ceil(delay_s / b.dt - 1e-9).astype(np.int64)
            arrive_now = delivered & (d_ticks == 0)
            later = np.flatnonzero(delivered & (d_ticks > 0))
            if later.size:
                slots = (k + d_ticks[later]) % pending.shape[0]
                pending[slots, later] = np.maximum(pending[slots, later], k)
            row = pending[k % pending.shape[0]]
            # messages sent on earlier ticks that arrive at this one, if newer than what is held
            upd = (row >= 0) & (row > last_stamp)
            if np.any(upd):
                stamps = row[upd]
                g_sent = self.hist_gamma[stamps % hist_len, b.src[upd]]
                gd_sent = self.hist_gdot[stamps % hist_len, b.src[upd]]
                last_gamma[upd] = np.where(b.compensate[upd], g_sent - gd_sent * (stamps * b.dt), g_sent)
                last_gdot[upd] = gd_sent
                last_stamp[upd] = stamps
            row[:] = -1
        else:
            arrive_now = delivered
        # Held copy per link as a line in time, gamma_j(t) ~ intercept + gamma_dot_j t, so delay
        # compensation (extrapolating the copy by its age) costs one multiply-add per link.
        sent = state.gamma[b.src]
        sent_rate = state.gamma_dot[b.src]
        np.copyto(last_gdot, sent_rate, where=arrive_now & b.compensate)
        sent = np.where(b.compensate, sent - sent_rate * t, sent)
        np.copyto(last_gamma, sent, where=arrive_now)
        np.copyto(last_stamp, k, where=arrive_now)
        up = last_stamp >= k - b.fresh_ticks
        self.link_stale += ~up
        value = np.where(b.compensate, last_gamma + last_gdot * t, last_gamma)
        # sum over fresh links of (gamma_i - gamma_j), links grouped by receiver (CSR order)
        contrib = np.repeat(state.gamma, b.counts) - value
        contrib *= up
        b.matrix.data = contrib
        dis = b.matrix @ self.ones  # segment sum per receiver
        if self.mixed:
            return np.where(b.ideal_v, dis_ideal, dis), np.where(self.ideal_link, True, up)
        return dis, up

    def _exchange_fast(self, k: int, t: float, state: law.CoordState):
        b, faults = self.b, self.b.faults
        dis = np.empty(b.V)
        if not self.any_faulty:
            self.kernels.exchange_ideal(self.row_start, b.src, state.gamma, b.degree, dis)
            return dis, None
        u, flip, jit = faults.next_uniforms()
        cut = faults.down_at(t)
        bern, ge, p, g2b, b2g, lg, lb, delay_mean, jitter, bad = faults.link_parameters
        if self.bernoulli:
            self.kernels.exchange_bernoulli(k, t, self.row_start, b.src, state.gamma, state.gamma_dot,
                                            self.compensate_v, self.fresh_v, self.empty_f32 if u is None else u, p,
                                            self.no_cut if cut is None else cut, self.last_stamp, self.last_gamma,
                                            self.last_gdot, b.run_v, self.run_delivered, self.run_stale, dis)
            return dis, None
        if self.direct:
            self.kernels.exchange_direct(k, t, self.row_start, b.src, state.gamma, state.gamma_dot, b.degree,
                                         b.ideal_v, self.compensate_v, self.fresh_v,
                                         self.empty_f32 if u is None else u, u is not None,
                                         self.empty_f32 if flip is None else flip, flip is not None, bern, ge, p, g2b,
                                         b2g, lg, lb, bad, self.no_cut if cut is None else cut, cut is not None,
                                         self.last_stamp, self.last_gamma, self.last_gdot, self.per_link,
                                         self.link_delivered, self.link_stale, b.run_v, self.run_delivered,
                                         self.run_stale, self.want_up, self.up, dis)
            return dis, (self.up if self.want_up else None)
        self.kernels.fates(self.empty_f32 if u is None else u, self.empty_f32 if flip is None else flip,
                           self.empty_f64 if jit is None else jit, u is not None, flip is not None, jit is not None,
                           bern, ge, p, g2b, b2g, lg, lb, bad, delay_mean, jitter,
                           self.no_cut if cut is None else cut, cut is not None, self.delivered, self.delay)
        up = np.empty(b.E, dtype=bool)
        self.kernels.exchange(k, t, b.dt, self.row_start, b.src, state.gamma, state.gamma_dot, b.degree, b.ideal_v,
                              self.delivered, self.delay, faults.has_delay, b.compensate, b.fresh_ticks,
                              self.hist_gamma, self.hist_gdot, self.pending, self.last_stamp, self.last_gamma,
                              self.last_gdot, self.link_delivered, self.link_stale, up, dis)
        return dis, up

    def law_step(self, state: law.CoordState, disagreement, pace_v, bound_violations, saturated_ticks):
        """Eq. 18 for every vehicle; counts bound violations and saturated steps per run in place.
        Returns (new state, the acceleration applied)."""
        b = self.b
        if b.fast:
            V = b.V
            out = law.CoordState(np.empty(V), np.empty(V), np.empty(V), state.is_leader)
            gdd, saturated, bad = np.empty(V), np.empty(V, dtype=bool), np.empty(V, dtype=bool)
            self.kernels.law_step(state.gamma, state.gamma_dot, state.chi_i, state.is_leader, disagreement, pace_v,
                                  b.gains.a, b.gains.b, b.gains.k, b.bounds.gamma_dot_max, b.bounds.gamma_ddot_max,
                                  b.dt, b.anti_windup, TOL, out.gamma, out.gamma_dot, out.chi_i, gdd, saturated, bad)
        else:
            res = law.step(state, disagreement, pace_v, b.gains, b.bounds, b.dt, b.anti_windup)
            out, gdd, saturated = res.state, res.gamma_ddot, res.saturated
            bad = (np.abs(out.gamma_dot - 1.0) > b.bounds.gamma_dot_max + TOL) | (np.abs(gdd) > b.bounds.gamma_ddot_max + TOL)
        for flags, counts in ((bad, bound_violations), (saturated, saturated_ticks)):
            if flags.any():
                counts += np.bincount(b.run_v[flags], minlength=b.R)
        return out, gdd


def _run_record(rec: Record, r: int, v0: int, v1: int, whole: bool) -> Record:
    """Run ``r``'s series: the batch's own arrays for a batch of one, contiguous copies otherwise."""
    if whole:
        return Record(rec.t_s, rec.gamma, rec.gamma_dot, rec.gamma_ddot, rec.chi_i, rec.pace[:, 0], rec.pos_enu_m,
                      rec.target_enu_m, rec.obstacle_distance_m, rec.gamma_delta_s, rec.obstacle_enu_m[:, 0],
                      rec.pace_o[:, 0])
    return Record(
        t_s=rec.t_s, gamma=rec.gamma[:, v0:v1].copy(), gamma_dot=rec.gamma_dot[:, v0:v1].copy(),
        gamma_ddot=rec.gamma_ddot[:, v0:v1].copy(), chi_i=rec.chi_i[:, v0:v1].copy(), pace=rec.pace[:, r].copy(),
        pos_enu_m=rec.pos_enu_m[:, v0:v1].copy(), target_enu_m=rec.target_enu_m[:, v0:v1].copy(),
        obstacle_distance_m=rec.obstacle_distance_m[:, v0:v1].copy(), gamma_delta_s=rec.gamma_delta_s[:, v0:v1].copy(),
        obstacle_enu_m=rec.obstacle_enu_m[:, r].copy(), pace_o=rec.pace_o[:, r].copy(),
    )
