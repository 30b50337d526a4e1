"""The agent's MAVLink client against the simulated vehicle, in both autopilot conventions."""

from __future__ import annotations

import time
from contextlib import closing

import numpy as np
import pytest

from agent.vehicle_client import VehicleClient, VehicleError
from coordination.geo import enu_to_ned, ned_to_enu
from world.vehicle import Autopilot, Limits, VehicleServer, mavlink

pytestmark = [pytest.mark.mavlink, pytest.mark.timeout(60)]


def test_frames_cross_explicitly():
    p_enu = np.array([1.0, 2.0, 3.0])  # east, north, up
    np.testing.assert_array_equal(enu_to_ned(p_enu), [2.0, 1.0, -3.0])
    np.testing.assert_array_equal(ned_to_enu(enu_to_ned(p_enu)), p_enu)


@pytest.mark.parametrize("flavour,model", [("ardupilot", "multirotor"), ("px4", "multirotor"), ("ardupilot", "ground")])
def test_client_takes_control_and_tracks(flavour, model):
    ap = Autopilot(7, model, Limits(1.0, 1.0, 2.84), 47.0, 8.0, 400.0, flavour=flavour)
    with VehicleServer(ap, 0, 0).start() as srv, closing(VehicleClient("127.0.0.1", srv.port)) as client:
        info = client.connect()
        assert info.sysid == 7
        assert info.autopilot == (mavlink.MAV_AUTOPILOT_PX4 if flavour == "px4" else mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA)
        client.prepare((0.0, 0.0, 0.0), take_off_alt_m=1.0 if model == "multirotor" else 0.0)
        assert ap.mode == "GUIDED" and ap.armed
        goal = np.array([1.0, 0.5, 1.0 if model == "multirotor" else 0.0])  # ENU
        end = time.monotonic() + 6.0
        while time.monotonic() < end:
            client.send_setpoint(goal, (0.0, 0.0, 0.0))
            client.poll()
            time.sleep(0.05)
        assert client.pos_enu_m is not None
        np.testing.assert_allclose(client.pos_enu_m, goal, atol=0.15)
        np.testing.assert_allclose(ap.dyn.pos, enu_to_ned(goal), atol=0.15)  # the vehicle's own NED agrees
        assert not client.link_lost


def test_px4_refuses_offboard_without_a_setpoint_stream():
    ap = Autopilot(7, "multirotor", Limits(1.0, 1.0, 2.84), 47.0, 8.0, 400.0, flavour="px4")
    with VehicleServer(ap, 0, 0).start() as srv, closing(VehicleClient("127.0.0.1", srv.port)) as client:
        client.connect()
        ack = client.peer.command(7, mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6)
        assert ack.result == mavlink.MAV_RESULT_DENIED


def test_no_vehicle_is_a_clear_error():
    from pacekeeper.deploy.launcher import free_port

    client = VehicleClient("127.0.0.1", free_port())
    try:
        with pytest.raises(VehicleError, match="no heartbeat"):
            client.connect(timeout_s=1.0)
    finally:
        client.close()


def test_obstacle_traffic_round_trip_over_adsb():
    """The obstacle's ADSB_VEHICLE reports as the ground station reads them (ENU, metres)."""
    from pacekeeper.deploy.launcher import free_port
    from ground_station.traffic import TrafficReceiver
    from world.traffic import TrafficSender
    from world.vehicle import DEFAULT_HOME

    port = free_port()
    rx = TrafficReceiver(port, DEFAULT_HOME, lambda: 12.5)
    tx = TrafficSender("127.0.0.1", port, DEFAULT_HOME)
    try:
        assert rx.get() is None
        tx.send((-3.2, 1.7, 0.0), (0.45, 0.0076, 0.0))
        rx.sock.sendto(b"\xfd\x09garbage", ("127.0.0.1", port))  # junk on the traffic port
        deadline = time.monotonic() + 2.0
        while rx.get() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        m = rx.get()
        assert m is not None and m.t_s == 12.5
        np.testing.assert_allclose(m.pos_enu_m, (-3.2, 1.7, 0.0), atol=0.02)  # 1e-7 deg, mm altitude
        np.testing.assert_allclose(m.vel_enu_mps, (0.45, 0.0076, 0.0), atol=0.006)  # cm/s speed, cdeg heading
        time.sleep(0.1)
        rx.get()
        assert sum(rx.rejected.values()) >= 1
    finally:
        tx.close()
        rx.close()


def test_lost_vehicle_link_is_reported_and_retried_never_raised():
    ap = Autopilot(7, "ground", Limits(1.0, 1.0, 2.84), 47.0, 8.0, 400.0)
    with VehicleServer(ap, 0, None).start() as srv, closing(VehicleClient("127.0.0.1", srv.port)) as client:
        client.connect()
        srv.stop()  # the vehicle goes silent
        end = time.monotonic() + 4.0
        while time.monotonic() < end and not client.link_lost:
            client.poll()  # never raises
            client.send_setpoint((0, 0, 0), (0, 0, 0))
            time.sleep(0.05)
        assert client.link_lost
        srv.start()  # it comes back
        end = time.monotonic() + 4.0
        while time.monotonic() < end and client.link_lost:
            client.poll()
            time.sleep(0.05)
        assert not client.link_lost


def test_signed_mission_vehicle_and_client(tmp_path):
    """A mission's signing secret is used by both the vehicle and the agent's client."""
    from coordination.mission import mission_from_dict
    from world.vehicle import vehicle_from_mission

    from .conftest import minimal_mission

    key = "ab" * 32
    data = minimal_mission()
    data["vehicles"][1]["mavlink"] = {"model": "ground", "sysid": 9, "signing_key_hex": key}
    mission = mission_from_dict(data)
    with vehicle_from_mission(mission, "b", 0, None).start() as srv, \
            closing(VehicleClient("127.0.0.1", srv.port, signing_key=bytes.fromhex(key))) as signed, \
            closing(VehicleClient("127.0.0.1", srv.port)) as unsigned:
        assert signed.connect().sysid == 9
        signed.prepare((0, 0, 0), 0.0)
        assert srv.ap.armed and srv.ap.mode == "GUIDED"
        unsigned.info = signed.info
        assert unsigned.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, timeout_s=1.0) is None  # unheard
        assert srv.ap.armed and srv.ap.counters.bad_signature >= 1


def test_an_ardurover_is_sent_what_it_executes():
    """ArduRover drops a target's velocity when it carries a position (it drives to the point):
    a rover moving along its plan gets the plan's velocity plus the correction toward the
    target, velocity only; a still target is a place to stop at, position only. A copter keeps
    position and velocity."""
    from agent import vehicle_client as vcm

    ap = Autopilot(7, "ground", Limits(1.0, 1.0, 2.84), 47.0, 8.0, 400.0, flavour="ardupilot")
    with VehicleServer(ap, 0, 0).start() as srv, closing(VehicleClient("127.0.0.1", srv.port)) as client:
        client.connect()
        client.prepare((0.0, 0.0, 0.0), take_off_alt_m=0.0)
        client.poll()
        client.send_target(np.zeros(3), (0.0, 0.3, 0.0))
        assert client.setpoints_sent and not client.rover_velocity  # by default: position and velocity
        client.rover_velocity = True  # vehicles[].mavlink.rover_targets: velocity
        sent = []
        real = client.peer.send
        client.peer.send = lambda m: (sent.append(m), real(m))
        here = np.asarray(client.pos_enu_m, dtype=float)
        client.send_target(here + np.array([0.5, 0.0, 0.0]), (0.0, 0.3, 0.0))
        client.send_target(here, (0.0, 0.0, 0.0))
        client.send_target(here + np.array([0.0, 3.0, 0.0]), (0.0, 0.0, 0.0))  # its start, 3 m north
        moving, still, going = sent
        assert moving.type_mask == vcm.VEL_MASK
        # NED: north = ENU y, east = ENU x; 0.3 m/s north plus 1 /s x 0.5 m east
        assert (moving.vx, moving.vy) == pytest.approx((0.3, 0.5 * vcm.ROVER_GAIN_PER_S), abs=0.02)
        assert still.type_mask == vcm.POS_MASK
        # a still target far off: driven to by velocity (ArduRover stops WP_RADIUS short of a
        # position target), at the approach speed
        assert going.type_mask == vcm.VEL_MASK and (going.vx, going.vy) == pytest.approx((vcm.ROVER_APPROACH_MPS, 0.0))


@pytest.mark.mavlink
def test_a_client_of_a_vehicle_on_this_machine_binds_loopback_only():
    """A UDP client socket left unbound takes 0.0.0.0 at its first send, reachable on every
    interface; one aimed at a loopback vehicle is bound to 127.0.0.1 (docs/security.md)."""
    from mavlinkio.peer import MavPeer

    for host in ("127.0.0.1", "localhost"):
        with closing(MavPeer(host, 14999)) as peer:
            peer.send(peer.mav.heartbeat_encode(6, 8, 0, 0, 0))
            assert peer.conn.port.getsockname()[0] == "127.0.0.1", host
