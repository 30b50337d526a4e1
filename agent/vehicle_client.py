"""The agent's MAVLink side: the companion computer of one vehicle, autopilot-agnostic.

Connects over any link MAVLink tools use (``udpout:``, ``udpin:``, ``tcp:``, ``tcpin:``, a
serial radio: ``mavlinkio.connection``), keeps the vehicle's reported state (heartbeat, armed,
mode, position, GPS fix, EKF, landed state, status texts), and leaves what to do with it to the
flight state machine (``agent.flight``): set-up, take-over, failsafes, the end. The mission
frame is ENU; MAVLink local frames are NED: ``north = y, east = x, down = -z`` at every crossing.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from coordination.geo import enu_to_ned, ned_to_enu
from mavlinkio.connection import LinkUrl, MavConnection

from .flight import POSITION_FRESH_S, Flight, VehicleError, VehicleState  # noqa: F401  (VehicleError: re-exported)

log = logging.getLogger("pacekeeper.vehicle_client")

POS_VEL_MASK = 0b110111000000  # use position and velocity; ignore acceleration, yaw, yaw rate
VEL_MASK = 0b110111000111  # velocity only (ArduRover steers to its direction at its speed)
POS_MASK = 0b110111111000  # position only (ArduRover drives there and stops)
ROVER_GAIN_PER_S = 1.0  # ArduRover: how fast the agent's correction closes the gap to the target
ROVER_STILL_MPS = 0.02  # below this a rover's target is a place to stop at, not a heading to drive
ROVER_APPROACH_MPS = 0.5  # a rover's speed cap when far from a still target (going to its start)
LINK_LOST_S = 3.0  # real seconds without a heartbeat
HEARTBEAT_EVERY_S = 1.0  # the companion computer's own heartbeat
MAX_TEXTS = 20


@dataclass
class VehicleInfo:
    sysid: int
    mav_type: int
    autopilot: int

    @property
    def flies(self) -> bool:
        return VehicleState(mav_type=self.mav_type).flies


class VehicleClient:
    def __init__(self, url: str | LinkUrl, port: int | None = None, *, signing_key: bytes | None = None,
                 stream_hz: float = 20.0, name: str | None = None, monotonic=time.monotonic, sleep=time.sleep,
                 rover_velocity: bool = False):
        if port is not None:  # the old (host, port) form: a UDP endpoint
            url = LinkUrl("udpout", host=str(url), port=int(port))
        self.peer = MavConnection(url, sysid=250, compid=mavlink.MAV_COMP_ID_ONBOARD_COMPUTER,
                                  signing_key=signing_key, monotonic=monotonic)
        self.rover_velocity = rover_velocity  # vehicles[].mavlink.rover_targets: velocity
        self.monotonic = monotonic
        self.stream_hz = stream_hz
        self.state = VehicleState()
        self.info: VehicleInfo | None = None
        self.link_lost = False
        self.setpoints_sent = 0
        self._hb_sent = -math.inf
        self._acks: dict[int, int] = {}
        self.flight = Flight(self, monotonic=monotonic, sleep=sleep, name=name or self.peer.addr)

    # --- what the vehicle says ----------------------------------------------------------------

    @property
    def pos_enu_m(self) -> np.ndarray | None:
        return self.state.pos_enu_m

    @property
    def vel_enu_mps(self) -> np.ndarray | None:
        return self.state.vel_enu_mps

    def position_fresh(self) -> bool:
        """Whether the autopilot's position is current (a LOCAL_POSITION_NED within
        ``POSITION_FRESH_S``): a dead or silent autopilot's last position is not where it is."""
        return self.state.pos_enu_m is not None and self.monotonic() - self.state.position_s <= POSITION_FRESH_S

    @property
    def in_control(self) -> bool:
        return self.flight.in_control

    @property
    def reguides(self) -> int:
        return self.flight.reguides

    def _heartbeat(self) -> None:
        self._hb_sent = self.monotonic()
        self.peer.send(self.peer.mav.heartbeat_encode(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID,
                                                      0, 0, mavlink.MAV_STATE_ACTIVE))

    def _take(self, m) -> None:
        st, kind, now = self.state, m.get_type(), self.monotonic()
        if st.sysid is not None and m.get_srcSystem() != st.sysid and kind != "HEARTBEAT":
            return  # another system on a shared link (a radio, a GCS)
        if kind == "HEARTBEAT":
            if m.autopilot == mavlink.MAV_AUTOPILOT_INVALID or (st.sysid is not None and m.get_srcSystem() != st.sysid):
                return  # a GCS or another companion, not our autopilot
            st.sysid, st.mav_type, st.autopilot = m.get_srcSystem(), m.type, m.autopilot
            st.heartbeat_s = now
            st.armed = bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            st.custom_mode, st.system_status = m.custom_mode, m.system_status
            if self.link_lost:
                log.warning("vehicle %s: link back", self.peer.addr)
                self.link_lost = False
        elif kind == "LOCAL_POSITION_NED":
            pos, vel = ned_to_enu((m.x, m.y, m.z)), ned_to_enu((m.vx, m.vy, m.vz))
            if np.all(np.isfinite(pos)) and np.all(np.isfinite(vel)):
                st.pos_enu_m, st.vel_enu_mps, st.position_s = pos, vel, now
        elif kind == "GLOBAL_POSITION_INT":
            st.relative_alt_m = m.relative_alt / 1000.0
        elif kind == "GPS_RAW_INT":
            st.gps_fix_type = m.fix_type
        elif kind == "EKF_STATUS_REPORT":
            st.ekf_flags = m.flags
        elif kind == "EXTENDED_SYS_STATE":
            st.landed_state = m.landed_state
        elif kind == "STATUSTEXT":
            text = m.text if isinstance(m.text, str) else bytes(m.text).decode(errors="replace")
            st.texts = (st.texts + [text.rstrip("\x00")])[-MAX_TEXTS:]
            log.info("vehicle %s says: %s", self.peer.addr, st.texts[-1])
        elif kind == "COMMAND_ACK":
            self._acks[m.command] = m.result

    def take(self, limit: int | None) -> int:
        """Lockstep's counted read: at most ``limit`` messages (None: all there are), taken in."""
        got = self.peer.take(limit)
        for m in got:
            self._take(m)
        self.peer.inbox.clear()
        return len(got)

    def use_clock(self, clock, *, gated: bool) -> None:
        """Time the link's watch on ``clock`` (lockstep: mission time, so a slow host is no lost
        link; real time again after the mission), every timer restarted now; ``gated``: only
        ``take`` reads the link."""
        now = clock()
        self.monotonic = self.flight.monotonic = clock
        st = self.state
        st.heartbeat_s = now if st.heartbeat_s > -math.inf else st.heartbeat_s
        st.position_s = now if st.position_s > -math.inf else st.position_s
        self._hb_sent = now
        self.peer.gated = gated

    def poll(self) -> None:
        """Read what has arrived, then let the flight logic look at it; a lost link is
        reported and retried, never raised."""
        now = self.monotonic()
        for m in self.peer.poll(0.0):
            self._take(m)
        self.peer.inbox.clear()
        if now - self.state.heartbeat_s > LINK_LOST_S and not self.link_lost and self.state.heartbeat_s > -math.inf:
            log.warning("vehicle %s: no heartbeat for %.1f s, retrying", self.peer.addr, now - self.state.heartbeat_s)
            self.link_lost = True
        if now - self._hb_sent >= HEARTBEAT_EVERY_S:
            self._heartbeat()  # 1 Hz companion heartbeat; also (re)opens a udpout link
        if self.flight.phase in ("ready", "yielded"):
            self.flight.watch()

    # --- commands -----------------------------------------------------------------------------

    def command(self, cmd: int, *params: float, timeout_s: float = 3.0) -> int | None:
        """COMMAND_LONG to the vehicle; its result, or None without an answer. ``timeout_s = 0``:
        send and do not wait."""
        p = list(params) + [0.0] * (7 - len(params))
        self._acks.pop(cmd, None)
        self.peer.send(self.peer.mav.command_long_encode(self.state.sysid or 0, 1, cmd, 0, *p))
        deadline = self.monotonic() + timeout_s
        real_deadline = time.monotonic() + timeout_s  # also in real time: a clock that stands still ends it too
        while timeout_s > 0:
            for m in self.peer.poll(min(0.05, max(0.0, deadline - self.monotonic()))):
                self._take(m)
            self.peer.inbox.clear()
            if cmd in self._acks:
                return self._acks.pop(cmd)
            if self.monotonic() >= deadline or time.monotonic() >= real_deadline:
                break
        return None

    def connect(self, timeout_s: float = 10.0) -> VehicleInfo:
        """Until the autopilot's heartbeat (sending the companion's own, which opens a UDP link)."""
        deadline = self.monotonic() + timeout_s
        while self.monotonic() < deadline:
            self._heartbeat()
            t_end = min(deadline, self.monotonic() + 0.5)
            while self.monotonic() < t_end and self.state.heartbeat_s == -math.inf:
                for m in self.peer.poll(0.05):
                    self._take(m)
                self.peer.inbox.clear()
            if self.state.heartbeat_s > -math.inf:
                st = self.state
                self.info = VehicleInfo(st.sysid, st.mav_type, st.autopilot)
                return self.info
        raise VehicleError(f"no heartbeat from the vehicle at {self.peer.addr} within {timeout_s:g} s")

    def request_streams(self) -> None:
        """Position at the agent's rate; the state messages the flight logic reads at 2 Hz."""
        for mid, hz in ((mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, self.stream_hz),
                        (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, self.stream_hz),
                        (mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 2.0)):
            result = self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mid, 1e6 / hz, timeout_s=1.0)
            if result != mavlink.MAV_RESULT_ACCEPTED:
                log.info("vehicle %s: message %d at %g Hz: %s", self.peer.addr, mid, hz, result)

    def prepare(self, start_enu_m, take_off_alt_m: float, timeout_s: float = 120.0) -> None:
        """Streams, mode, arming, take-off (the flight state machine); ready for ``send_setpoint``."""
        if self.info is None:
            self.connect()
        self.request_streams()
        self.flight.prepare(start_enu_m, take_off_alt_m, timeout_s)

    # --- targets ------------------------------------------------------------------------------

    def send_target(self, pos_enu_m, vel_enu_mps) -> None:
        """One SET_POSITION_TARGET_LOCAL_NED (position and velocity), whatever the phase.

        ArduRover drops the velocity of a target that carries a position too
        (Rover/GCS_MAVLink_Rover.cpp) and drives to the point at its cruise speed, so a moving
        target is always ahead of it (1.7 m behind its plan on paper 7.2): a rover is sent
        what it executes, a velocity (the plan's feed-forward plus the agent's correction
        toward the target), and a place to stop at when the target stands still, when the
        mission says so for it (``vehicles[].mavlink.rover_targets: velocity``; not the default:
        on the simulated rover, which flies position and velocity, the kill-and-restart scenario
        came 0.398 m from the obstacle with it against 0.678 m without)."""
        mask = POS_VEL_MASK
        if self.rover_velocity and self._ardurover() and self.position_fresh():
            here = np.asarray(self.state.pos_enu_m, dtype=float)
            ff = np.asarray(vel_enu_mps, dtype=float)
            cmd = ff + ROVER_GAIN_PER_S * (np.asarray(pos_enu_m, dtype=float) - here)
            cmd[2] = 0.0
            speed, top = float(np.linalg.norm(cmd)), max(2.0 * float(np.linalg.norm(ff[:2])), ROVER_APPROACH_MPS)
            if speed < ROVER_STILL_MPS:
                mask = POS_MASK  # there and not moving: stop (its own WP_RADIUS would stop it 2 m short)
            else:
                mask, vel_enu_mps = VEL_MASK, cmd * min(1.0, top / speed)
        p, v = enu_to_ned(pos_enu_m), enu_to_ned(vel_enu_mps)
        self.peer.send(self.peer.mav.set_position_target_local_ned_encode(
            0, self.state.sysid or 0, 1, mavlink.MAV_FRAME_LOCAL_NED, mask, *p, *v, 0, 0, 0, 0, 0))
        self.setpoints_sent += 1

    def _ardurover(self) -> bool:
        st = self.state
        return st.mav_type == mavlink.MAV_TYPE_GROUND_ROVER and not st.px4

    def send_setpoint(self, pos_enu_m, vel_enu_mps) -> None:
        """The mission's target, only while the vehicle is the agent's to command."""
        if self.flight.in_control:
            self.flight.target(pos_enu_m, vel_enu_mps)
        elif self.flight.phase == "yielded" and self.state.px4 and self.state.pos_enu_m is not None:
            # PX4 takes OFFBOARD back only while targets stream: a still one, where it is, so a
            # pilot or a GCS can hand it back; outside OFFBOARD PX4 flies none of them
            self.flight.target(self.state.pos_enu_m, (0.0, 0.0, 0.0))

    def finish(self, at_end: str = "hold") -> None:
        self.flight.finish(at_end)

    def close(self) -> None:
        self.peer.close()
