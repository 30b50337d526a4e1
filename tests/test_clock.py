"""Clocks across machines (issue: agents on separate computers): the clock faults, the NTP-like
offset estimate and its filter, the exchange over a link, mission time on the corrected clock,
and an agent that cannot vouch for its clock."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from fleetlink import clock as fc
from fleetlink import wire
from fleetlink.runtime import MissionClock
from fleetlink.transport import MemoryBus, MemoryTransport

KEYS = wire.Keys("pk", "clock-test")


@pytest.mark.parametrize("spec,offset,drift", [
    ("clock:robot1+0.5s", 0.5, 0.0), ("clock:robot2-300ms", -0.3, 0.0), ("clock:robot3@200ppm", 0.0, 200.0),
    ("clock:r4+1.5s@-50ppm", 1.5, -50.0)])
def test_clock_faults_parse_and_print_back(spec, offset, drift):
    f = fc.ClockFault.parse(spec)
    assert (f.offset_s, f.drift_ppm) == (pytest.approx(offset), pytest.approx(drift))
    assert fc.ClockFault.parse(f.spec()) == f


@pytest.mark.parametrize("spec", ["clock:robot1", "clock:+0.5s", "clock:robot1+0.5", "clock:robot1@200", "kill:robot1@3",
                                  "clock:robot1+7200s"])
def test_bad_clock_faults_say_what_is_expected(spec):
    with pytest.raises(fc.ClockError):
        fc.ClockFault.parse(spec)


def test_a_faulty_clock_is_off_and_drifts_by_what_it_says():
    now = {"t": 1000.0}
    faulty = fc.ClockFault("a", 0.5, 200.0).apply(lambda: now["t"])
    assert faulty() == pytest.approx(1000.5)
    now["t"] += 100.0
    assert faulty() == pytest.approx(1100.5 + 0.02)  # 200 ppm of 100 s
    assert faulty.true_offset_s() == pytest.approx(-0.52)


def _sample(offset, t_client, out_s, back_s, turn_s=1e-4):
    """One exchange with a server ``offset`` ahead: ``out_s`` and ``back_s`` on the wire."""
    t1 = t_client
    t2 = t1 + offset + out_s
    t3 = t2 + turn_s
    t4 = t3 - offset + back_s
    return fc.ClockSample(t1, t2, t3, t4)


def test_the_estimate_is_exact_on_a_symmetric_path_and_within_half_the_delay_otherwise():
    est = fc.OffsetEstimate()
    est.add(_sample(-0.3, 10.0, 0.002, 0.002))
    assert est.offset_s() == pytest.approx(-0.3, abs=1e-12)
    est = fc.OffsetEstimate()
    s = _sample(-0.3, 10.0, 0.009, 0.001)  # all the asymmetry on the way out
    est.add(s)
    assert abs(est.offset_s() + 0.3) <= 0.5 * s.delay_s + 1e-12
    assert est.uncertainty_s(s.t4) == pytest.approx(0.5 * s.delay_s)


def test_the_filter_keeps_the_least_delayed_sample_and_drops_impossible_ones():
    est = fc.OffsetEstimate()
    rng = np.random.default_rng(1)
    for i in range(8):
        est.add(_sample(0.5, 10.0 + i, *(rng.uniform(0.0, 0.05, 2) if i != 5 else (0.0005, 0.0005))))
    assert est.offset_s() == pytest.approx(0.5, abs=1e-9)  # sample 5, the one with no asymmetry to speak of
    assert not est.add(fc.ClockSample(20.0, 1.0, 0.5, 21.0))  # replied before it was asked
    assert not est.add(fc.ClockSample(20.0, math.nan, 1.0, 21.0))
    assert est.rejected == 2 and est.accepted == 8


def test_a_drifting_clock_is_followed_within_a_fraction_of_a_millisecond():
    """200 ppm over 80 s is 16 ms: the filter carries the best sample on by the measured drift."""
    est = fc.OffsetEstimate()
    for i in range(200):
        t = 1000.0 + 0.5 * i
        est.add(_sample(-200e-6 * (t - 1000.0), t, 0.0005, 0.0007))
    now = 1000.0 + 0.5 * 199 + 0.3
    assert est.drift() * 1e6 == pytest.approx(-200, rel=0.02)
    assert est.offset_s(now) == pytest.approx(-200e-6 * (now - 1000.0), abs=2e-4)


def test_mission_time_on_a_corrected_clock_is_the_reference_mission_time():
    now = {"t": 5000.0}
    ref = lambda: now["t"]  # noqa: E731
    own = fc.ClockFault("a", 0.5, 0.0).apply(ref)
    slept = []

    def sleep(s):
        slept.append(s)
        now["t"] += s

    clock = MissionClock(5010.0, 4.0, monotonic=own, sleep=sleep, offset=lambda: -0.5)
    reference = MissionClock(5010.0, 4.0, monotonic=ref)
    assert clock.now_s() == pytest.approx(reference.now_s())
    assert clock.sleep_until(0.0) == pytest.approx(0.0, abs=1e-9)
    assert now["t"] == pytest.approx(5010.0)  # woke at the reference's epoch, not half a second off


@pytest.mark.timeout(30)
def test_the_exchange_over_a_link_finds_an_injected_offset():
    bus = MemoryBus()
    gs_side, agent_side = MemoryTransport(bus), MemoryTransport(bus)
    server = fc.ClockServer(gs_side, KEYS, time.monotonic)
    own = fc.ClockFault("robot1", 0.5, 0.0).apply(time.monotonic)
    sync = fc.ClockSync(agent_side, KEYS, "robot1", own, period_s=0.05)
    try:
        sync.wait_ready(5.0)
        time.sleep(0.3)
        assert sync.offset_s() == pytest.approx(-0.5, abs=1e-3)
        assert sync.uncertainty_s() < 1e-3
        assert server.served["robot1"] >= fc.SYNC_FIRST_SAMPLES
    finally:
        sync.close()
        server.close()


@pytest.mark.timeout(30)
def test_no_ground_station_means_no_start_and_says_why():
    sync = fc.ClockSync(MemoryTransport(MemoryBus()), KEYS, "robot1", time.monotonic)
    try:
        with pytest.raises(fc.ClockError, match="ground station"):
            sync.wait_ready(0.5)
    finally:
        sync.close()


def test_clock_messages_out_of_range_or_nan_are_refused():
    ok = wire.encode_clock_reply(wire.ClockReplyMsg(3, 1.7e9, 1.7e9 + 1, 1.7e9 + 1.001))
    assert wire.decode_clock_reply(ok).seq == 3
    for bad in (wire.encode_clock_reply(wire.ClockReplyMsg(3, math.nan, 1.0, 1.0)),
                wire.encode_clock_request(wire.ClockRequestMsg(1, -5.0)),
                wire.encode_clock_request(wire.ClockRequestMsg(1, 1e12)), b"\x93garbage"):
        with pytest.raises(wire.WireError):
            (wire.decode_clock_reply if b"clock_rep" in bad else wire.decode_clock_request)(bad)


def test_a_reply_that_is_not_ours_moves_nothing():
    bus = MemoryBus()
    gs_side, agent_side = MemoryTransport(bus), MemoryTransport(bus)
    sync = fc.ClockSync(agent_side, KEYS, "robot1", time.monotonic, period_s=10.0)
    try:
        gs_side.publish(KEYS.clock_reply("robot1"), wire.encode_clock_reply(wire.ClockReplyMsg(999, 1.0, 2.0, 2.0)))
        gs_side.publish(KEYS.clock_reply("robot1"), b"\x00" * 40)
        assert sync.estimate.accepted == 0 and sync.estimate.rejected == 2
    finally:
        sync.close()


class _Unsure:
    """A clock exchange that cannot vouch for its offset."""

    def uncertainty_s(self):
        return 0.2

    def report(self):
        return {"offset_s": 0.0, "uncertainty_s": 0.2}


def test_an_agent_unsure_of_its_clock_holds_and_publishes_nothing():
    from agent.process import AgentHost
    from coordination.mission import mission_from_dict

    from .conftest import minimal_mission

    mission = mission_from_dict(minimal_mission())
    bus = MemoryBus()
    seen = []
    listener = MemoryTransport(bus)
    listener.subscribe(wire.Keys("pk", mission.name).state("b"), lambda k, p: seen.append(p))
    clock = MissionClock(0.0, 1.0, monotonic=lambda: 1.0)
    host = AgentHost(mission, ["b"], MemoryTransport(bus), wire.Keys("pk", mission.name), clock, None,
                     clock_sync=_Unsure())
    host.step(50, 1.0)
    assert host.cores["b"].holding and not seen and host.clock_stale_ticks == 1
    host.clock_sync = None  # sure again: it flies and says so
    host.step(51, 1.02)
    assert seen
    host.close()


def test_the_drift_is_not_pulled_by_a_loaded_hosts_slow_asymmetric_samples():
    """A clock 200 ppm slow, sampled every 1.25 s over 20 s (the networked run's window); in
    the second half of the window the host is loaded and every other reply comes 8 ms late on
    the way back only. A least-squares slope over all of them reads far off (the networked test
    saw +118 ppm); the fit on the least delayed half stays within 20 ppm."""
    est = fc.OffsetEstimate()
    truth = -200e-6
    for i in range(16):
        t = 1000.0 + 1.25 * i
        back = 0.008 if (i >= 8 and i % 2) else 0.0004
        est.add(_sample(truth * (t - 1000.0), t, 0.0004, back))
    t = np.array([x.t4 for x in est.samples])
    y = np.array([x.offset_s for x in est.samples])
    lsq = np.polyfit(t - t.mean(), y, 1)[0]
    assert abs(lsq - truth) > 100e-6  # what the plain fit made of it
    assert est.drift() == pytest.approx(truth, abs=20e-6)


def test_the_drift_is_fitted_on_a_long_baseline_of_each_stretchs_best_sample():
    """A clock 200 ppm slow, sampled every 0.5 s over 40 s (the networked test) on a host so
    loaded that every sample but one in eight has up to 3 ms of one-way asymmetry: on the
    16-sample window (8 s) that is up to 375 ppm of slope; on the least delayed sample of each
    4 s over the whole 40 s, within 25 ppm."""
    rng = np.random.default_rng(7)
    est = fc.OffsetEstimate()
    truth = -200e-6
    for i in range(80):
        t = 1000.0 + 0.5 * i
        back = 0.0004 if i % 8 == 0 else 0.0004 + rng.uniform(0.0, 0.003)
        est.add(_sample(truth * (t - 1000.0), t, 0.0004, back))
    assert len(est.minima) == 10
    assert est.drift() == pytest.approx(truth, abs=25e-6)
