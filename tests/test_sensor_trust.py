"""The obstacle sensor's trust, on its own (coordination.sensing.SensorTrust): a pure state
machine fed report by report, against the paper 7.2 obstacle (a line at 0.45 m/s, pace within
1 +- 0.2, changing by at most 0.1 per second). End to end it is also flown under a spoofer
(tests/test_security.py)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from coordination.mission import mission_from_dict
from coordination.sensing import SUSPECT_S, SensorTrust

pytestmark = pytest.mark.timeout(60)


@dataclass(frozen=True)
class Meas:
    t_s: float
    pos_enu_m: tuple
    vel_enu_mps: tuple


@pytest.fixture()
def obstacle(mission_72_data):
    return mission_from_dict(mission_72_data).obstacle


def true_report(ob, t_s: float, ahead_s: float = 0.0, off_m: float = 0.0) -> Meas:
    """Where the obstacle is at its nominal pace (``ahead_s`` further along its path, ``off_m``
    beside it, for a spoofer)."""
    s = t_s + ahead_s
    pos = ob.trajectory.position_enu_m(s)[0] + np.array([0.0, off_m, 0.0])
    return Meas(t_s, tuple(pos), tuple(ob.trajectory.velocity_enu_mps(s)[0]))


def feed(trust, reports):
    """Each report at its own time, one a tick; the events with their times."""
    events = []
    for m in reports:
        _, ev = trust.update(m.t_s, [(m, m.t_s)])
        events += [(m.t_s, kind, why) for kind, why in ev]
    return events


def test_a_true_stream_is_trusted_report_by_report(obstacle):
    trust = SensorTrust(obstacle)
    stream = [true_report(obstacle, 0.1 * i) for i in range(1, 200)]
    assert feed(trust, stream) == []
    assert trust.trusted is stream[-1] and not trust.suspect(stream[-1].t_s)
    assert trust.trusted_report.s_s == pytest.approx(stream[-1].t_s, abs=0.05)
    assert dict(trust.implausible) == {}


def test_one_implausible_report_makes_it_suspect_and_trust_returns_after_suspect_s(obstacle):
    """A report 2 m off the path at t = 10 s: suspect at once, the estimate stays on the last
    trusted report (9.9 s) however good the reports after it, until SUSPECT_S without another
    implausible one; then trust resumes from the newest report."""
    trust = SensorTrust(obstacle)
    before = [true_report(obstacle, 0.1 * i) for i in range(1, 100)]
    feed(trust, before)
    spoof = true_report(obstacle, 10.0, off_m=2.0)
    after = [true_report(obstacle, 10.0 + 0.1 * i) for i in range(1, 150)]
    events = feed(trust, [spoof] + after)
    assert [(t, kind) for t, kind, _ in events] == [(10.0, "sensor_suspect"),
                                                   (pytest.approx(10.0 + SUSPECT_S, abs=0.11), "sensor_trusted")]
    assert "off_path" in events[0][2]
    assert dict(trust.implausible) == {"off_path": 1}
    # while suspect nothing moved the estimate
    check = SensorTrust(obstacle)
    feed(check, before)
    for m in [spoof] + [r for r in after if r.t_s < 10.0 + SUSPECT_S - 1e-9]:
        got, _ = check.update(m.t_s, [(m, m.t_s)])
        assert got is before[-1]
    assert trust.trusted is after[-1]


def test_two_streams_taking_turns_keep_it_suspect(obstacle):
    """A spoofer 3 s ahead on the path, interleaved with the true reports, once the sensor is
    suspect: each is plausible from the last trusted report (whose reach grows with time), but
    they contradict each other, so trust never returns while both go on."""
    trust = SensorTrust(obstacle)
    feed(trust, [true_report(obstacle, 0.1 * i) for i in range(1, 100)])
    feed(trust, [true_report(obstacle, 10.0, off_m=2.0)])
    mixed = []
    for i in range(1, 300):
        t = 10.0 + 0.1 * i
        mixed.append(true_report(obstacle, t, ahead_s=3.0 if i % 2 else 0.0))
    events = feed(trust, mixed)
    assert all(kind != "sensor_trusted" for _, kind, _ in events)
    assert trust.suspect(mixed[-1].t_s)
    assert trust.implausible["conflicting"] > 100
    assert trust.trusted.t_s == pytest.approx(9.9)


def plausible_spoof(ob, t_s: float, start_s: float = 10.0) -> Meas:
    """A spoofer with the mission's ICAO address from ``start_s`` on: the obstacle slowing at 90 %
    of its declared pace rate down to its slowest pace, every report within its bounds."""
    a, floor = 0.9 * ob.pace_ddot_max, 1.0 - ob.pace_dev_max
    dt = t_s - start_s
    t_floor = (1.0 - floor) / a
    if dt <= t_floor:
        pace, s = 1.0 - a * dt, start_s + dt - 0.5 * a * dt * dt
    else:
        pace, s = floor, start_s + t_floor - 0.5 * a * t_floor ** 2 + floor * (dt - t_floor)
    pos = ob.trajectory.position_enu_m(s)[0]
    return Meas(t_s, tuple(pos), tuple(pace * ob.trajectory.velocity_enu_mps(s)[0]))


def test_a_plausible_adsb_spoof_beside_the_real_transponder_keeps_the_sensor_suspect(obstacle):
    """Issue 24's attack: the right ICAO address and a track the declared obstacle could fly. With
    the real transponder still heard, the two tracks part (1.7 m after 20 s) and contradict each
    other: suspect at 11.2 s (a pace jump from one report to the next), never trusted again while
    both go on, the estimate kept on the truth."""
    trust = SensorTrust(obstacle)
    feed(trust, [true_report(obstacle, 0.1 * i) for i in range(1, 101)])
    both = []
    for i in range(1, 200):
        t = 10.0 + 0.1 * i
        both += [true_report(obstacle, t), plausible_spoof(obstacle, t)]
    events = feed(trust, both)
    assert [kind for _, kind, _ in events][:1] == ["sensor_suspect"]
    assert all(kind != "sensor_trusted" for _, kind, _ in events)
    first = events[0][0]
    assert first < 14.0  # as soon as the tracks are further apart than the sensor's tolerance allows
    assert trust.trusted.t_s <= first and abs(trust.trusted_report.s_s - trust.trusted.t_s) < 0.3


def test_a_plausible_adsb_spoof_alone_is_believed_within_the_declared_bounds(obstacle):
    """The accepted limit (docs/security.md): with the real transponder jammed, a spoof within the
    obstacle's declared pace bounds is indistinguishable from a slowing obstacle. What it can do is
    bounded by eq. 15: after 20 s the estimate is 3.76 virtual seconds (1.7 m) behind the truth, no
    more than the slowest the declared obstacle could have flown."""
    trust = SensorTrust(obstacle)
    feed(trust, [true_report(obstacle, 0.1 * i) for i in range(1, 101)])
    events = feed(trust, [plausible_spoof(obstacle, 10.0 + 0.1 * i) for i in range(1, 200)])
    assert events == []
    lag_s = trust.trusted.t_s - trust.trusted_report.s_s
    a, floor = obstacle.pace_ddot_max, 1.0 - obstacle.pace_dev_max
    t_floor = (1.0 - floor) / a
    worst = (t_floor - (t_floor - 0.5 * a * t_floor ** 2)) + (1.0 - floor) * (19.9 - t_floor)  # slowest reachable
    assert 3.0 < lag_s <= worst + 1e-6
