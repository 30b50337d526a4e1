"""The agent's flight state machine on an injected clock, against scripted autopilot replies
(refusals, a slow EKF, a pilot taking over, a vehicle already flying), and the same logic
against the simulated ArduCopter over real MAVLink, which must catch an agent that streams
targets before its take-off is done."""

from __future__ import annotations

import math
import time
from contextlib import closing

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agent.flight import Flight, VehicleError, VehicleState
from mavlinkio.connection import LinkUrlError, parse_link_url

pytestmark = pytest.mark.timeout(60)

ACC, FAILED, TEMP = mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_FAILED, mavlink.MAV_RESULT_TEMPORARILY_REJECTED
GUIDED = 4


class Clock:
    def __init__(self):
        self.t = 0.0

    def monotonic(self):
        return self.t

    def sleep(self, s):
        self.t += max(s, 1e-3)


class ScriptedCopter:
    """An ArduCopter as the flight logic sees it: a state, commands answered by a script."""

    def __init__(self, clock, *, ekf_at_s=0.0, arm_refusals=0, armed=False, alt_m=0.0, mode=0, px4=False):
        self.clock = clock
        self.state = VehicleState(sysid=1, mav_type=mavlink.MAV_TYPE_QUADROTOR,
                                  autopilot=mavlink.MAV_AUTOPILOT_PX4 if px4 else mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                  armed=armed, custom_mode=mode)
        self.ekf_at_s, self.arm_refusals = ekf_at_s, arm_refusals
        self.alt_m, self.climb_to = alt_m, None
        self.commands, self.targets = [], []  # (t, cmd, params), (t, pos)

    def poll(self):
        st, t = self.state, self.clock.t
        st.heartbeat_s = t
        if self.climb_to is not None:
            self.alt_m = min(self.climb_to, self.alt_m + 0.05)  # 0.5 m/s at 10 polls a second
        if t >= self.ekf_at_s:
            st.gps_fix_type, st.ekf_flags = 3, mavlink.EKF_POS_HORIZ_ABS
            st.pos_enu_m, st.vel_enu_mps, st.position_s = np.array([0.0, 0.0, self.alt_m]), np.zeros(3), t
        else:
            st.gps_fix_type, st.ekf_flags = 1, 0
        st.landed_state = (mavlink.MAV_LANDED_STATE_IN_AIR if self.alt_m > 0.2 else mavlink.MAV_LANDED_STATE_ON_GROUND)

    def command(self, cmd, *p, timeout_s=3.0):
        self.commands.append((self.clock.t, cmd, p))
        st = self.state
        if cmd == mavlink.MAV_CMD_DO_SET_MODE:
            st.custom_mode = int(p[1]) if not st.px4 else (int(p[1]) << 16)
            return ACC
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if self.clock.t < self.ekf_at_s or self.arm_refusals > 0:
                self.arm_refusals -= 1
                st.texts.append("PreArm: EKF3 waiting for GPS")
                return FAILED
            st.armed = True
            return ACC
        if cmd == mavlink.MAV_CMD_NAV_TAKEOFF:
            if not st.armed or self.alt_m > 0.2:
                return FAILED
            self.climb_to = p[6]
            return ACC
        return mavlink.MAV_RESULT_UNSUPPORTED

    def send_target(self, pos, vel):
        self.targets.append((self.clock.t, np.array(pos)))
        if self.state.px4 and self.state.armed:  # PX4 OFFBOARD flies a target even on the ground
            self.climb_to = float(pos[2])

    def cmds(self, cmd):
        return [c for c in self.commands if c[1] == cmd]


def test_waits_for_the_ekf_and_retries_refused_arming():
    clock = Clock()
    cop = ScriptedCopter(clock, ekf_at_s=5.0, arm_refusals=3)
    f = Flight(cop, monotonic=clock.monotonic, sleep=clock.sleep)
    f.prepare((0, 0, 2.0), 2.0)
    arms = cop.cmds(mavlink.MAV_CMD_COMPONENT_ARM_DISARM)
    assert arms[0][0] >= 5.0  # nothing was tried before a usable position
    assert len(arms) == 4 and f.refusals == {"arming: failed": 3}  # refused three times, retried, armed
    assert cop.state.armed and f.in_control and cop.alt_m >= 1.9


def test_no_target_before_the_climb_is_done():
    clock = Clock()
    cop = ScriptedCopter(clock)
    f = Flight(cop, monotonic=clock.monotonic, sleep=clock.sleep)
    f.prepare((0, 0, 3.0), 3.0)
    t_takeoff = cop.cmds(mavlink.MAV_CMD_NAV_TAKEOFF)[0][0]
    assert cop.cmds(mavlink.MAV_CMD_NAV_TAKEOFF)[0][2][6] == 3.0
    assert not [t for t, _ in cop.targets if t >= t_takeoff]  # ArduCopter: none during the take-off
    assert cop.alt_m >= 2.85 and clock.t - t_takeoff >= 5.0  # it waited for the altitude (0.5 m/s)


def test_joins_a_vehicle_already_flying_without_arming_or_taking_off():
    clock = Clock()
    cop = ScriptedCopter(clock, armed=True, alt_m=3.0, mode=5)  # LOITER, flying: an agent restarted
    f = Flight(cop, monotonic=clock.monotonic, sleep=clock.sleep)
    f.prepare((0, 0, 3.0), 3.0)
    assert f.joined_in_flight and f.in_control and cop.state.custom_mode == GUIDED
    assert not cop.cmds(mavlink.MAV_CMD_COMPONENT_ARM_DISARM) and not cop.cmds(mavlink.MAV_CMD_NAV_TAKEOFF)


def test_a_pilot_who_takes_over_is_not_fought():
    clock = Clock()
    cop = ScriptedCopter(clock)
    f = Flight(cop, monotonic=clock.monotonic, sleep=clock.sleep)
    f.prepare((0, 0, 1.0), 1.0)
    for _ in range(20):  # streaming targets at 20 Hz
        f.target((0, 0, 1.0), (0, 0, 0))
        clock.sleep(0.05)
        cop.poll()
        f.watch()
    n_cmds = len(cop.commands)
    cop.state.custom_mode = 5  # the pilot switches to LOITER while the agent streams
    cop.poll()
    f.watch()
    assert f.phase == "yielded" and f.yields == 1 and not f.in_control
    for _ in range(40):
        clock.sleep(0.05)
        cop.poll()
        f.watch()
    assert len(cop.commands) == n_cmds  # the agent did not ask for its mode back
    cop.state.custom_mode = GUIDED  # the pilot hands it back
    f.watch()
    assert f.phase == "ready" and f.regained == 1
    assert [e["event"] for e in f.events] == ["yielded", "control back"]


def test_after_its_own_silence_the_agent_asks_for_its_mode_again():
    """A PX4 failsafe (offboard lost while the agent was frozen) is not a pilot: ask again."""
    clock = Clock()
    cop = ScriptedCopter(clock, px4=True)
    f = Flight(cop, monotonic=clock.monotonic, sleep=clock.sleep)
    f.prepare((0, 0, 1.0), 1.0)
    assert cop.state.custom_mode == 6 << 16
    clock.sleep(3.0)  # frozen: no targets for 3 s
    cop.state.custom_mode = (4 << 16) | (3 << 24)  # the autopilot went to Hold
    f.target((0, 0, 1.0), (0, 0, 0))  # the agent's first target after the freeze
    f.watch()
    assert f.phase == "ready" and f.reguides == 1 and cop.state.custom_mode == 6 << 16


def test_gives_up_with_the_last_reason_after_the_timeout():
    clock = Clock()
    cop = ScriptedCopter(clock, ekf_at_s=math.inf)
    f = Flight(cop, monotonic=clock.monotonic, sleep=clock.sleep)
    with pytest.raises(VehicleError, match="no 3D GPS fix"):
        f.prepare((0, 0, 1.0), 1.0, timeout_s=10.0)


@pytest.mark.parametrize("text,kind,where", [
    ("tcp:127.0.0.1:5760", "tcp", ("127.0.0.1", 5760)), ("udpin:0.0.0.0:14550", "udpin", ("0.0.0.0", 14550)),
    ("udp:127.0.0.1:14550", "udpin", ("127.0.0.1", 14550)), ("udpout:10.0.0.2:14550", "udpout", ("10.0.0.2", 14550)),
    ("127.0.0.1:14560", "udpout", ("127.0.0.1", 14560)), ("tcpin:0.0.0.0:5760", "tcpin", ("0.0.0.0", 5760)),
])
def test_connection_strings_as_mavlink_tools_write_them(text, kind, where):
    u = parse_link_url(text)
    assert (u.kind, (u.host, u.port)) == (kind, where)


def test_serial_and_bad_connection_strings():
    u = parse_link_url("/dev/ttyUSB0,57600")
    assert (u.kind, u.device, u.baud) == ("serial", "/dev/ttyUSB0", 57600)
    assert parse_link_url("/dev/ttyACM0").baud == 57600
    for bad in ("", "tcp:host", "tcp:host:port", "udpin:h:70000", "/dev/ttyUSB0,fast", "justaname"):
        with pytest.raises(LinkUrlError):
            parse_link_url(bad)


# --- against the simulated autopilot, over real MAVLink ------------------------------------


def _copter(**kw):
    from world.vehicle import Autopilot, Limits, VehicleServer

    ap = Autopilot(7, "multirotor", Limits(2.0, 2.0, 2.84), 47.0, 8.0, 400.0, **kw)
    return ap, VehicleServer(ap, 0, 0, tcp_port=0, speedup=2.0).start()


@pytest.mark.mavlink
def test_the_agent_takes_off_a_simulated_arducopter_over_tcp():
    from agent.vehicle_client import VehicleClient

    ap, srv = _copter(ekf_init_s=3.0)  # arming refused until its EKF has a position
    with srv, closing(VehicleClient(f"tcp:127.0.0.1:{srv.tcp_port}")) as client:
        client.connect()
        client.prepare((0.0, 0.0, 2.0), 2.0, timeout_s=30.0)
        assert ap.armed and ap.mode == "GUIDED" and -ap.dyn.pos[2] >= 1.8
        for _ in range(40):
            client.send_setpoint((1.0, 0.0, 2.0), (0.0, 0.0, 0.0))
            client.poll()
            time.sleep(0.05)
        assert ap.dyn.pos[1] > 0.5 and ap.counters.ignored_setpoint == 0  # east 1 m: NED y


@pytest.mark.mavlink
def test_the_simulated_arducopter_catches_targets_streamed_during_the_take_off():
    """The mistake the first release made against a real ArduCopter: targets right after
    NAV_TAKEOFF end the take-off on the ground; the copter never leaves it and disarms."""
    from mavlinkio.peer import MavPeer

    ap, srv = _copter()
    ap.params["DISARM_DELAY"].value = 2.0
    with srv, MavPeer("127.0.0.1", srv.port) as p:
        for cmd, *params in ((mavlink.MAV_CMD_DO_SET_MODE, 1, GUIDED), (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1),
                             (mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 2.0)):
            deadline = time.monotonic() + 5
            while True:
                ack = p.command(7, cmd, *params, timeout_s=1.0)
                if ack is not None and ack.result == ACC or time.monotonic() > deadline:
                    break
                time.sleep(0.5)  # its EKF coming up
            assert ack is not None and ack.result == ACC
        end = time.monotonic() + 3.0
        while time.monotonic() < end:  # at once, as the naive agent did
            p.send(p.mav.set_position_target_local_ned_encode(0, 7, 1, mavlink.MAV_FRAME_LOCAL_NED, 0b110111000000,
                                                              0, 0, -2.0, 0, 0, 0, 0, 0, 0, 0, 0))
            time.sleep(0.05)
        assert -ap.dyn.pos[2] < 0.2 and not ap.armed  # on the ground, disarmed
        assert ap.counters.ignored_setpoint > 0


@pytest.mark.mavlink
def test_a_restarted_agent_joins_the_flying_copter():
    from agent.vehicle_client import VehicleClient

    ap, srv = _copter(ekf_init_s=0.0)
    with srv:
        with closing(VehicleClient("127.0.0.1", srv.port)) as first:
            first.connect()
            first.prepare((0.0, 0.0, 1.5), 1.5, timeout_s=30.0)
        ap.enter("LOITER")  # its agent died; someone parked it in LOITER
        with closing(VehicleClient(f"tcp:127.0.0.1:{srv.tcp_port}")) as second:
            second.connect()
            second.prepare((0.0, 0.0, 1.5), 1.5, timeout_s=30.0)
            assert second.flight.joined_in_flight and ap.mode == "GUIDED" and ap.armed and -ap.dyn.pos[2] > 1.2


@pytest.mark.mavlink
@pytest.mark.timeout(240)
def test_run_flies_an_external_autopilot_over_tcp(tmp_path):
    """``run --vehicle b=tcp:...``: the launcher spawns no vehicle for b, its agent flies the
    autopilot it is given (here the project's own vehicle, listening on TCP as SITL does)."""
    import subprocess
    import sys

    import yaml

    from coordination.mission import mission_from_dict
    from pacekeeper.deploy.launcher import Launch, free_port

    from .conftest import minimal_mission

    data = minimal_mission(duration_s=12)
    for v in data["vehicles"]:
        v["trajectory"]["center_m"] = [0.0, 0.0, 1.0]  # copters: flown in the air
    mission = mission_from_dict(data)
    path = tmp_path / "m.yaml"
    path.write_text(yaml.safe_dump(data))
    tcp = free_port()
    # real time at speed-up 1, as a real autopilot is flown: at 4, beside six CPU hogs, an agent
    # lost a tick of its record and the run was rightly incomplete (not collision-free)
    ext = subprocess.Popen([sys.executable, "-m", "pacekeeper.cli", "vehicle", "--mission", str(path), "--id", "b",
                            "--port", str(free_port()), "--gcs-port", str(free_port()), "--tcp-port", str(tcp),
                            "--speedup", "1"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        summary = Launch(mission, tmp_path / "run", speedup=1.0, insecure=True,
                         external_vehicles={"b": f"tcp:127.0.0.1:{tcp}"}, report=False).run()
    finally:
        ext.terminate()
        ext.wait(timeout=10)
    assert not summary.get("failed_processes"), summary
    assert summary["record"]["truth"] == {"a": "vehicle", "b": "agent"}  # b's truth: what its autopilot reported
    assert summary["tracking_error_m"]["b"]["mean"] < 0.3  # it took off and flew its path
    assert not (tmp_path / "run" / "logs" / "vehicle-b.log").exists()  # nothing spawned for b
    # an insecure run says so where its user reads: the summary, its text, report.html's
    from pacekeeper.report.output import format_summary

    assert summary["insecure"] is True and "INSECURE (--insecure)" in format_summary(summary)
    assert summary["collision_free"], (summary["record"], summary["min_separation_m"])
