"""The lockstep clock (fleetlink/lockstep.py) over the in-memory link: grants, reports, counts,
members that stall, die and come back; and over real Zenoh, a barrier's order of messages."""

from __future__ import annotations

import json
import threading
import time

import pytest

from fleetlink.lockstep import LockstepClock, Owed, TickAuthority
from fleetlink.transport import MemoryBus, MemoryTransport
from fleetlink.wire import Keys

KEYS = Keys("pk", "ls")
DT = 0.02


def _participant(bus, name, k_end, log, *, work=None, stall_at=None, stall_s=0.0):
    clock = LockstepClock(MemoryTransport(bus), KEYS, name, DT, lost_s=10.0)

    def run():
        k = 0
        while k <= k_end:
            clock.sleep_until(k * DT)
            now_k = round(clock.now_s() / DT)
            if now_k > k:
                k = now_k  # missed ticks: jump, as a frozen process's tick loop does
            if stall_at is not None and k == stall_at:
                time.sleep(stall_s)
            log.append((name, k, dict(clock.counts())))
            if work is not None:
                work(clock, k)
            k += 1
        clock.finish(k_end)

    th = threading.Thread(target=run, daemon=True)
    return clock, th


@pytest.mark.timeout(60)
def test_every_tick_waits_for_every_member_and_carries_the_counts():
    bus = MemoryBus()
    auth = TickAuthority(MemoryTransport(bus), KEYS, DT, 20, ["a", "b"], step_timeout_s=5.0)
    log = []

    def send(clock, k):
        clock.sent.add("mav>v:companion", 2)

    _, ta = _participant(bus, "a", 20, log, work=send)
    _, tb = _participant(bus, "b", 20, log)
    ta.start(), tb.start()
    stats = auth.run()
    ta.join(5), tb.join(5)
    ticks = [k for _, k, _ in log]
    assert sorted(ticks) == sorted(list(range(21)) * 2)
    # no member ever ran ahead of the other by a tick: the order of the log is tick by tick
    assert all(a <= b for a, b in zip([k for _, k, _ in log][::2], [k for _, k, _ in log][1::2]))
    # what a sent during tick k-1 is in the grant of tick k
    assert all(c.get("mav>v:companion") == 2 for _, k, c in log if k >= 1)
    assert stats["misses"] == {} and stats["ticks"] == 21


@pytest.mark.timeout(60)
def test_a_member_slow_after_its_start_up_report_still_steps_tick_0():
    """Once every member has reported PRIME the authority grants tick 0 at once. A member whose
    thread is descheduled right after its own PRIME report (a loaded host) finds tick 0 already
    granted: it is still a member from the start, steps tick 0 and is counted, never taken for
    a restart joining the mission under way (which skipped tick 0: the ground station's record
    began at tick 1 in a run beside a pip install)."""
    from fleetlink.lockstep import PRIME

    bus = MemoryBus()
    auth = TickAuthority(MemoryTransport(bus), KEYS, DT, 5, ["a", "b"], step_timeout_s=5.0)
    log = []
    slow, tb = _participant(bus, "b", 5, log)
    _, ta = _participant(bus, "a", 5, log)
    report = slow.report

    def descheduled(k):
        report(k)
        if k == PRIME:  # b resumes only once tick 0 is out, whichever of a and b reported last
            deadline = time.monotonic() + 5.0
            while slow.granted_k != 0 and time.monotonic() < deadline:
                time.sleep(0.001)

    slow.report = descheduled
    ta.start(), tb.start()
    stats = auth.run()
    ta.join(5), tb.join(5)
    assert [k for name, k, _ in log if name == "b"] == list(range(6))
    assert slow.counted and stats["misses"] == {}


@pytest.mark.timeout(60)
def test_a_member_that_stalls_misses_ticks_and_is_waited_for_again_once_back():
    bus = MemoryBus()
    auth = TickAuthority(MemoryTransport(bus), KEYS, DT, 60, ["a", "b"], step_timeout_s=0.2)
    log = []
    _, ta = _participant(bus, "a", 60, log)
    _, tb = _participant(bus, "b", 60, log, stall_at=10, stall_s=1.0)
    ta.start(), tb.start()
    stats = auth.run()
    ta.join(5), tb.join(5)
    b_ticks = [k for n, k, _ in log if n == "b"]
    assert stats["misses"] == {"b": 1}  # one timeout, then the clock went on without it
    assert b_ticks[-1] == 60 and len(b_ticks) < 61  # it skipped the ticks it slept through
    assert [k for n, k, _ in log if n == "a"] == list(range(61))


@pytest.mark.timeout(60)
def test_a_member_that_leaves_is_not_waited_for():
    bus = MemoryBus()
    auth = TickAuthority(MemoryTransport(bus), KEYS, DT, 30, ["a", "b"], step_timeout_s=30.0)
    log = []
    _, ta = _participant(bus, "a", 30, log)
    cb = LockstepClock(MemoryTransport(bus), KEYS, "b", DT)

    def b_run():
        for k in range(5):
            cb.sleep_until(k * DT)
        cb.close()  # gone: its liveliness token with it

    tb = threading.Thread(target=b_run, daemon=True)
    ta.start(), tb.start()
    start = time.monotonic()
    stats = auth.run()
    assert time.monotonic() - start < 10.0  # never waited the 30 s timeout for it
    assert stats["misses"] == {}
    ta.join(5), tb.join(5)


def test_a_link_takes_exactly_what_it_is_owed():
    box = {"n": 0}
    read = []

    def take(n):
        got = box["n"] if n is None else min(n, box["n"])
        box["n"] -= got
        read.append(got)
        return got

    link = Owed("mav>1:companion", take)
    box["n"] = 4  # left from before the mission: the drain tick reads them
    assert link.drain() == 4 and box["n"] == 0 and link.owed == 0
    box["n"] = 5
    link.settle({"mav>1:companion": 3}, time.monotonic() + 1.0)
    assert box["n"] == 2  # the rest is the next tick's
    link.settle({"mav>1:companion": 2, "other": 9}, time.monotonic() + 1.0)
    assert box["n"] == 0
    link.settle({"mav>1:companion": 2}, time.monotonic() + 0.05)  # never sent: said, not waited for ever
    assert link.short == 2 and link.owed == 0


# --- whole lockstep runs -------------------------------------------------------------------------

def _hogs(n: int, seconds: float) -> list:
    """``n`` CPU-bound processes, each ending by itself after ``seconds`` (and stopped by PID before)."""
    import subprocess
    import sys

    code = f"import time\nend = time.monotonic() + {seconds}\nwhile time.monotonic() < end:\n    pass\n"
    return [subprocess.Popen([sys.executable, "-c", code]) for _ in range(n)]


def _stop(procs) -> None:
    for p in procs:
        if p.poll() is None:
            p.kill()
        p.wait(timeout=10)


def _idle_then_beside_hogs(launch, mission, tmp_path) -> tuple[dict, dict]:
    """``mission`` flown as it comes (``first``), then beside six CPU-bound processes (``busy``)."""
    first = launch(mission, tmp_path / "first", report=False).run()
    hogs = _hogs(6, 600.0)
    try:
        busy = launch(mission, tmp_path / "busy", report=False).run()
    finally:
        _stop(hogs)
    return first, busy


def _same_run(a: dict, b: dict) -> list:
    """Where two summaries of lockstep runs differ, but for the one figure that is real time by
    nature: the wall time the ticks took."""
    def flown(s):
        return {**s, "lockstep": {k: v for k, v in (s.get("lockstep") or {}).items() if k != "wall_s"}}

    fa, fb = flown(a), flown(b)
    return [k for k in set(fa) | set(fb) if fa.get(k) != fb.get(k)]


@pytest.mark.zenoh
@pytest.mark.mavlink
@pytest.mark.slow
@pytest.mark.timeout(900)
def test_a_lockstep_run_is_the_same_run_beside_six_cpu_hogs(tmp_path, mission_72_data):
    """The default mission as the demo flies it (MAVLink rovers, ADS-B sensing, mutual TLS, signed
    MAVLink), once as it comes and once beside six CPU-bound processes on the same two cores:
    the same records, cell for cell, and the same summary."""
    from coordination.mission import mission_from_dict
    from pacekeeper.deploy.launcher import Launch

    # the first 40 s: the approach and the avoidance (a lockstep run is the same run at any length)
    mission = mission_from_dict({**mission_72_data, "duration_s": 40.0})
    first, busy = _idle_then_beside_hogs(Launch, mission, tmp_path)
    assert first["clock"] == busy["clock"] == "lockstep"
    assert first["collision_free"] and first["record"]["complete"] and first["failed_processes"] == []
    assert (tmp_path / "first" / "timeseries.csv").read_bytes() == (tmp_path / "busy" / "timeseries.csv").read_bytes()
    assert _same_run(first, busy) == []
    for run in ("first", "busy"):
        stats = json.loads((tmp_path / run / "parts" / "lockstep.json").read_text())
        assert stats["done"] and stats["misses"] == {}, stats


def _held_mission(data: dict):
    """Paper 7.2 without avoidance, moved on 30 s (the robots' phases, the obstacle's start, its
    slowed pace from the start), 14 s long: the obstacle meets robot1 at about 8 s and the
    ground station's safe state, deciding on the vehicles' MAVLink telemetry, holds it."""
    from coordination.mission import mission_from_dict

    data = {**data, "duration_s": 14.0, "avoidance": {**data["avoidance"], "enabled": False}}
    data["vehicles"] = [dict(v) for v in data["vehicles"]]
    for v in data["vehicles"][1:]:
        v["trajectory"] = {**v["trajectory"], "phase_rad": v["trajectory"]["phase_rad"] + 0.15 * 30.0}
    line = data["obstacle"]["trajectory"]
    start = [x + v * 27.8 for x, v in zip(line["start_m"], line["velocity_mps"])]
    data["obstacle"] = {**data["obstacle"], "trajectory": {**line, "start_m": start},
                        "pace_profile": [{"t_s": 0, "pace": 0.85}]}
    return mission_from_dict(data)


@pytest.mark.zenoh
@pytest.mark.mavlink
@pytest.mark.slow
@pytest.mark.timeout(600)
def test_a_lockstep_run_where_the_safe_state_acts_is_the_same_beside_six_cpu_hogs(tmp_path, mission_72_data):
    """A run whose ground station holds a vehicle on its MAVLink telemetry: the same records
    idle and beside six CPU hogs. It was not (one run in three): the station asked for its
    position stream in real time, and a request that came after the vehicles froze for the
    start set the stream's phase, so the hold came a tick later (0.337 m against 0.340 m)."""
    from pacekeeper.deploy.launcher import Launch

    mission = _held_mission(mission_72_data)
    first, busy = _idle_then_beside_hogs(Launch, mission, tmp_path)
    assert first["safe_state"]["engagements"] >= 1 and first["safe_state"]["held_ticks"]["robot1"] > 0
    assert (tmp_path / "first" / "timeseries.csv").read_bytes() == (tmp_path / "busy" / "timeseries.csv").read_bytes()
    assert _same_run(first, busy) == []


@pytest.mark.zenoh
@pytest.mark.slow
@pytest.mark.timeout(600)
def test_a_lockstep_run_is_the_simulator_to_the_bit(tmp_path, mission_72_data):
    """Paper 7.2 as processes over Zenoh (the agents moving their own vehicle models, the obstacle
    on its Zenoh sensor key): every gamma of every tick is the simulator's (stated tolerance
    1e-6 s; measured: equal), and so is the summary's verdict."""
    import csv

    from coordination.mission import mission_from_dict
    from pacekeeper.deploy.launcher import Launch
    from sim.simulator import Options, simulate

    mission = mission_from_dict(mission_72_data)
    net = Launch(mission, tmp_path / "net", mavlink=False, report=False).run()
    # without the vehicles' telemetry (mavlink=False) the station has no safe state: nor has the simulator
    sim = simulate(mission, Options(baseline=False, safe_state=False))

    def gammas(rows):
        return {(round(float(r["t_s"]), 6), r["vehicle"]): float(r["gamma"]) for r in rows if r["gamma"]}

    with (tmp_path / "net" / "timeseries.csv").open() as fh:
        got = gammas(csv.DictReader(fh))
    rec = sim.record
    want = {(round(float(t), 6), vid): float(rec.gamma[i, j]) for i, t in enumerate(rec.t_s)
            for j, vid in enumerate(sim.ids)}
    assert set(got) == set(want)
    worst = max(abs(got[k] - want[k]) for k in want)
    assert worst <= 1e-6, worst
    assert net["min_obstacle_distance_m"] == pytest.approx(sim.summary["min_obstacle_distance_m"], abs=1e-6)
    assert net["collision_free"] == sim.summary["collision_free"]
