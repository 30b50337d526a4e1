"""The MAVLink vehicle over real UDP sockets, driven with pymavlink."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from mavlinkio.peer import MavPeer
from world.vehicle import Autopilot, Limits, VehicleServer, mavlink

pytestmark = [pytest.mark.mavlink, pytest.mark.timeout(60)]

SYS = 3
GUIDED_COPTER, GUIDED_ROVER = 4, 15
CUSTOM = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
POS_ONLY = 0b110111111000
VEL_ONLY = 0b110111000111
POS_VEL = 0b110111000000


class Running:
    def __init__(self, model="multirotor", signing_key=None, timeout_s=1.0, speedup=1.0):
        self.ap = Autopilot(SYS, model, Limits(2.0, 2.0, 2.84), 47.397742, 8.545594, 488.0,
                            setpoint_timeout_s=timeout_s)
        self.srv = VehicleServer(self.ap, 0, 0, signing_key=signing_key, speedup=speedup).start()

    def peer(self, gcs=False, **kw) -> MavPeer:
        p = MavPeer("127.0.0.1", self.srv.gcs_port if gcs else self.srv.port, **kw)
        p.send(p.mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0))
        return p

    def close(self):
        self.srv.stop()
        self.srv.close()


@pytest.fixture
def vehicle():
    v = Running()
    yield v
    v.close()


@pytest.fixture
def rover():
    v = Running("ground")
    yield v
    v.close()


def guided_armed(p, take_off=True):
    assert p.command(SYS, mavlink.MAV_CMD_DO_SET_MODE, CUSTOM, GUIDED_COPTER).result == mavlink.MAV_RESULT_ACCEPTED
    assert p.command(SYS, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mavlink.MAV_RESULT_ACCEPTED
    if take_off:
        assert p.command(SYS, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.0).result == mavlink.MAV_RESULT_ACCEPTED
        # ArduCopter: a target before the copter is off the ground ends the take-off there
        assert p.wait_for("LOCAL_POSITION_NED", 5.0, lambda m: m.z < -0.75) is not None


def stream_setpoints(p, seconds, mask, pos=(0, 0, 0), vel=(0, 0, 0), acc=(0, 0, 0), frame=mavlink.MAV_FRAME_LOCAL_NED,
                     target=SYS, rate_hz=20):
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        p.send(p.mav.set_position_target_local_ned_encode(0, target, 1, frame, mask, *pos, *vel, *acc, 0, 0))
        time.sleep(1 / rate_hz)


def test_heartbeat_is_honest():
    # a setpoint timeout longer than the 1 Hz heartbeat: this test reads GUIDED, not the failsafe
    vehicle = Running(timeout_s=5.0)
    try:
        with vehicle.peer() as p:
            hb = p.wait_for("HEARTBEAT")
            assert hb.get_srcSystem() == SYS and hb.get_srcComponent() == mavlink.MAV_COMP_ID_AUTOPILOT1
            assert hb.type == mavlink.MAV_TYPE_QUADROTOR and hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
            assert hb.base_mode == CUSTOM and hb.custom_mode == 0 and hb.system_status == mavlink.MAV_STATE_STANDBY
            assert hb.mavlink_version == 3 and hb.get_msgbuf()[0] == mavlink.PROTOCOL_MARKER_V2
            guided_armed(p, take_off=False)
            hb = p.latest("HEARTBEAT", 3)
            assert hb.custom_mode == GUIDED_COPTER and hb.system_status == mavlink.MAV_STATE_ACTIVE
            assert hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED and hb.base_mode & mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
    finally:
        vehicle.close()


def test_rover_heartbeat_and_gcs_endpoint(rover):
    with rover.peer(gcs=True) as g:
        hb = g.wait_for("HEARTBEAT")
        assert hb.type == mavlink.MAV_TYPE_GROUND_ROVER and hb.custom_mode == 0
        assert g.command(SYS, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 1.0).result == mavlink.MAV_RESULT_UNSUPPORTED


def test_arming_and_mode_rules(vehicle):
    with vehicle.peer() as p:
        R = mavlink
        assert p.command(SYS, R.MAV_CMD_DO_SET_MODE, CUSTOM, 9).result == R.MAV_RESULT_ACCEPTED  # LAND
        assert p.command(SYS, R.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == R.MAV_RESULT_FAILED  # not in LAND
        assert p.command(SYS, R.MAV_CMD_DO_SET_MODE, CUSTOM, 99).result == R.MAV_RESULT_DENIED  # no such mode
        assert p.command(SYS, R.MAV_CMD_DO_SET_MODE, CUSTOM, GUIDED_COPTER).result == R.MAV_RESULT_ACCEPTED
        assert p.command(SYS, R.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 2.0).result == R.MAV_RESULT_FAILED  # disarmed
        assert p.command(SYS, R.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == R.MAV_RESULT_ACCEPTED
        assert p.command(SYS, R.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 2.0).result == R.MAV_RESULT_ACCEPTED
        time.sleep(1.0)
        assert p.command(SYS, R.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 2.0).result == R.MAV_RESULT_FAILED  # flying
        assert p.command(SYS, R.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == R.MAV_RESULT_FAILED  # flying
        assert p.command(SYS, R.MAV_CMD_DO_FLIGHTTERMINATION, 1).result == R.MAV_RESULT_UNSUPPORTED
        assert p.command(SYS, R.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196).result == R.MAV_RESULT_ACCEPTED  # forced


@pytest.mark.parametrize("mask,kwargs,check", [
    (POS_ONLY, {"pos": (1.0, -1.0, -1.0)}, lambda lp: math.dist((lp.x, lp.y, lp.z), (1, -1, -1)) < 0.1),
    (VEL_ONLY, {"vel": (0.5, 0.0, 0.0)}, lambda lp: abs(lp.vx - 0.5) < 0.05 and abs(lp.vy) < 0.05),
    (POS_VEL, {"pos": (0.5, 0.5, -1.0), "vel": (0.0, 0.0, 0.0)},
     lambda lp: math.dist((lp.x, lp.y, lp.z), (0.5, 0.5, -1)) < 0.1),
])
def test_setpoints_follow_the_type_mask(vehicle, mask, kwargs, check):
    with vehicle.peer() as p:
        guided_armed(p)
        stream_setpoints(p, 5.0, mask, **kwargs)
        assert check(p.latest("LOCAL_POSITION_NED")), p.latest("LOCAL_POSITION_NED")


def test_offset_frame_and_unsupported_frame(vehicle):
    with vehicle.peer() as p:
        guided_armed(p)
        stream_setpoints(p, 3.0, POS_ONLY, pos=(0, 0, -1.0))
        start = np.array(vehicle.ap.dyn.pos)
        p.send(p.mav.set_position_target_local_ned_encode(0, SYS, 1, mavlink.MAV_FRAME_LOCAL_OFFSET_NED, POS_ONLY,
                                                          1.0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0))
        time.sleep(0.2)
        assert vehicle.ap.setpoint.pos_ned_m[0] == pytest.approx(start[0] + 1.0, abs=0.05)
        before = vehicle.ap.counters.bad_setpoint
        p.send(p.mav.set_position_target_local_ned_encode(0, SYS, 1, mavlink.MAV_FRAME_BODY_FRD, POS_ONLY,
                                                          5, 5, 5, 0, 0, 0, 0, 0, 0, 0, 0))
        time.sleep(0.2)
        assert vehicle.ap.counters.bad_setpoint == before + 1


def test_ground_robot_respects_its_limits(rover):
    with rover.peer() as p:
        assert p.command(SYS, mavlink.MAV_CMD_DO_SET_MODE, CUSTOM, GUIDED_ROVER).result == mavlink.MAV_RESULT_ACCEPTED
        assert p.command(SYS, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == mavlink.MAV_RESULT_ACCEPTED
        speeds, yaw_rates = [], []
        end = time.monotonic() + 4.0
        while time.monotonic() < end:
            p.send(p.mav.set_position_target_local_ned_encode(0, SYS, 1, mavlink.MAV_FRAME_LOCAL_NED, POS_ONLY,
                                                              -5.0, 5.0, -3.0, 0, 0, 0, 0, 0, 0, 0, 0))
            for m in p.poll(0.05):
                if m.get_type() == "LOCAL_POSITION_NED":
                    speeds.append(math.hypot(m.vx, m.vy))
                    assert m.z == 0.0  # a ground robot ignores altitude
                if m.get_type() == "ATTITUDE":
                    yaw_rates.append(abs(m.yawspeed))
        assert max(speeds) <= 2.0 + 1e-6 and max(speeds) > 0.5
        assert max(yaw_rates) <= 2.84 + 1e-6 and max(yaw_rates) > 0.5  # it had to turn around


def test_stream_rates_and_request_message(vehicle):
    with vehicle.peer() as p:
        R = mavlink
        ack = p.command(SYS, R.MAV_CMD_SET_MESSAGE_INTERVAL, R.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20000)
        assert ack.result == R.MAV_RESULT_ACCEPTED
        p.poll(0.2, full=True)
        p.inbox.clear()
        got = [m for m in p.poll(2.0, full=True) if m.get_type() == "LOCAL_POSITION_NED"]
        assert 80 <= len(got) <= 110  # 50 Hz for 2 s
        assert p.command(SYS, R.MAV_CMD_SET_MESSAGE_INTERVAL, R.MAVLINK_MSG_ID_LOCAL_POSITION_NED, -1).result == 0
        p.poll(0.2, full=True)
        p.inbox.clear()
        assert not [m for m in p.poll(1.0, full=True) if m.get_type() == "LOCAL_POSITION_NED"]
        assert p.command(SYS, R.MAV_CMD_SET_MESSAGE_INTERVAL, R.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, 1e5).result == \
            R.MAV_RESULT_UNSUPPORTED
        assert p.command(SYS, R.MAV_CMD_REQUEST_MESSAGE, R.MAVLINK_MSG_ID_AUTOPILOT_VERSION).result == R.MAV_RESULT_ACCEPTED
        av = p.wait_for("AUTOPILOT_VERSION")
        assert av.capabilities & R.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        gp = p.wait_for("GLOBAL_POSITION_INT")
        assert gp.lat == pytest.approx(473977420, abs=10) and gp.alt == pytest.approx(488000, abs=10)


def test_stream_rates_are_kept_per_link():
    """As ArduPilot keeps stream rates per channel: the companion's 50 Hz and the ground
    station's 5 Hz on the GCS port are each their own (one link's request used to set every
    link's rate, so a ground station asking after the agent slowed the agent's telemetry).
    The vehicle's loop is stepped by hand on an injected clock: 3 vehicle seconds, no waiting."""
    R = mavlink
    clock = {"t": 0.0}
    ap = Autopilot(SYS, "multirotor", Limits(2.0, 2.0, 2.84), 47.397742, 8.545594, 488.0)
    srv = VehicleServer(ap, 0, 0, monotonic=lambda: clock["t"])

    def ask(p, interval_us):
        p.send(p.mav.command_long_encode(SYS, 1, R.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                         R.MAVLINK_MSG_ID_LOCAL_POSITION_NED, interval_us, 0, 0, 0, 0, 0))
        srv.receive(0.5)
        return p.wait_for("COMMAND_ACK", 1.0).result

    def reports(seconds: float, peers: dict) -> dict:
        counts = dict.fromkeys(peers, 0)
        for _ in range(int(round(seconds / 0.01))):
            clock["t"] += 0.01
            srv.poll(0.0)
            for name, p in peers.items():  # loopback datagrams are there as soon as sent
                counts[name] += sum(m.get_type() == "LOCAL_POSITION_NED" for m in p.poll(0.0))
                p.inbox.clear()
        return counts

    try:
        with MavPeer("127.0.0.1", srv.port) as companion, MavPeer("127.0.0.1", srv.gcs_port) as gcs:
            for p in (companion, gcs):  # each link learns its peer from its first packet
                p.send(p.mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0))
            assert ask(companion, 20000) == R.MAV_RESULT_ACCEPTED
            assert ask(gcs, 200000) == R.MAV_RESULT_ACCEPTED
            links = {"companion": companion, "gcs": gcs}
            reports(0.2, links)
            counts = reports(2.0, links)
            assert 98 <= counts["companion"] <= 102 and 9 <= counts["gcs"] <= 11, counts  # 50 Hz and 5 Hz for 2 s
            # back to the vehicle's own rate (10 Hz) on the GCS link alone
            assert ask(gcs, 0) == R.MAV_RESULT_ACCEPTED
            reports(0.2, links)
            counts = reports(1.0, links)
            assert 49 <= counts["companion"] <= 51 and 9 <= counts["gcs"] <= 11, counts
    finally:
        srv.close()


def test_parameters(vehicle):
    with vehicle.peer() as p:
        p.send(p.mav.param_request_list_encode(SYS, 1))
        values = {}
        end = time.monotonic() + 3
        while time.monotonic() < end and len(values) < len(vehicle.ap.params):
            m = p.wait_for("PARAM_VALUE", 1.0)
            if m is not None:
                values[m.param_id] = (m.param_value, m.param_count, m.param_index)
        assert set(values) == set(vehicle.ap.params)
        assert all(c == len(vehicle.ap.params) for _, c, _ in values.values())
        p.send(p.mav.param_request_read_encode(SYS, 1, b"PK_MAX_SPEED", -1))
        assert p.wait_for("PARAM_VALUE", 2, lambda m: m.param_id == "PK_MAX_SPEED").param_value == pytest.approx(2.0)
        p.send(p.mav.param_set_encode(SYS, 1, b"PK_MAX_SPEED", 0.5, mavlink.MAV_PARAM_TYPE_REAL32))
        assert p.wait_for("PARAM_VALUE", 2, lambda m: m.param_id == "PK_MAX_SPEED").param_value == pytest.approx(0.5)
        p.send(p.mav.param_set_encode(SYS, 1, b"PK_MAX_SPEED", -4.0, mavlink.MAV_PARAM_TYPE_REAL32))  # refused
        assert p.wait_for("PARAM_VALUE", 2, lambda m: m.param_id == "PK_MAX_SPEED").param_value == pytest.approx(0.5)
        guided_armed(p)
        stream_setpoints(p, 2.0, VEL_ONLY, vel=(3.0, 0, 0))
        assert math.hypot(*vehicle.ap.dyn.vel[:2]) <= 0.5 + 1e-9  # the new limit applies


class Stepped:
    """A vehicle driven on its injected clock: no wall-clock waiting for time-outs."""

    def __init__(self, flavour="ardupilot", model="multirotor", **kw):
        self.now = 0.0
        self.ap = Autopilot(SYS, model, Limits(2.0, 2.0, 2.84), 47.397742, 8.545594, 488.0, setpoint_timeout_s=1.0,
                            flavour=flavour, **kw)
        self.srv = VehicleServer(self.ap, 0, None, monotonic=lambda: self.now)
        self.p = MavPeer("127.0.0.1", self.srv.port)
        self.p.send(self.p.mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0))
        self.run_for(0.02)

    def run_for(self, seconds, vel=None, pos=None):
        """Advance the vehicle by ``seconds`` in 10 ms polls, streaming a target at 20 Hz."""
        p = self.p
        for i in range(int(round(seconds / 0.01))):
            if (vel is not None or pos is not None) and i % 5 == 0:
                mask = POS_ONLY if vel is None else VEL_ONLY if pos is None else POS_VEL
                p.send(p.mav.set_position_target_local_ned_encode(0, SYS, 1, mavlink.MAV_FRAME_LOCAL_NED, mask,
                                                                  *(pos or (0, 0, 0)), *(vel or (0, 0, 0)),
                                                                  0, 0, 0, 0, 0))
            self.now += 0.01
            self.srv.poll(0.0)
            if i % 100 == 99:  # keep the socket drained over long runs (its buffer would drop the newest)
                p.poll(0.0)
                p.inbox = [m for m in p.inbox if m.get_type() in ("HEARTBEAT", "STATUSTEXT")][-20:]

    def newest_heartbeat(self):
        """The last HEARTBEAT the vehicle sent during the time just run."""
        p = self.p
        p.poll(0.1, full=True)
        hbs = [m for m in p.inbox if m.get_type() == "HEARTBEAT"]
        p.inbox.clear()
        return hbs[-1]

    def command(self, *args):
        p = self.p
        p.send(p.mav.command_long_encode(SYS, 1, args[0], 0, *(list(args[1:]) + [0.0] * (8 - len(args)))))
        self.run_for(0.02)
        return p.wait_for("COMMAND_ACK", 2, lambda m: m.command == args[0]).result

    def take_off(self, alt_m: float) -> None:
        """ArduCopter's way up: GUIDED, arm, NAV_TAKEOFF (each accepted)."""
        for cmd, *params in ((mavlink.MAV_CMD_DO_SET_MODE, CUSTOM, GUIDED_COPTER), (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1),
                             (mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt_m)):
            assert self.command(cmd, *params) == mavlink.MAV_RESULT_ACCEPTED

    def close(self):
        self.p.close()
        self.srv.close()


def test_arducopter_guided_holds_without_targets():
    """ArduCopter: velocity targets lapse after GUID_TIMEOUT and the copter holds, in GUIDED, with
    no failsafe (its own GCS failsafe is another matter); a position target does not lapse."""
    v = Stepped()
    try:
        ap = v.ap
        v.take_off(1.0)
        v.run_for(3.0)  # the climb, without a target
        assert -ap.dyn.pos[2] == pytest.approx(1.0, abs=0.3) and ap.mode == "GUIDED"
        v.run_for(1.5, vel=(0.5, 0, 0))
        assert ap.dyn.vel[0] > 0.3
        v.run_for(0.9)  # silent, but not yet for GUID_TIMEOUT = 1 s
        assert ap.dyn.vel[0] > 0.3
        v.run_for(2.0)  # longer than the time-out: the velocity lapsed, it brakes and holds
        assert np.linalg.norm(ap.dyn.vel) < 0.05 and ap.mode == "GUIDED" and not ap.failsafe
        assert v.newest_heartbeat().system_status == mavlink.MAV_STATE_ACTIVE
        v.run_for(2.0, vel=(0.5, 0, 0))  # targets again: it flies them, no mode change needed
        assert ap.dyn.vel[0] == pytest.approx(0.5, abs=0.05)
        v.run_for(0.3, pos=(3.0, 0.0, -1.0))
        v.run_for(8.0)  # a position target stays: it gets there and stays
        assert ap.dyn.pos[0] == pytest.approx(3.0, abs=0.1) and np.linalg.norm(ap.dyn.vel) < 0.05
    finally:
        v.close()


def test_px4_offboard_loss_holds_and_takes_offboard_again():
    """PX4: no setpoint for COM_OF_LOSS_T leaves OFFBOARD for Hold, as a failsafe; setpoints
    alone do not resume it, OFFBOARD again (with the stream) does; disarming clears the failsafe."""
    v = Stepped("px4")
    try:
        ap = v.ap
        offboard = (CUSTOM, 6, 0)
        assert v.command(mavlink.MAV_CMD_DO_SET_MODE, *offboard) == mavlink.MAV_RESULT_DENIED  # no stream yet
        v.run_for(1.0, pos=(0, 0, 0))
        assert v.command(mavlink.MAV_CMD_DO_SET_MODE, *offboard) == mavlink.MAV_RESULT_ACCEPTED
        assert v.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
        v.run_for(4.0, pos=(0, 0, -1.5))  # OFFBOARD climbs by setpoint
        assert -ap.dyn.pos[2] == pytest.approx(1.5, abs=0.2)
        v.run_for(1.5)
        assert ap.mode == "HOLD" and ap.failsafe
        v.p.poll(0.1, full=True)
        v.p.inbox.clear()
        v.run_for(1.1)
        hb = v.newest_heartbeat()
        assert hb.custom_mode == (4 << 16) | (3 << 24) and hb.system_status == mavlink.MAV_STATE_CRITICAL
        v.run_for(1.0, pos=(2.0, 0, -1.5))
        assert ap.mode == "HOLD" and abs(ap.dyn.pos[0]) < 0.1  # setpoints alone do not resume
        assert v.command(mavlink.MAV_CMD_DO_SET_MODE, *offboard) == mavlink.MAV_RESULT_ACCEPTED
        v.run_for(4.0, pos=(2.0, 0, -1.5))
        assert ap.dyn.pos[0] == pytest.approx(2.0, abs=0.2) and not ap.failsafe
    finally:
        v.close()


def test_signing_accepts_only_correctly_signed_commands():
    key = bytes(range(32))
    v = Running(signing_key=key)
    try:
        with v.peer() as unsigned, v.peer(signing_key=b"\x01" * 32) as wrong, v.peer(signing_key=key) as good:
            R = mavlink
            assert unsigned.command(SYS, R.MAV_CMD_COMPONENT_ARM_DISARM, 1, timeout_s=1.0) is None
            assert wrong.command(SYS, R.MAV_CMD_COMPONENT_ARM_DISARM, 1, timeout_s=1.0) is None
            assert not v.ap.armed and v.ap.counters.bad_signature >= 2
            # a forged packet with a far-future timestamp must not lock out the genuine sender
            forger = MavPeer("127.0.0.1", v.srv.port, sysid=255, compid=190, signing_key=b"\x02" * 32)
            forger.mav.signing.timestamp = good.mav.signing.timestamp + 10**12
            forger.mav.signing.link_id = good.mav.signing.link_id
            forger.send(forger.mav.command_long_encode(SYS, 1, R.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
            forger.close()
            time.sleep(0.2)
            ack = good.command(SYS, R.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            assert ack is not None and ack.result == R.MAV_RESULT_ACCEPTED and v.ap.armed
            assert ack.get_msgbuf()[2] & mavlink.MAVLINK_IFLAG_SIGNED  # and the vehicle signs its answer
    finally:
        v.close()


def test_bad_input_is_counted_and_never_moves_the_vehicle(vehicle):
    from pymavlink.dialects.v20 import storm32

    with vehicle.peer() as p:
        guided_armed(p, take_off=False)
        stream_setpoints(p, 0.5, POS_ONLY, pos=(0, 0, 0))
        c = vehicle.ap.counters
        start = np.array(vehicle.ap.dyn.pos)
        p.send_raw(b"\xfd\xff\x00garbage" * 3)
        good = p.mav.set_position_target_local_ned_encode(0, SYS, 1, mavlink.MAV_FRAME_LOCAL_NED, POS_ONLY,
                                                         5, 5, -5, 0, 0, 0, 0, 0, 0, 0, 0).pack(p.mav)
        p.send_raw(good[:-2] + bytes([good[-2] ^ 0xFF, good[-1]]))  # bad CRC
        other = storm32.MAVLink(None, srcSystem=255, srcComponent=190)  # a message id the vehicle does not know
        p.send_raw(other.storm32_gimbal_manager_status_encode(0, 0, 0, 0, 0).pack(other))
        for bad in ((math.nan, 0, -1), (1e9, 0, -1)):
            p.send(p.mav.set_position_target_local_ned_encode(0, SYS, 1, mavlink.MAV_FRAME_LOCAL_NED, POS_ONLY,
                                                              *bad, 0, 0, 0, 0, 0, 0, 0, 0))
        p.send(p.mav.set_position_target_local_ned_encode(0, SYS + 1, 1, mavlink.MAV_FRAME_LOCAL_NED, POS_ONLY,
                                                          5, 5, -5, 0, 0, 0, 0, 0, 0, 0, 0))  # someone else's
        time.sleep(0.5)
        assert c.bad_data >= 2 and c.unknown_id == 1 and c.bad_setpoint == 2 and c.wrong_target == 1
        assert np.linalg.norm(vehicle.ap.dyn.pos - start) < 0.05
        assert vehicle.srv.serving
        assert p.command(SYS, mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HEARTBEAT).result == 0  # still serving


@pytest.mark.slow
@pytest.mark.timeout(90)
def test_mavproxy_sees_the_vehicle_its_mode_and_downloads_its_parameters(vehicle, tmp_path):
    """A real third-party GCS on the vehicle's GCS endpoint, run non-interactively."""
    import signal
    import subprocess
    import sys

    proc = subprocess.Popen(
        [sys.executable, "-u", "-m", "MAVProxy.mavproxy", f"--master=udpout:127.0.0.1:{vehicle.srv.gcs_port}",
         "--non-interactive", "--default-modules=param,mode", "--cmd=param fetch", f"--state-basedir={tmp_path}"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=tmp_path)
    try:
        deadline = time.monotonic() + 40
        out = ""
        while time.monotonic() < deadline and f"Received {len(vehicle.ap.params)} parameters" not in out:
            line = proc.stdout.readline().decode(errors="replace")
            if not line and proc.poll() is not None:
                break
            out += line
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            rest = proc.communicate(timeout=15)[0].decode(errors="replace")
        except subprocess.TimeoutExpired:
            proc.kill()
            rest = proc.communicate()[0].decode(errors="replace")
    out += rest
    assert "online system 3" in out, out
    assert "Mode STABILIZE" in out, out
    assert f"Received {len(vehicle.ap.params)} parameters" in out, out
    saved = (tmp_path / "mav_3_1.parm").read_text()
    assert "PK_MAX_SPEED" in saved and "GUID_TIMEOUT" in saved


def test_gcs_failsafe_as_the_parameters_define_it():
    """ArduCopter: FS_GCS_ENABLE 1 returns home once the GCS (SYSID_MYGCS) is silent for
    FS_GCS_TIMEOUT; landing and disarming end the failsafe and it arms again. Off by default."""
    v = Stepped()
    try:
        ap, p = v.ap, v.p
        v.take_off(2.0)
        v.run_for(8.0)  # the GCS heard once, then silent: the failsafe is off by default
        assert ap.mode == "GUIDED" and not ap.failsafe
        ap.param_set("FS_GCS_ENABLE", 1.0)
        ap.param_set("RTL_ALT", 300.0)
        p.send(p.mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0))
        v.run_for(4.0)
        assert ap.mode == "GUIDED"  # silent for less than FS_GCS_TIMEOUT = 5 s
        v.run_for(1.5)
        assert ap.mode == "RTL" and ap.failsafe
        v.run_for(30.0)
        assert not ap.armed and not ap.failsafe and ap.dyn.pos[2] == 0.0  # home, landed, disarmed
        assert v.command(mavlink.MAV_CMD_DO_SET_MODE, CUSTOM, GUIDED_COPTER) == mavlink.MAV_RESULT_ACCEPTED
        assert v.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
    finally:
        v.close()


def test_px4_data_link_loss_holds():
    v = Stepped("px4")
    try:
        ap = v.ap
        ap.param_set("NAV_DLL_ACT", 2.0)  # Hold
        assert v.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
        assert v.command(mavlink.MAV_CMD_NAV_TAKEOFF, *([math.nan] * 7)) == mavlink.MAV_RESULT_ACCEPTED
        v.run_for(5.0)
        assert -ap.dyn.pos[2] == pytest.approx(2.5, abs=0.35) and ap.mode == "HOLD" and not ap.failsafe
        v.run_for(6.0)  # COM_DL_LOSS_T = 10 s after the GCS's one heartbeat
        assert ap.mode == "HOLD" and ap.failsafe
    finally:
        v.close()


def test_body_frames_rotate_by_heading_and_offset_from_where_it_is():
    v = Stepped()
    try:
        ap, p = v.ap, v.p
        v.take_off(1.0)
        v.run_for(3.0)
        ap.dyn.yaw = math.pi / 2  # facing east
        here = ap.dyn.pos.copy()
        p.send(p.mav.set_position_target_local_ned_encode(0, SYS, 1, mavlink.MAV_FRAME_BODY_OFFSET_NED, POS_ONLY,
                                                          1.0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0))
        v.run_for(0.02)
        np.testing.assert_allclose(ap.setpoint.pos_ned_m, here + [0.0, 1.0, 0.0], atol=0.02)  # 1 m forward = east
        p.send(p.mav.set_position_target_local_ned_encode(0, SYS, 1, mavlink.MAV_FRAME_BODY_NED, VEL_ONLY,
                                                          0, 0, 0, 0.5, 0, 0, 0, 0, 0, 0, 0))
        v.run_for(0.02)
        np.testing.assert_allclose(ap.setpoint.vel_ned_mps, [0.0, 0.5, 0.0], atol=1e-9)
    finally:
        v.close()


def test_mission_upload_and_download():
    """The mission protocol as a GCS runs it: count, the vehicle asks for each item, ack; ArduPilot
    keeps item 0 as home (an upload's item 0 is the home a GCS sends)."""
    v = Stepped()
    try:
        p = v.p
        lat, lon = 473977420, 85455940
        p.send(p.mav.mission_count_encode(SYS, 1, 3, mavlink.MAV_MISSION_TYPE_MISSION))
        for seq in range(3):
            v.run_for(0.02)
            req = p.wait_for("MISSION_REQUEST_INT", 2)
            assert req is not None and req.seq == seq
            p.send(p.mav.mission_item_int_encode(SYS, 1, seq, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                                 mavlink.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0, lat + seq * 100,
                                                 lon, 5.0, mavlink.MAV_MISSION_TYPE_MISSION))
        v.run_for(0.02)
        assert p.wait_for("MISSION_ACK", 2).type == mavlink.MAV_MISSION_ACCEPTED
        assert len(v.ap.mission_items) == 2
        p.send(p.mav.mission_request_list_encode(SYS, 1, mavlink.MAV_MISSION_TYPE_MISSION))
        v.run_for(0.02)
        assert p.wait_for("MISSION_COUNT", 2).count == 3  # home and the two waypoints
        p.send(p.mav.mission_request_int_encode(SYS, 1, 2, mavlink.MAV_MISSION_TYPE_MISSION))
        v.run_for(0.02)
        item = p.wait_for("MISSION_ITEM_INT", 2)
        assert item.seq == 2 and item.x == lat + 200 and item.z == 5.0
        p.send(p.mav.mission_clear_all_encode(SYS, 1, mavlink.MAV_MISSION_TYPE_MISSION))
        v.run_for(0.02)
        assert p.wait_for("MISSION_ACK", 2).type == mavlink.MAV_MISSION_ACCEPTED and v.ap.mission_items == []
    finally:
        v.close()


def test_the_stations_link_asks_for_its_position_stream_until_the_vehicle_answers(vehicle, monkeypatch):
    """The ground station's own link (``VehicleWatch``) asks for LOCAL_POSITION_NED at its rate
    and keeps asking, with each heartbeat, until the vehicle acknowledges: the first request
    lost (here dropped by the vehicle), the link is not ``answering``, and the next one is. The
    station starts a mission only once it is (a stream asked for after a lockstep fleet froze
    began on whichever tick it came)."""
    from ground_station.vehicles import STREAM_HZ, VehicleWatch

    srv, dropped = vehicle.srv, []
    command = srv._command

    def lossy(msg, p, frame, ep):
        if msg.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL and not dropped:
            dropped.append(msg)  # lost on the way: no answer
            return
        command(msg, p, frame, ep)

    monkeypatch.setattr(srv, "_command", lossy)
    clock = {"t": 0.0}
    watch = VehicleWatch({"v": ("127.0.0.1", srv.gcs_port)}, lambda: clock["t"], monotonic=lambda: clock["t"])
    try:
        deadline = time.monotonic() + 10.0
        while not watch.answering and time.monotonic() < deadline:
            watch.poll()
            clock["t"] += 0.05  # heartbeats (and requests) every 0.5 s of this clock
            time.sleep(0.05)
        assert len(dropped) == 1 and watch.answering
        assert watch.stream_result == {"v": mavlink.MAV_RESULT_ACCEPTED}
        ep = next(e for e in srv.endpoints if e.intervals)
        assert ep.intervals[mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED] == pytest.approx(1.0 / STREAM_HZ)
    finally:
        watch.close()
