"""The agent's MAVLink side: the companion computer of one vehicle, autopilot-agnostic.

Connects, waits for the vehicle's heartbeat, reads which autopilot it faces, switches to the
mode that takes external setpoints (ArduPilot GUIDED; PX4 OFFBOARD, after setpoints have been
streaming, as PX4 requires), arms, takes off where the vehicle flies, requests the telemetry it
needs, then streams position+velocity setpoints. The mission frame is ENU; MAVLink local frames
are NED: ``north = y, east = x, down = -z`` at every crossing.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from coordination.geo import enu_to_ned, ned_to_enu
from mavlinkio.peer import MavPeer

log = logging.getLogger("pacekeeper.vehicle_client")

POS_VEL_MASK = 0b110111000000  # use position and velocity; ignore acceleration, yaw, yaw rate
ARDUPILOT_GUIDED = {mavlink.MAV_TYPE_QUADROTOR: 4, mavlink.MAV_TYPE_GROUND_ROVER: 15}
PX4_MAIN_MODE_OFFBOARD = 6
LINK_LOST_S = 3.0  # real seconds without a heartbeat


class VehicleError(RuntimeError):
    """The vehicle refused or did not answer a step of the set-up."""


@dataclass
class VehicleInfo:
    sysid: int
    mav_type: int
    autopilot: int

    @property
    def flies(self) -> bool:
        return self.mav_type in (mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_TYPE_HEXAROTOR, mavlink.MAV_TYPE_OCTOROTOR)


class VehicleClient:
    def __init__(self, host: str, port: int, *, signing_key: bytes | None = None, stream_hz: float = 20.0):
        try:
            self.peer = MavPeer(host, port, sysid=250, compid=mavlink.MAV_COMP_ID_ONBOARD_COMPUTER, signing_key=signing_key)
        except OSError as exc:  # an unknown host name (a container not up yet), say
            raise VehicleError(f"cannot reach the vehicle at {host}:{port}: {exc}") from None
        self.stream_hz = stream_hz
        self.info: VehicleInfo | None = None
        self.pos_enu_m: np.ndarray | None = None
        self.vel_enu_mps: np.ndarray | None = None
        self.last_heartbeat = -math.inf
        self.link_lost = False
        self.setpoints_sent = 0
        self.in_control = False  # set once prepare() succeeded: from then on, keep the vehicle in GUIDED
        self._guided_custom: tuple | None = None
        self._last_reguide = -math.inf
        self.reguides = 0

    def _heartbeat(self) -> None:
        self.peer.send(self.peer.mav.heartbeat_encode(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                                                      0, 0, mavlink.MAV_STATE_ACTIVE))

    def connect(self, timeout_s: float = 10.0) -> VehicleInfo:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self._heartbeat()
            hb = self.peer.wait_for("HEARTBEAT", 0.5, lambda m: m.autopilot != mavlink.MAV_AUTOPILOT_INVALID)
            if hb is not None:
                self.info = VehicleInfo(hb.get_srcSystem(), hb.type, hb.autopilot)
                self.last_heartbeat = time.monotonic()
                return self.info
        raise VehicleError(f"no heartbeat from the vehicle at {self.peer.addr} within {timeout_s:g} s")

    def _command(self, cmd: int, *params, what: str) -> None:
        ack = self.peer.command(self.info.sysid, cmd, *params)
        if ack is None:
            raise VehicleError(f"{what}: no COMMAND_ACK")
        if ack.result != mavlink.MAV_RESULT_ACCEPTED:
            raise VehicleError(f"{what}: refused with result {ack.result}")

    def prepare(self, start_enu_m, take_off_alt_m: float) -> None:
        """Mode, arming, take-off and streams; ready for ``send_setpoint``."""
        info = self.info or self.connect()
        for mid in (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT):
            self._command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mid, 1e6 / self.stream_hz, what="telemetry rate")
        custom = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if info.autopilot == mavlink.MAV_AUTOPILOT_PX4:
            # PX4 accepts OFFBOARD only while setpoints are already arriving.
            for _ in range(int(self.stream_hz)):
                self.send_setpoint(start_enu_m, (0.0, 0.0, 0.0))
                time.sleep(1.0 / self.stream_hz)
            self._command(mavlink.MAV_CMD_DO_SET_MODE, custom, PX4_MAIN_MODE_OFFBOARD, what="OFFBOARD mode")
            self._guided_custom = (PX4_MAIN_MODE_OFFBOARD, PX4_MAIN_MODE_OFFBOARD << 16)
            self._command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, what="arming")
            if info.flies and take_off_alt_m > 0:  # in OFFBOARD a take-off is just a setpoint above
                above = np.asarray(start_enu_m, dtype=float).copy()
                above[2] = take_off_alt_m
                for _ in range(int(self.stream_hz)):
                    self.send_setpoint(above, (0.0, 0.0, 0.0))
                    time.sleep(1.0 / self.stream_hz)
            self.in_control = True
            return
        guided = ARDUPILOT_GUIDED.get(info.mav_type, 4)
        self._command(mavlink.MAV_CMD_DO_SET_MODE, custom, guided, what="GUIDED mode")
        self._guided_custom = (guided, guided)
        self._command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, what="arming")
        if info.flies and take_off_alt_m > 0:
            self._command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, take_off_alt_m, what="take-off")
        self.in_control = True

    def send_setpoint(self, pos_enu_m, vel_enu_mps) -> None:
        p, v = enu_to_ned(pos_enu_m), enu_to_ned(vel_enu_mps)
        sysid = self.info.sysid if self.info else 0
        self.peer.send(self.peer.mav.set_position_target_local_ned_encode(
            0, sysid, 1, mavlink.MAV_FRAME_LOCAL_NED, POS_VEL_MASK, *p, *v, 0, 0, 0, 0, 0))
        self.setpoints_sent += 1

    def poll(self) -> None:
        """Read what has arrived; notice a lost link (reported, retried, never raised)."""
        now = time.monotonic()
        for m in self.peer.poll(0.0):
            kind = m.get_type()
            if kind == "LOCAL_POSITION_NED":
                self.pos_enu_m = ned_to_enu((m.x, m.y, m.z))
                self.vel_enu_mps = ned_to_enu((m.vx, m.vy, m.vz))
            elif kind == "HEARTBEAT" and m.autopilot != mavlink.MAV_AUTOPILOT_INVALID:
                self.last_heartbeat = now
                if self.link_lost:
                    log.warning("vehicle %s: link back", self.peer.addr)
                    self.link_lost = False
                if self.in_control and self._guided_custom and m.custom_mode != self._guided_custom[1] \
                        and now - self._last_reguide > 1.0:
                    # the vehicle left GUIDED/OFFBOARD (its failsafe braked it): setpoints are
                    # flowing again, so ask for the mode again, as its failsafe requires
                    self._last_reguide = now
                    self.reguides += 1
                    log.warning("vehicle %s: in custom mode %d, asking for guided again", self.peer.addr, m.custom_mode)
                    self.peer.send(self.peer.mav.command_long_encode(
                        self.info.sysid, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                        self._guided_custom[0], 0, 0, 0, 0, 0))
        self.peer.inbox.clear()
        if now - self.last_heartbeat > LINK_LOST_S and not self.link_lost:
            log.warning("vehicle %s: no heartbeat for %.1f s, retrying", self.peer.addr, now - self.last_heartbeat)
            self.link_lost = True
        if int(now) != int(getattr(self, "_hb_sent", 0.0)):
            self._heartbeat()  # 1 Hz companion heartbeat; also re-opens the link after a loss
            self._hb_sent = now

    def close(self) -> None:
        self.peer.close()
