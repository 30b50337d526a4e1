"""Larger fleets built on the paper's section-7.2 mission, for the benchmarks, the tests and users
who want to try a fleet of their own size (``pacekeeper fleet``).

Robots 1-3 and the obstacle are section 7.2's; every further robot flies the same 1.5 m circle
around its own centre, 4 m apart in a column north of the first circle, out of the obstacle's
way: the avoidance problem stays the paper's (robot 1 is threatened), and what grows is the
fleet that has to follow the leader's pace.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path

from pacekeeper.missionfile import load_yaml

BASE = Path(__file__).resolve().parent.parent / "configs" / "paper-7.2-collision-avoidance.yaml"
COLUMN_SPACING_M = 4.0


def paper_fleet(n_robots: int, *, topology: str = "ring", loss: float = 0.0, delay_s: float = 0.0,
                gains="auto", seed: int = 2, random_p: float = 0.3, duration_s: float | None = None) -> dict:
    """The section-7.2 mission with ``n_robots`` followers (>= 3) as a mission mapping."""
    if n_robots < 3:
        raise ValueError(f"the paper's fleet has at least 3 robots, got {n_robots}")
    data = load_yaml(BASE.read_text())
    data["name"] = f"paper-7.2-fleet-{n_robots}-{topology}"
    data["description"] = f"Section 7.2 with {n_robots} robots, {topology} graph"
    robots = data["vehicles"][1:]
    template = robots[0]
    for i in range(3, n_robots):
        r = copy.deepcopy(template)
        r["id"] = f"robot{i + 1}"
        r["mavlink"]["sysid"] = i + 2
        r["trajectory"]["center_m"] = [0.0, COLUMN_SPACING_M * (i - 2), 0.0]
        r["trajectory"]["phase_rad"] = (2.0 * math.pi * i / 7.0) % (2.0 * math.pi)
        robots.append(r)
    data["vehicles"] = data["vehicles"][:1] + robots
    data["network"] = {"topology": topology, "freshness_s": 0.5}
    if topology == "random":
        data["network"]["random_p"] = random_p
    faults = {}
    if loss > 0:
        faults["loss"] = {"model": "bernoulli", "p": float(loss)}
    if delay_s > 0:
        faults["delay"] = {"mean_s": float(delay_s)}
    if faults:
        data["network"]["faults"] = {"default": faults}
    data["gains"] = gains
    data["seed"] = seed
    if duration_s is not None:
        data["duration_s"] = duration_s
    return data
