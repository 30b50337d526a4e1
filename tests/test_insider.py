"""An insider's lie (docs/security.md, docs/law.md, disputed states): robot2's agent, with robot2's
own key, flies its vehicle as the law says but tells the fleet it is 1 s further along (or
behind) than it is. Paper 7.2 in lockstep, real Zenoh and MAVLink on loopback.

Before the dispute rule, +1 s throughout brought robot3 0.325 m from the obstacle (d_safe 0.4 m,
UNSAFE), and +1 s from 20 s to 52 s 0.417 m with nothing said. The ground station now checks
every agent's word against its vehicle's own telemetry, flies the fleet on the measured gamma
of one whose word is off, and names it."""

from __future__ import annotations

import pytest

from agent.lie import StateLie
from coordination.mission import mission_from_dict
from pacekeeper.deploy.launcher import Launch
from pacekeeper.report.verify import EXIT_OK, verdict

from .conftest import CONFIGS

pytestmark = pytest.mark.timeout(900)


@pytest.mark.slow
@pytest.mark.zenoh
@pytest.mark.mavlink
@pytest.mark.parametrize("spec,start_s", [
    ("lie:robot2+1.0@0", 0.0),
    ("lie:robot2+1.0@20:until@52", 20.0),
    ("lie:robot2-1.0@20:until@52", 20.0),
])
def test_lockstep_an_insiders_lie_is_disputed_and_the_fleet_keeps_d_safe(tmp_path, mission_72_data, spec, start_s):
    mission = mission_from_dict(mission_72_data)
    lie = StateLie.parse(spec)
    s = Launch(mission, tmp_path / "run", lies=[lie], report=False).run()
    assert s["clock"] == "lockstep" and s["record"]["complete"]
    assert s["collision_free"], s["min_obstacle_distance_m"]
    assert min(s["min_obstacle_distance_m"].values()) > mission.d_safe_m + 0.1
    (span,) = s["disputes"]["robot2"]
    # disputed dispute_after_s after the first look that saw the lie, by its size
    after = mission.safety.dispute_after_s
    assert start_s + after <= span["from_s"] <= start_s + after + 0.25, span
    assert span["worst_gap_s"] == pytest.approx(lie.offset_s, abs=0.15)
    if lie.until_s < mission.duration_s:  # it ended dispute_after_s after the lie did
        assert lie.until_s + after <= span["until_s"] <= lie.until_s + after + 0.25, span
    assert list(s["disputes"]) == ["robot2"] and s["lies"] == [spec.replace("1.0", "1")]
    code, why = verdict(s)
    assert code == EXIT_OK and "DISPUTED: robot2's agent" in why, why


@pytest.mark.parametrize("spec,offset,start,until", [
    ("lie:robot2+1.0@20", 1.0, 20.0, float("inf")),
    ("lie:robot2-1@20:until@52", -1.0, 20.0, 52.0),
    ("lie:robot2+0.25s@0", 0.25, 0.0, float("inf")),
])
def test_a_lie_is_read_as_written(spec, offset, start, until):
    lie = StateLie.parse(spec)
    assert (lie.target, lie.offset_s, lie.from_s, lie.until_s) == ("robot2", offset, start, until)
    assert StateLie.parse(lie.spec()) == lie
    assert lie.gamma_said_s(5.0, start - 0.01) == 5.0 and lie.gamma_said_s(5.0, start) == 5.0 + offset


@pytest.mark.parametrize("spec,why", [
    ("lie:robot2@20", "expected lie:ID+OFFSET@T"),
    ("lie:robot2+0@20", "non-zero"),
    ("lie:robot2+1@30:until@20", "until must come after"),
    ("lie:robot9+1@20", "unknown or virtual agent 'robot9'"),
    ("lie:leader+1@20", "unknown or virtual agent 'leader'"),
    ("explode:robot1@20", "unknown action 'explode' (kill, pause, stop, clock or lie)"),
])
def test_a_bad_lie_or_fault_is_a_clear_error(mission_72_data, spec, why, capsys):
    from pacekeeper.cli import main

    assert main(["run", str(CONFIGS / "paper-7.2-collision-avoidance.yaml"), "--fault", spec, "--quiet"]) == 2
    assert why in capsys.readouterr().err
