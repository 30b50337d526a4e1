"""The process- and link-fault scenarios the fleet must survive on the paper-7.2 mission (the
safety acceptance: tests/test_fault_safety.py runs them, bench/fault_scenarios.py measures them
over several seeds for the table in docs/benchmarks.md)."""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

from coordination.mission import Mission, mission_from_dict

from .launcher import ProcessFault


@dataclass(frozen=True)
class Scenario:
    name: str
    what: str
    faults: tuple[str, ...] = ()
    partitions: tuple[dict, ...] = field(default=())

    def mission(self, data: dict, seed: int) -> Mission:
        d = copy.deepcopy(data)
        d["seed"] = seed
        if self.partitions:
            d.setdefault("network", {}).setdefault("faults", {})["partitions"] = [dict(p) for p in self.partitions]
        return mission_from_dict(d, f"<{self.name}>")

    def process_faults(self, mission: Mission) -> list[ProcessFault]:
        return [ProcessFault.parse(f, mission) for f in self.faults]


SCENARIOS = (
    Scenario("kill-robot1", "robot1's agent killed at 20 s, restarted at 30 s", ("kill:robot1@20:restart@30",)),
    Scenario("kill-robot2", "robot2's agent killed at 20 s, restarted at 30 s", ("kill:robot2@20:restart@30",)),
    Scenario("kill-robot3", "robot3's agent killed at 20 s, restarted at 30 s", ("kill:robot3@20:restart@30",)),
    Scenario("kill-robot2-for-good", "robot2's agent killed at 20 s, never restarted", ("kill:robot2@20",)),
    Scenario("pause-robot2", "robot2's agent frozen (SIGSTOP) from 20 s to 36 s", ("pause:robot2@20:resume@36",)),
    Scenario("stop-gs-15", "the ground station stopped at 15 s", ("stop:ground_station@15",)),
    Scenario("stop-gs-25", "the ground station stopped at 25 s, during the avoidance", ("stop:ground_station@25",)),
    Scenario("kill-gs-25", "the ground station killed at 25 s, during the avoidance, restarted at 28 s",
             ("kill:ground_station@25:restart@28",)),
    Scenario("partition-robot1", "robot1 cut from the fleet and the ground station, 22 s to 32 s",
             partitions=({"start_s": 22.0, "end_s": 32.0, "groups": [["robot1"]]},)),
)
