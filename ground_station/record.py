"""What one incarnation of the ground station leaves in the run directory: its tick record
(``ground_station[-<n>].csv``: the pace, the estimate, each protected vehicle's gamma_delta),
its virtual leaders' agent records, and its counters (``counters-ground_station[-<n>].json``),
rewritten every COUNTERS_EVERY ticks so a killed station leaves what it did up to then."""

from __future__ import annotations

import math
from pathlib import Path

from records.run_dir import (AGENT_COLUMNS, STATION_COLUMNS_HEAD, CsvRecorder, agent_record_path, fmt, record_row,
                             station_counters_path, station_record_path)

from .epoch import write_note

COUNTERS_EVERY = 50  # ticks between two writes of the counters and flushes of the records


class StationRecord:
    def __init__(self, run_dir: Path | None, incarnation: int, conflict_ids: list[str], virtual: list[str]):
        self.run_dir, self.incarnation, self.conflict_ids = run_dir, incarnation, conflict_ids
        self.ticks = None
        self.agents: dict[str, CsvRecorder] = {}
        if run_dir is not None:
            parts = Path(run_dir) / "parts"
            self.ticks = CsvRecorder(station_record_path(parts, incarnation),
                                     (*STATION_COLUMNS_HEAD, *[f"gamma_delta_{v}" for v in conflict_ids]))
            self.agents = {vid: CsvRecorder(agent_record_path(parts, vid, incarnation), AGENT_COLUMNS) for vid in virtual}

    def tick(self, k: int, t_s: float, d, gamma_leader_s: float) -> None:
        """Tick ``k``'s row from the decision ``d`` (``StationDecision``)."""
        if self.ticks is None:
            return
        est = d.estimate
        self.ticks.add((k, fmt(t_s), fmt(d.pace.pace), fmt(d.decision.raw_pace),
                        fmt(est.pace_o if est else math.nan), fmt(est.s_s if est else math.nan),
                        fmt(gamma_leader_s), int(d.decision.avoidance_active),
                        *[fmt(d.decision.gamma_delta_s.get(v, math.nan)) for v in self.conflict_ids]))

    def agent(self, vid: str, rec, role: str) -> None:
        if vid in self.agents:
            self.agents[vid].add(record_row(rec, vid, role))

    def write_counters(self, counters: dict) -> None:
        """The counters written whole, the records flushed with them."""
        if self.run_dir is None:
            return
        for r in [*self.agents.values(), self.ticks]:
            r.flush()
        write_note(self.run_dir, station_counters_path(Path(self.run_dir) / "parts", self.incarnation).name, counters)

    def close(self) -> None:
        for r in [*self.agents.values(), self.ticks]:
            if r is not None:
                r.close()


def incarnation_counters(gs) -> dict:
    """What this incarnation of the station did (``gs``: the ``GroundStation``), for the merge."""
    links = {}
    for inbox in gs.inboxes.values():
        links.update(inbox.counters())
    core, vehicles, sensor = gs.core, gs.vehicles, gs.sensor
    return {
        "process": "ground_station", "incarnation": gs.incarnation, "ticks": gs.stats.as_dict(),
        "first_tick": gs.first_k, "last_tick": gs.last_k, "links": links,
        "clock": {"reference": True, "served": dict(gs.epoch.server.served), "rejected": gs.epoch.server.rejected},
        "observer": gs.watch.counters(), "events": gs.events.all(),
        "safe_state": {"policy": gs.mission.safety.policy, "engagements": core.safe_engagements,
                       "held_ticks": core.held_ticks,
                       # ticks on which a vehicle off its schedule slowed the pace for another
                       "pace_limited_by_vehicles_ticks": core.pair_limited_ticks},
        "proxied_ticks": core.proxied_ticks,
        # agents whose word was not where their vehicles were (docs/law.md, disputed states)
        "disputes": core.dispute_summary(),
        "vehicle_telemetry": ({v: {"received": n, "last_seen_s": vehicles.seen[v].t_s if v in vehicles.seen else None}
                               for v, n in vehicles.received.items()} if vehicles is not None else None),
        "sensor": ({"received": sensor.received, "rejected": dict(sensor.rejected),
                    "implausible": dict(core.trust.implausible) if core.trust else {}} if sensor is not None else None),
        "conflicts": {v: c.__dict__ for v, c in gs.conflicts.items()},
    }
