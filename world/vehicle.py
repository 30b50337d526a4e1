"""A MAVLink 2 simulated vehicle, SITL-like: one system per vehicle on its own UDP endpoint, plus
a second endpoint for a ground control station. Every byte goes through pymavlink.

It presents itself as ArduPilot (Copter for the multirotor model, Rover for the ground robot):
honest HEARTBEAT (type, autopilot, base mode, custom mode, system status), SYS_STATUS, ATTITUDE,
LOCAL_POSITION_NED and GLOBAL_POSITION_INT streams whose rates MAV_CMD_SET_MESSAGE_INTERVAL
changes for the link it came on, MAV_CMD_REQUEST_MESSAGE (AUTOPILOT_VERSION included), arming rules, takeoff, mode
changes, SET_POSITION_TARGET_LOCAL_NED honouring type_mask and frame, parameters, a failsafe on
lost setpoints, and optional MAVLink 2 signing. Bad input is counted, never acted on.

Port convention (like ArduPilot SITL's ``-I`` instances): vehicle ``i`` listens for its
companion computer on UDP ``14560 + 10 i`` and for a GCS on ``14561 + 10 i``; the vehicle
answers whoever last sent to each endpoint ("udpin").
"""

from __future__ import annotations

import math
import select
import logging
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from pymavlink.dialects.v20 import ardupilotmega as mavlink  # the MAVLink 2 codec

from coordination.geo import DEFAULT_HOME  # noqa: F401  (re-exported for callers)
from coordination.tracking import Dynamics, Limits, Setpoint, _wrap  # noqa: F401  (Limits: re-exported for callers)
from records.run_dir import TRUTH_COLUMNS as RECORD_TRUTH_COLUMNS, CsvRecorder, fmt
from mavlinkio.codec import drop_partial_frame
from mavlinkio.signing import SigningState, signed_codec, stamp
from fleetlink.lockstep import DRAIN, FLUSH_S, READY, Owed, to_port, to_vehicle

log = logging.getLogger("pacekeeper.vehicle")

PORT_BASE = 14560
HELD_SERVICE_AFTER_S = 0.3  # real seconds without a tick: the clock is held, a restarting agent answered
COPTER_MODES = {"STABILIZE": 0, "GUIDED": 4, "LOITER": 5, "RTL": 6, "LAND": 9, "BRAKE": 17}
ROVER_MODES = {"MANUAL": 0, "HOLD": 4, "GUIDED": 15, "RTL": 11}
# PX4 packs custom_mode as main_mode << 16 | sub_mode << 24 (px4_custom_mode.h); OFFBOARD plays
# the role of GUIDED here, AUTO.LOITER that of HOLD/BRAKE.
PX4_MODES = {"MANUAL": 1 << 16, "ALTCTL": 2 << 16, "POSCTL": 3 << 16, "GUIDED": 6 << 16,
             "TAKEOFF": (4 << 16) | (2 << 24), "HOLD": (4 << 16) | (3 << 24), "MISSION": (4 << 16) | (4 << 24),
             "RTL": (4 << 16) | (5 << 24), "LAND": (4 << 16) | (6 << 24)}
PX4_MODES_ALIASES = {"BRAKE": "HOLD"}
PX4_OFFBOARD_NEEDS_SETPOINTS_S = 0.5  # PX4 refuses OFFBOARD unless setpoints are already streaming
EARTH_RADIUS_M = 6_378_137.0
SETPOINT_POS_LIMIT_M = 1e4
SETPOINT_VEL_LIMIT_MPS = 50.0
ARRIVED_M = 0.3  # RTL legs and take-off: close enough to the leg's end
DEFAULT_INTERVALS_S = {  # message id -> interval [vehicle seconds]; inf: only on request
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 0.1,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 0.1,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.2,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 1.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT: 1.0,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: math.inf,
}
STREAMABLE = set(DEFAULT_INTERVALS_S)
POSITION_MESSAGES = {mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                     mavlink.MAVLINK_MSG_ID_HOME_POSITION}

# type_mask bits of SET_POSITION_TARGET_LOCAL_NED (POSITION_TARGET_TYPEMASK)
IGNORE_POS = 0b111
IGNORE_VEL = 0b111 << 3
IGNORE_ACC = 0b111 << 6
FORCE_SET = 1 << 9
IGNORE_YAW = 1 << 10
IGNORE_YAW_RATE = 1 << 11
FRAMES = (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_OFFSET_NED, mavlink.MAV_FRAME_BODY_NED,
          mavlink.MAV_FRAME_BODY_OFFSET_NED)
GLOBAL_FRAMES_RELATIVE = (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
GLOBAL_FRAMES_AMSL = (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT)
# the parameters each command needs (1-based); every other one may be NaN, "unused", as the
# MAVLink command protocol says (MAVSDK fills them so, PX4's own tools too)
NEEDED_PARAMS = {
    mavlink.MAV_CMD_COMPONENT_ARM_DISARM: (1,),
    mavlink.MAV_CMD_DO_SET_MODE: (1, 2),
    mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: (1, 2),
    mavlink.MAV_CMD_REQUEST_MESSAGE: (1,),
}


def port_for(index: int, gcs: bool = False) -> int:
    return PORT_BASE + 10 * index + (1 if gcs else 0)


@dataclass
class Counters:
    received: int = 0
    bad_data: int = 0  # malformed frames, bad CRC
    unknown_id: int = 0
    bad_signature: int = 0  # unsigned or wrongly signed while signing is on
    wrong_target: int = 0
    bad_setpoint: int = 0  # NaN, absurd, unsupported frame
    ignored_setpoint: int = 0  # valid but not accepted in this mode/state
    setpoints: int = 0
    commands: int = 0

    def as_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class Param:
    value: float
    lo: float
    hi: float


def _rot_yaw(v: np.ndarray, yaw: float) -> np.ndarray:
    """A body-frame (forward, right, down) vector in NED, rotated by the heading only."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])


class Autopilot:
    """The vehicle's autopilot logic: no sockets, time passed in (vehicle seconds).

    ``flavour`` ``ardupilot`` (Copter for the multirotor model, Rover for the ground one) or
    ``px4``; what each behaviour follows in the autopilots' sources is in docs/mavlink.md."""

    def __init__(self, sysid: int, model: str, limits: Limits, home_lat_deg: float, home_lon_deg: float,
                 home_alt_m: float, start_pos_ned_m=(0.0, 0.0, 0.0), setpoint_timeout_s: float = 1.0,
                 flavour: str = "ardupilot", ekf_init_s: float = 0.0):
        if model not in ("multirotor", "ground"):
            raise ValueError(f"unknown vehicle model {model!r}")
        if flavour not in ("ardupilot", "px4"):
            raise ValueError(f"unknown autopilot flavour {flavour!r}")
        self.sysid, self.model, self.flavour = sysid, model, flavour
        if flavour == "px4":
            self.modes = dict(PX4_MODES)
            self.mode = "MANUAL" if model == "ground" else "POSCTL"
        else:
            self.modes = COPTER_MODES if model == "multirotor" else ROVER_MODES
            self.mode = "STABILIZE" if model == "multirotor" else "MANUAL"
        self.armed = False
        self.failsafe = False
        self.dyn = Dynamics(model, limits, start_pos_ned_m)
        self.origin = (home_lat_deg, home_lon_deg, home_alt_m)  # the local frame's origin (EKF origin)
        self.home_ned = np.array(start_pos_ned_m, dtype=float)  # set again at arming, as ArduPilot and PX4 do
        self.setpoint: Setpoint | None = None
        self.last_setpoint_s = -math.inf
        self.takeoff_alt_m: float | None = None  # in a take-off (ArduCopter's sub-mode, PX4's AUTO.TAKEOFF)
        self.rtl_leg: str | None = None  # climb | return | land
        self._rtl_down: float | None = None  # the return leg's altitude (NED down)
        self.reposition: np.ndarray | None = None  # PX4 Hold's target after DO_REPOSITION
        self.landed_since_s: float | None = 0.0  # armed on the ground since (ArduCopter's auto-disarm)
        self.ekf_init_s = float(ekf_init_s)
        self.boot_s = 0.0
        self.now_s = 0.0
        self.intervals = dict(DEFAULT_INTERVALS_S)
        if flavour == "px4":
            self.intervals[mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT] = math.inf  # ArduPilot's message
        self.next_due = {mid: 0.0 for mid in self.intervals}
        self.counters = Counters()
        self.status_texts: list[str] = []
        self.gcs_heartbeat_s: float | None = None  # the last heartbeat from the GCS (SYSID_MYGCS)
        self.mission_items: list = []  # stored MISSION_ITEM_INTs (ArduPilot: item 0 is home)
        self.params = {
            "PK_MAX_SPEED": Param(limits.max_speed_mps, 0.01, 50.0),
            "PK_MAX_ACCEL": Param(limits.max_accel_mps2, 0.01, 50.0),
            "PK_MAX_YAWRATE": Param(limits.max_yaw_rate_radps, 0.01, 20.0),
            "SR_POSITION_HZ": Param(10.0, 0.0, 100.0),
            "SR_ATTITUDE_HZ": Param(10.0, 0.0, 100.0),
        }
        if flavour == "px4":
            self.params.update({
                "COM_OF_LOSS_T": Param(setpoint_timeout_s, 0.0, 60.0),  # offboard loss -> Hold
                "MIS_TAKEOFF_ALT": Param(2.5, 0.0, 100.0),  # m
                "RTL_RETURN_ALT": Param(60.0, 0.0, 500.0),  # m
                "MPC_LAND_SPEED": Param(0.7, 0.1, 5.0),  # m/s
                "NAV_DLL_ACT": Param(0.0, 0.0, 6.0),  # data-link loss: 0 off, 2 Hold, 3 RTL, 4 Land
                "COM_DL_LOSS_T": Param(10.0, 1.0, 300.0),  # s
                "COM_DISARM_PRFLT": Param(10.0, -1.0, 20.0),  # s armed on the ground before disarming
            })
        else:
            self.params.update({
                "GUID_TIMEOUT": Param(setpoint_timeout_s, 0.05, 60.0),  # s: velocity targets then lapse
                "DISARM_DELAY": Param(10.0, 0.0, 127.0),  # s landed and armed before disarming (Copter)
                "RTL_ALT": Param(1500.0, 30.0, 300000.0),  # cm
                "LAND_SPEED": Param(50.0, 30.0, 200.0),  # cm/s
                "FS_GCS_ENABLE": Param(0.0, 0.0, 7.0),  # 0 off, 1 RTL, 5 Land (Copter's values)
                "FS_GCS_TIMEOUT": Param(5.0, 2.0, 120.0),  # s
                "SYSID_MYGCS": Param(255.0, 1.0, 255.0),
            })

    # --- identity --------------------------------------------------------------------------

    @property
    def mav_type(self) -> int:
        return mavlink.MAV_TYPE_QUADROTOR if self.model == "multirotor" else mavlink.MAV_TYPE_GROUND_ROVER

    @property
    def px4(self) -> bool:
        return self.flavour == "px4"

    def base_mode(self) -> int:
        m = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            m |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if self.mode == "GUIDED":
            m |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        return m

    def system_status(self) -> int:
        if self.failsafe:
            return mavlink.MAV_STATE_CRITICAL
        return mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY

    @property
    def ekf_ready(self) -> bool:
        return self.now_s >= self.ekf_init_s

    @property
    def on_ground(self) -> bool:
        return self.model == "ground" or not self.dyn.flying

    def landed_state(self) -> int:
        if self.model == "ground":
            return mavlink.MAV_LANDED_STATE_ON_GROUND
        if self.mode == "LAND" or self.rtl_leg == "land":
            return mavlink.MAV_LANDED_STATE_LANDING if self.dyn.flying else mavlink.MAV_LANDED_STATE_ON_GROUND
        if self.takeoff_alt_m is not None:
            return mavlink.MAV_LANDED_STATE_TAKEOFF
        return mavlink.MAV_LANDED_STATE_IN_AIR if self.dyn.flying else mavlink.MAV_LANDED_STATE_ON_GROUND

    def _say(self, text: str) -> None:
        self.status_texts.append(text)

    # --- commands ---------------------------------------------------------------------------

    @property
    def autopilot_id(self) -> int:
        return mavlink.MAV_AUTOPILOT_PX4 if self.px4 else mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA

    def mode_named(self, custom_mode: int) -> str | None:
        for k, v in self.modes.items():
            if v == custom_mode:
                return k
        return None

    def set_mode(self, custom_mode: int) -> int:
        name = self.mode_named(custom_mode)
        if name is None:
            return mavlink.MAV_RESULT_DENIED
        return self.enter(name)

    def enter(self, name: str) -> int:
        """Switch to a mode by its name, with the autopilot's own conditions."""
        if self.px4 and name == "GUIDED" and self.now_s - self.last_setpoint_s > PX4_OFFBOARD_NEEDS_SETPOINTS_S:
            return mavlink.MAV_RESULT_DENIED  # PX4: OFFBOARD only with a setpoint stream
        if name in ("RTL", "LAND") and not self.armed and self.px4:
            return mavlink.MAV_RESULT_DENIED  # PX4 refuses them on the ground; ArduPilot just switches
        if name == "LAND" and self.model != "multirotor":
            return mavlink.MAV_RESULT_DENIED
        self.mode = name
        self.failsafe = False  # a mode chosen by the operator ends the failsafe's
        self.takeoff_alt_m = None if name != "TAKEOFF" else self.takeoff_alt_m
        self.rtl_leg = "climb" if name == "RTL" else None
        self._rtl_down = None
        self.reposition = None
        if name == "GUIDED":
            self.setpoint = None  # holds where it is until the first target
            if self.px4:
                self.last_setpoint_s = self.now_s
        return mavlink.MAV_RESULT_ACCEPTED

    def _arm(self, p: list) -> int:
        if p[0] == 1.0:
            if self.armed:
                return mavlink.MAV_RESULT_ACCEPTED
            if not self.ekf_ready:
                self._say("PreArm: EKF3 waiting for GPS" if not self.px4 else "Preflight Fail: No valid position")
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED if self.px4 else mavlink.MAV_RESULT_FAILED
            if self.mode in ("LAND", "RTL", "BRAKE"):  # modes that do not allow arming
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED if self.px4 else mavlink.MAV_RESULT_FAILED
            if self.failsafe:
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            self.armed = True
            self.home_ned = self.dyn.pos.copy()  # home is where it armed
            self.landed_since_s = self.now_s
            return mavlink.MAV_RESULT_ACCEPTED
        if p[0] == 0.0:
            if not self.on_ground and p[1] != 21196.0:  # 21196: the forced-disarm magic number
                # PX4's Commander answers any refused arming transition TEMPORARILY_REJECTED
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED if self.px4 else mavlink.MAV_RESULT_FAILED
            self._disarm("disarmed by command")
            return mavlink.MAV_RESULT_ACCEPTED
        return mavlink.MAV_RESULT_DENIED

    def _disarm(self, why: str) -> None:
        self.armed = False
        if self.model == "multirotor" and self.on_ground:
            self.dyn.pos[2], self.dyn.vel[:] = 0.0, 0.0  # motors off: on the ground
        self.failsafe = False  # landing and disarming end a failsafe
        self.takeoff_alt_m, self.rtl_leg, self.reposition = None, None, None
        self.setpoint = None
        self._say(f"Disarming motors ({why})")

    def _takeoff(self, p: list) -> int:
        if self.model != "multirotor":
            return mavlink.MAV_RESULT_UNSUPPORTED
        if not self.armed:
            return mavlink.MAV_RESULT_DENIED if self.px4 else mavlink.MAV_RESULT_FAILED
        if self.px4:
            # PX4: AUTO.TAKEOFF to param7 (AMSL), never below home + MIS_TAKEOFF_ALT (Navigator's
            # Takeoff raises a lower one and says so); NaN: home + MIS_TAKEOFF_ALT
            least = self.params["MIS_TAKEOFF_ALT"].value
            home_amsl = self.origin[2] - self.home_ned[2]
            alt = max(p[6] - home_amsl, least) if math.isfinite(p[6]) else least
            if math.isfinite(p[6]) and p[6] - home_amsl < least - 0.1:
                self._say(f"Using minimum takeoff altitude: {least:.2f} m")
            self.enter("TAKEOFF")
        else:
            # ArduCopter: only in GUIDED (or a mode that takes off), param7 above home, on the ground
            if self.mode != "GUIDED" or not math.isfinite(p[6]) or not p[6] > 0:
                return mavlink.MAV_RESULT_FAILED
            if not self.on_ground:
                return mavlink.MAV_RESULT_FAILED  # already flying: ArduCopter refuses a second take-off
            alt = float(p[6])
        self.takeoff_alt_m = float(alt)
        self.setpoint = Setpoint(np.array([self.dyn.pos[0], self.dyn.pos[1], self.home_ned[2] - alt]), None, None, None)
        self.last_setpoint_s = self.now_s
        return mavlink.MAV_RESULT_ACCEPTED

    def _ned_from_global(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        lat0, lon0, _ = self.origin
        n = math.radians(lat_deg - lat0) * EARTH_RADIUS_M
        e = math.radians(lon_deg - lon0) * EARTH_RADIUS_M * math.cos(math.radians(lat0))
        return n, e

    def _reposition(self, p: list, frame: int) -> int:
        """MAV_CMD_DO_REPOSITION: lat, lon (param5, 6), altitude (param7); NaN keeps the current."""
        n, e, d = self.dyn.pos
        if math.isfinite(p[4]) and math.isfinite(p[5]):
            n, e = self._ned_from_global(p[4], p[5])
        if math.isfinite(p[6]):
            if frame in GLOBAL_FRAMES_AMSL:
                d = -(p[6] - self.origin[2])
            elif frame in GLOBAL_FRAMES_RELATIVE:
                d = self.home_ned[2] - p[6]
            else:
                return mavlink.MAV_RESULT_DENIED
        target = np.array([n, e, d if self.model == "multirotor" else 0.0])
        if not np.all(np.abs(target) < SETPOINT_POS_LIMIT_M):
            return mavlink.MAV_RESULT_DENIED
        if self.px4:  # PX4 goes to Hold and flies there
            if not self.armed:
                return mavlink.MAV_RESULT_DENIED
            self.enter("HOLD")
            self.reposition = target
            return mavlink.MAV_RESULT_ACCEPTED
        change_mode = int(p[1]) & mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE if math.isfinite(p[1]) else 0
        if self.mode != "GUIDED":
            if not change_mode:
                return mavlink.MAV_RESULT_DENIED
            self.enter("GUIDED")
        self.setpoint = Setpoint(target, None, None, None)  # a position target does not lapse
        self.last_setpoint_s = self.now_s
        return mavlink.MAV_RESULT_ACCEPTED

    def command(self, cmd: int, p: list, frame: int = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT) -> int:
        """COMMAND_LONG or COMMAND_INT (positions as degrees in params 5, 6); the MAV_RESULT."""
        self.counters.commands += 1
        p = [float(x) if x is not None else math.nan for x in p] + [math.nan] * (7 - len(p))
        if any(not math.isfinite(p[i - 1]) for i in NEEDED_PARAMS.get(cmd, ())):
            return mavlink.MAV_RESULT_DENIED
        if any(math.isinf(x) for x in p):
            return mavlink.MAV_RESULT_DENIED  # NaN means "unused"; infinity means nothing
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            return self._arm(p)
        if cmd == mavlink.MAV_CMD_NAV_TAKEOFF:
            return self._takeoff(p)
        if cmd == mavlink.MAV_CMD_NAV_LAND:
            if self.model != "multirotor":
                return mavlink.MAV_RESULT_UNSUPPORTED
            return self.enter("LAND")
        if cmd == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return self.enter("RTL")
        if cmd == mavlink.MAV_CMD_DO_REPOSITION:
            return self._reposition(p, frame)
        if cmd == mavlink.MAV_CMD_DO_SET_MODE:
            if not int(p[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return mavlink.MAV_RESULT_DENIED
            if self.px4:  # param2 main mode, param3 sub mode
                sub = int(p[2]) if math.isfinite(p[2]) else 0
                return self.set_mode((int(p[1]) << 16) | (sub << 24))
            return self.set_mode(int(p[1]))
        return mavlink.MAV_RESULT_UNSUPPORTED

    def message_interval(self, p: list) -> tuple[int, int | None, float | None]:
        """MAV_CMD_SET_MESSAGE_INTERVAL's parameters checked: (result, message id, interval in
        vehicle seconds; inf: off, None: back to the vehicle's own rate)."""
        mid = int(p[0]) if math.isfinite(p[0]) else -1
        interval_us = p[1]
        if mid not in STREAMABLE:
            return mavlink.MAV_RESULT_UNSUPPORTED, None, None
        if interval_us == -1:
            return mavlink.MAV_RESULT_ACCEPTED, mid, math.inf
        if interval_us == 0:
            return mavlink.MAV_RESULT_ACCEPTED, mid, None
        if interval_us > 0:
            return mavlink.MAV_RESULT_ACCEPTED, mid, interval_us / 1e6
        return mavlink.MAV_RESULT_DENIED, None, None

    def heartbeat_from(self, sysid: int, mav_type: int) -> None:
        """A peer's heartbeat: the GCS's keeps its data-link failsafe from triggering."""
        if mav_type == mavlink.MAV_TYPE_GCS and (self.px4 or sysid == int(self.params["SYSID_MYGCS"].value)):
            self.gcs_heartbeat_s = self.now_s

    def position_target(self, msg) -> None:
        """SET_POSITION_TARGET_LOCAL_NED: fields used or ignored as type_mask says; LOCAL_NED,
        LOCAL_OFFSET_NED (from where it is), BODY_NED and BODY_OFFSET_NED (from where it is,
        rotated by its heading), as ArduPilot reads them."""
        mask, frame = msg.type_mask, msg.coordinate_frame
        values = [msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, msg.afx, msg.afy, msg.afz]
        if frame not in FRAMES:
            self.counters.bad_setpoint += 1
            return
        pos = None if mask & IGNORE_POS == IGNORE_POS else np.array(values[0:3], dtype=float)
        vel = None if mask & IGNORE_VEL == IGNORE_VEL else np.array(values[3:6], dtype=float)
        acc = None if mask & IGNORE_ACC == IGNORE_ACC else np.array(values[6:9], dtype=float)
        used = [x for x in (pos, vel, acc) if x is not None]
        if not used or not all(np.all(np.isfinite(x)) for x in used):
            self.counters.bad_setpoint += 1
            return
        if (pos is not None and np.max(np.abs(pos)) > SETPOINT_POS_LIMIT_M) or (
                vel is not None and np.max(np.abs(vel)) > SETPOINT_VEL_LIMIT_MPS) or (
                acc is not None and np.max(np.abs(acc)) > 100.0):
            self.counters.bad_setpoint += 1
            return
        if self.px4:
            self.last_setpoint_s = self.now_s  # PX4 watches the stream, whatever the mode
        if self.mode != "GUIDED" or not self.armed:
            self.counters.ignored_setpoint += 1
            return
        if not self.px4 and self.model == "multirotor":
            # ArduCopter: a target ends the take-off sub-mode; on the ground it is not flown
            self.takeoff_alt_m = None
            if self.on_ground:
                self.setpoint = None  # the take-off's climb target is gone with its sub-mode
                self.counters.ignored_setpoint += 1
                return
        if frame in (mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED):
            pos = None if pos is None else self.dyn.pos + _rot_yaw(pos, self.dyn.yaw)
            vel = None if vel is None else _rot_yaw(vel, self.dyn.yaw)
            acc = None if acc is None else _rot_yaw(acc, self.dyn.yaw)
        elif frame == mavlink.MAV_FRAME_LOCAL_OFFSET_NED and pos is not None:
            pos = self.dyn.pos + pos
        if self.model == "ground" and pos is not None:
            pos[2] = 0.0
        self.setpoint = Setpoint(pos, vel, acc, None if mask & IGNORE_YAW else float(msg.yaw))
        self.last_setpoint_s = self.now_s
        self.counters.setpoints += 1

    def param_set(self, name: str, value: float) -> bool:
        p = self.params.get(name)
        if p is None or not math.isfinite(value) or not p.lo <= value <= p.hi:
            return False
        p.value = float(value)
        lim = self.dyn.limits
        lim.max_speed_mps = self.params["PK_MAX_SPEED"].value
        lim.max_accel_mps2 = self.params["PK_MAX_ACCEL"].value
        lim.max_yaw_rate_radps = self.params["PK_MAX_YAWRATE"].value
        for key, mid in (("SR_POSITION_HZ", mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED),
                         ("SR_ATTITUDE_HZ", mavlink.MAVLINK_MSG_ID_ATTITUDE)):
            if name == key:
                self.intervals[mid] = 1.0 / value if value > 0 else math.inf
                if mid == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
                    self.intervals[mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT] = self.intervals[mid]
        return True

    # --- time --------------------------------------------------------------------------------

    def _target_timeout_s(self) -> float:
        return self.params["COM_OF_LOSS_T" if self.px4 else "GUID_TIMEOUT"].value

    def _failsafe(self, to: str, why: str) -> None:
        self.enter(to)
        self.failsafe = True
        self._say(f"Failsafe: {why}, {to}")

    def _datalink_failsafe(self) -> None:
        if self.gcs_heartbeat_s is None or not self.armed or self.failsafe:
            return
        if self.px4:
            act, timeout = int(self.params["NAV_DLL_ACT"].value), self.params["COM_DL_LOSS_T"].value
            to = {2: "HOLD", 3: "RTL", 4: "LAND"}.get(act)
        else:
            act, timeout = int(self.params["FS_GCS_ENABLE"].value), self.params["FS_GCS_TIMEOUT"].value
            to = {1: "RTL", 5: "LAND"}.get(act) if self.model == "multirotor" else {1: "RTL", 2: "HOLD"}.get(act)
        if to is not None and self.now_s - self.gcs_heartbeat_s > timeout:
            self._failsafe(to, f"GCS heartbeat lost for {timeout:g} s")

    def _mode_setpoint(self) -> Setpoint | None:
        """What the current mode flies (None: brake and hold where it is)."""
        d = self.dyn
        if self.mode == "LAND" or self.rtl_leg == "land":
            speed = self.params["MPC_LAND_SPEED"].value if self.px4 else self.params["LAND_SPEED"].value / 100.0
            return Setpoint(None, np.array([0.0, 0.0, speed]), None, None)
        if self.mode == "RTL":
            home = self.home_ned
            if self.model == "ground":
                if np.linalg.norm(d.pos[:2] - home[:2]) < ARRIVED_M:
                    self.enter("HOLD")
                    return None
                return Setpoint(np.array([home[0], home[1], 0.0]), None, None, None)
            alt = self.params["RTL_RETURN_ALT"].value if self.px4 else self.params["RTL_ALT"].value / 100.0
            down = min(d.pos[2], home[2] - alt)  # climb to the return altitude, never descend to it
            if self.rtl_leg == "climb":
                if abs(d.pos[2] - down) < ARRIVED_M or d.pos[2] <= down:
                    self.rtl_leg, self._rtl_down = "return", down
                return Setpoint(np.array([d.pos[0], d.pos[1], down]), None, None, None)
            target = np.array([home[0], home[1], self._rtl_down if self._rtl_down is not None else down])
            if np.linalg.norm(d.pos[:2] - home[:2]) < ARRIVED_M:
                self.rtl_leg = "land"
            return Setpoint(target, None, None, None)
        if self.mode == "TAKEOFF" or (self.mode == "GUIDED" and self.takeoff_alt_m is not None):
            return self.setpoint
        if self.mode == "HOLD" and self.reposition is not None:
            return Setpoint(self.reposition, None, None, None)
        if self.mode == "GUIDED":
            sp = self.setpoint
            if sp is not None and self.now_s - self.last_setpoint_s > self._target_timeout_s() and (
                    sp.vel_ned_mps is not None or sp.acc_ned_mps2 is not None):
                # ArduPilot: velocity and acceleration lapse after GUID_TIMEOUT; a position stays
                self.setpoint = sp = (Setpoint(sp.pos_ned_m, None, None, sp.yaw_rad) if sp.pos_ned_m is not None
                                      else None)
            return sp
        return None

    def step(self, now_s: float) -> None:
        dt = max(0.0, now_s - self.now_s)
        self.now_s = now_s
        if dt == 0.0:
            return
        self._datalink_failsafe()
        if self.px4 and self.mode == "GUIDED" and self.armed and now_s - self.last_setpoint_s > self._target_timeout_s():
            # PX4: offboard loss after COM_OF_LOSS_T; its failsafe action here is Hold
            self._failsafe("HOLD", f"offboard setpoints lost for {self._target_timeout_s():g} s")
        if not self.armed:
            self.dyn.vel[:] = 0.0
            if self.model == "multirotor":
                self.dyn.pos[2] = 0.0  # motors off: on the ground
            return
        sp = self._mode_setpoint()
        if self.takeoff_alt_m is not None and -(self.dyn.pos[2] - self.home_ned[2]) >= self.takeoff_alt_m - ARRIVED_M:
            self.takeoff_alt_m = None  # take-off done: ArduCopter holds in GUIDED, PX4 goes to Hold
            if self.px4:
                self.enter("HOLD")
        self.dyn.step(sp, dt)
        if self.model == "multirotor":
            landing = self.mode == "LAND" or self.rtl_leg == "land"
            if self.on_ground and self.takeoff_alt_m is None:
                if landing:
                    self._disarm("landed")
                    return
                if self.landed_since_s is None:
                    self.landed_since_s = now_s
                delay = self.params["COM_DISARM_PRFLT" if self.px4 else "DISARM_DELAY"].value
                if delay > 0 and now_s - self.landed_since_s >= delay:
                    self._disarm(f"on the ground for {delay:g} s without taking off")
            else:
                self.landed_since_s = None

    def rebase(self, now_s: float) -> None:
        """Vehicle time becomes ``now_s`` (lockstep: mission time), every timer keeping its age and
        every stream due at once, so what follows does not depend on when the host froze it."""
        delta = now_s - self.now_s
        for name in ("now_s", "boot_s", "last_setpoint_s", "landed_since_s", "gcs_heartbeat_s", "ekf_init_s"):
            value = getattr(self, name)
            if value is not None:
                setattr(self, name, value + delta)
        self.next_due = {mid: now_s for mid in self.next_due}

    def settle(self) -> None:
        """At rest on the target it holds (lockstep's start): the residue of a real-time take-off
        and approach removed, so every run starts from the same state."""
        sp = self.setpoint
        if self.model != "multirotor":
            return  # a ground robot stands where it was placed: it never moved before the mission
        if self.armed and sp is not None and sp.pos_ned_m is not None:
            self.dyn.pos = np.array(sp.pos_ned_m, dtype=float)
        self.dyn.vel = np.zeros(3)
        self.dyn.yaw_rate = 0.0

    def due_streams(self, now_s: float) -> list[int]:
        out = []
        for mid, interval in self.intervals.items():
            if math.isfinite(interval) and now_s >= self.next_due[mid]:
                self.next_due[mid] = max(self.next_due[mid] + interval, now_s)
                if mid in POSITION_MESSAGES and not self.ekf_ready:
                    continue  # no position before the EKF has one (ArduPilot sends none without an origin)
                out.append(mid)
        return out

    def global_of(self, ned) -> tuple[int, int, int, int]:
        """(lat 1e7, lon 1e7, AMSL mm, relative-to-home mm) of a local NED point."""
        lat0, lon0, alt0 = self.origin
        n, e, d = ned
        lat = lat0 + math.degrees(n / EARTH_RADIUS_M)
        lon = lon0 + math.degrees(e / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
        return (int(round(lat * 1e7)), int(round(lon * 1e7)), int(round((alt0 - d) * 1000)),
                int(round((self.home_ned[2] - d) * 1000)))

    def global_position(self) -> tuple[int, int, int, int]:
        return self.global_of(self.dyn.pos)


TRUTH_COLUMNS = (*RECORD_TRUTH_COLUMNS, "armed", "mode")


class TruthLog:
    """The vehicle's own true state after every physics step, whatever its agent does: the record
    that safety and the summary are judged on (``parts/vehicle-<id>.csv``, ENU, stamped with the
    host's monotonic clock, which the merge maps to mission time through the announced epoch)."""

    def __init__(self, path: Path):
        self.rec = CsvRecorder(Path(path), TRUTH_COLUMNS)

    def add(self, mono_s: float, ap: "Autopilot") -> None:
        n, e, d = ap.dyn.pos
        vn, ve, vd = ap.dyn.vel
        self.rec.add((f"{mono_s:.6f}", fmt(e), fmt(n), fmt(-d), fmt(ve), fmt(vn), fmt(-vd), int(ap.armed), ap.mode))

    def flush(self) -> None:
        self.rec.flush()

    def close(self) -> None:
        self.rec.close()


def truth_path(parts: Path, vid: str) -> Path:
    return Path(parts) / f"vehicle-{vid}.csv"


@dataclass
class Endpoint:
    sock: socket.socket
    peer: tuple | None = None
    stream: bool = False  # a TCP client: bytes, not datagrams; ``peer`` is set once it said something valid
    upload: dict | None = None  # a mission upload in progress: {"count": n, "items": [...]}
    # the rates this link's peer asked for (MAV_CMD_SET_MESSAGE_INTERVAL), over the vehicle's own:
    # an autopilot keeps stream rates per link, so a ground station asking 10 Hz leaves the
    # companion computer its 50 Hz
    intervals: dict = field(default_factory=dict)  # message id -> interval [vehicle seconds]
    next_due: dict = field(default_factory=dict)


class PortOwed(Owed):
    """What a vehicle's UDP port is owed by the grants, per sender (lockstep): the grant names
    each sender's channel with its source port (``mav>SYSID:PORTNAME:SRC``)."""

    def __init__(self, server: "VehicleServer", ep: "Endpoint", prefix: str):
        super().__init__(prefix, lambda n: 0, server.monotonic)
        self.server, self.ep, self.by_source = server, ep, {}

    def drain(self) -> int:
        """Everything from before the mission; whoever sent it is a counted sender from now on
        (owed nothing until a grant says otherwise), so its tick-0 messages wait for tick 1."""
        got, seen, until = 0, set(), self.monotonic() + FLUSH_S
        if self.ep.peer is not None:
            seen.add(self.ep.peer[1])  # the peer it has been serving (its valid packets set it)
        while self.monotonic() < until:
            got += self.server._read_port(self.ep, {}, seen)
            time.sleep(0.001)
        self.by_source = {src: 0 for src in seen}
        return got

    def catch_up(self) -> None:
        self.server._read_port(self.ep, {})

    def settle(self, counts: dict, deadline_s: float, k: int | None = None) -> None:
        head = self.channel + ":"
        for channel, n in counts.items():
            if channel.startswith(head) and channel[len(head):].isdigit():
                src = int(channel[len(head):])
                self.by_source[src] = self.by_source.get(src, 0) + int(n)
        while True:
            self.server._read_port(self.ep, self.by_source)
            missing = {src: n for src, n in self.by_source.items() if n > 0}
            if not missing:
                break
            if self.monotonic() > deadline_s:
                self.short += sum(missing.values())
                log.warning("lockstep: tick %s: %s: %d messages never came", k, self.channel, sum(missing.values()))
                for src in missing:
                    self.by_source[src] = 0
                break
            time.sleep(0.0002)


class VehicleServer:
    """Sockets, codec and timing around an ``Autopilot``; run it in a thread or a process."""

    def __init__(self, autopilot: Autopilot, port: int, gcs_port: int | None = None, host: str = "127.0.0.1",
                 *, speedup: float = 1.0, rate_hz: float = 100.0, signing_key: bytes | None = None,
                 signing_state_path: Path | None = None, tcp_port: int | None = None,
                 monotonic: Callable[[], float] = time.monotonic, truth: "TruthLog | None" = None):
        self.ap = autopilot
        self.truth = truth
        self.speedup, self.rate_hz, self.monotonic = speedup, rate_hz, monotonic
        self.endpoints = [Endpoint(self._bind(host, port))]
        if gcs_port is not None:
            self.endpoints.append(Endpoint(self._bind(host, gcs_port)))
        self.port = self.endpoints[0].sock.getsockname()[1]
        self.gcs_port = self.endpoints[1].sock.getsockname()[1] if gcs_port is not None else None
        self.signing_key = signing_key
        self.signing_state = SigningState(signing_state_path)
        floor = self.signing_state.floor_ticks() if signing_key is not None else 0
        self.mav = signed_codec(autopilot.sysid, mavlink.MAV_COMP_ID_AUTOPILOT1, signing_key)
        self._floor = floor
        self.rx = {id(ep): self._rx_codec() for ep in self.endpoints}
        self.listener: socket.socket | None = None  # a TCP server, as SITL's 5760: any number of clients
        self.tcp_port = None
        if tcp_port is not None:
            self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.listener.bind((host, tcp_port))
            self.listener.listen(4)
            self.listener.setblocking(False)
            self.tcp_port = self.listener.getsockname()[1]
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = monotonic()
        self.sent = 0
        self.param_names = list(self.ap.params)
        # lockstep (fleetlink/lockstep.py): from the mission's start, the physics steps only on
        # granted ticks, and each port reads exactly what its senders sent during the tick before
        self.lockstep = None
        self._mission_started: Callable[[], bool] | None = None
        self._frozen = False
        self._counting = True  # sends while frozen are counted, but those of the held service
        self.k_done = READY - 1
        self._owed: dict = {}
        self._waiting_since: float | None = None
        self._held_peer = None
        self._held_streamed = -math.inf

    def _rx_codec(self):
        # each port parses on its own, but they share one replay table: the key's, not the port's
        return signed_codec(self.ap.sysid, mavlink.MAV_COMP_ID_AUTOPILOT1, self.signing_key, floor_ticks=self._floor,
                            share=self.mav)

    def _accept(self) -> None:
        try:
            sock, addr = self.listener.accept()
        except (BlockingIOError, InterruptedError, OSError):
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        # unsigned, a TCP client is a peer from its first byte (SITL streams at once); signed, only
        # after a genuinely signed packet, as on UDP
        ep = Endpoint(sock, peer=addr if self.signing_key is None else None, stream=True)
        self.rx[id(ep)] = self._rx_codec()
        self.endpoints.append(ep)

    def _drop(self, ep: Endpoint) -> None:
        if ep in self.endpoints:
            self.endpoints.remove(ep)
        self.rx.pop(id(ep), None)
        try:
            ep.sock.close()
        except OSError:
            pass

    @staticmethod
    def _bind(host: str, port: int) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((host, port))
        s.setblocking(False)
        return s

    def vehicle_time(self) -> float:
        return (self.monotonic() - self._t0) * self.speedup

    # --- sending ------------------------------------------------------------------------------

    def _send(self, msg, ep: Endpoint | list | None = None) -> None:
        """To one endpoint, to several (packed and signed once), or to every one."""
        stamp(self.mav)
        data = msg.pack(self.mav)
        for e in (list(self.endpoints) if ep is None else ep if isinstance(ep, list) else [ep]):
            if e.peer is None:
                continue
            try:
                if e.stream:
                    e.sock.send(data)  # a full send buffer drops this message, as a radio would
                else:
                    e.sock.sendto(data, e.peer)
                    if self._frozen and self._counting:
                        self.lockstep.sent.add(to_port(f"mav{self.ap.sysid}", e.peer[1]))
                self.sent += 1
            except BlockingIOError:
                pass
            except OSError:
                if e.stream:
                    self._drop(e)  # the TCP client went away
                # a UDP peer that went away: the next packet from it sets a new one

    def _stream(self, mid: int, ep: Endpoint | list | None = None) -> None:
        ap, m = self.ap, self.mav
        t_ms = int(ap.now_s * 1000) & 0xFFFFFFFF
        d = ap.dyn
        if mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            msg = m.heartbeat_encode(ap.mav_type, ap.autopilot_id, ap.base_mode(),
                                     ap.modes[ap.mode], ap.system_status())
        elif mid == mavlink.MAVLINK_MSG_ID_SYS_STATUS:
            sensors = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
                       | mavlink.MAV_SYS_STATUS_SENSOR_GPS)
            health = sensors
            msg = m.sys_status_encode(sensors, sensors, health, 150, 12600, 500, 90, 0, 0, 0, 0, 0, 0)
        elif mid == mavlink.MAVLINK_MSG_ID_ATTITUDE:
            msg = m.attitude_encode(t_ms, 0.0, 0.0, _wrap(d.yaw), 0.0, 0.0, d.yaw_rate)
        elif mid == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            msg = m.local_position_ned_encode(t_ms, *[float(x) for x in d.pos], *[float(x) for x in d.vel])
        elif mid == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            lat, lon, alt, rel = ap.global_position()
            hdg = int(round(math.degrees(_wrap(d.yaw)) % 360 * 100))
            msg = m.global_position_int_encode(t_ms, lat, lon, alt, rel, *[int(round(v * 100)) for v in d.vel], hdg)
        elif mid == mavlink.MAVLINK_MSG_ID_GPS_RAW_INT:
            lat, lon, alt, _ = ap.global_position()
            fix = mavlink.GPS_FIX_TYPE_3D_FIX if ap.ekf_ready else mavlink.GPS_FIX_TYPE_NO_FIX
            speed = int(round(float(np.linalg.norm(d.vel[:2])) * 100))
            msg = m.gps_raw_int_encode(int(ap.now_s * 1e6), fix, lat if ap.ekf_ready else 0, lon if ap.ekf_ready else 0,
                                       alt if ap.ekf_ready else 0, 121, 65535, speed, 65535, 10 if ap.ekf_ready else 0)
        elif mid == mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            msg = m.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED, ap.landed_state())
        elif mid == mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT:
            flags = (mavlink.EKF_ATTITUDE | mavlink.EKF_VELOCITY_HORIZ | mavlink.EKF_VELOCITY_VERT
                     | mavlink.EKF_POS_HORIZ_REL | mavlink.EKF_POS_HORIZ_ABS | mavlink.EKF_POS_VERT_ABS
                     | mavlink.EKF_PRED_POS_HORIZ_REL | mavlink.EKF_PRED_POS_HORIZ_ABS) if ap.ekf_ready else 0
            msg = m.ekf_status_report_encode(flags, 0.01, 0.01, 0.01, 0.01, 0.0)
        elif mid == mavlink.MAVLINK_MSG_ID_HOME_POSITION:
            lat, lon, alt, _ = ap.global_of(ap.home_ned)
            hn, he, hd = (float(x) for x in ap.home_ned)
            msg = m.home_position_encode(lat, lon, alt, hn, he, hd, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0)
        elif mid == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            caps = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT)
            msg = m.autopilot_version_encode(caps, (4 << 24) | (5 << 16), 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                             0, 0, 0x504B0000 + ap.sysid)
        else:
            return
        self._send(msg, ep)

    def _param_value(self, index: int, ep: Endpoint) -> None:
        name = self.param_names[index]
        self._send(self.mav.param_value_encode(name.encode(), self.ap.params[name].value,
                                               mavlink.MAV_PARAM_TYPE_REAL32, len(self.param_names), index), ep)

    # --- receiving ----------------------------------------------------------------------------

    def _handle(self, msg, ep: Endpoint) -> None:
        ap = self.ap
        c = ap.counters
        kind = msg.get_type()
        if kind == "BAD_DATA":
            reason = getattr(msg, "reason", "")
            if "signature" in str(reason).lower():
                c.bad_signature += 1
            else:
                c.bad_data += 1
            return
        if kind == "UNKNOWN" or kind.startswith("UNKNOWN"):
            c.unknown_id += 1
            return
        target = getattr(msg, "target_system", None)
        if target is not None and target not in (0, ap.sysid):
            c.wrong_target += 1
            return
        if kind == "COMMAND_LONG":
            p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
            if msg.command == mavlink.MAV_CMD_REQUEST_MESSAGE:
                mid = int(p[0]) if math.isfinite(p[0]) else -1
                supported = mid in STREAMABLE or mid == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION
                if mid in POSITION_MESSAGES and not ap.ekf_ready:
                    supported = False
                self._send(self.mav.command_ack_encode(msg.command, mavlink.MAV_RESULT_ACCEPTED if supported
                                                       else mavlink.MAV_RESULT_UNSUPPORTED if mid not in STREAMABLE
                                                       else mavlink.MAV_RESULT_TEMPORARILY_REJECTED, 0, 0,
                                                       msg.get_srcSystem(), msg.get_srcComponent()), ep)
                if supported:
                    self._stream(mid, ep)
                return
            # COMMAND_LONG altitudes: above home for ArduPilot, AMSL for PX4 (its DO_REPOSITION, NAV_TAKEOFF)
            self._command(msg, p, mavlink.MAV_FRAME_GLOBAL if ap.px4 else mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, ep)
        elif kind == "COMMAND_INT":
            # positions as integers: degrees * 1e7 in x, y for a global frame; z an altitude
            glob = msg.frame in GLOBAL_FRAMES_RELATIVE + GLOBAL_FRAMES_AMSL
            x, y = (msg.x / 1e7, msg.y / 1e7) if glob else (float(msg.x), float(msg.y))
            if glob and msg.x == 0 and msg.y == 0:
                x = y = math.nan  # 0, 0 in a global frame: "here" (the convention for unused positions)
            p = [msg.param1, msg.param2, msg.param3, msg.param4, x, y, msg.z]
            self._command(msg, p, msg.frame, ep)
        elif kind == "HEARTBEAT":
            ap.heartbeat_from(msg.get_srcSystem(), msg.type)
        elif kind.startswith("MISSION_"):
            self._mission(msg, ep)
        elif kind == "SET_MODE":
            ap.set_mode(int(msg.custom_mode))
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            ap.position_target(msg)
        elif kind == "PARAM_REQUEST_LIST":
            for i in range(len(self.param_names)):
                self._param_value(i, ep)
        elif kind == "PARAM_REQUEST_READ":
            name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else msg.param_id.decode().rstrip("\x00")
            idx = msg.param_index if msg.param_index >= 0 else (self.param_names.index(name) if name in self.param_names else -1)
            if 0 <= idx < len(self.param_names):
                self._param_value(idx, ep)
        elif kind == "PARAM_SET":
            name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else msg.param_id.decode().rstrip("\x00")
            if name in self.param_names:
                ap.param_set(name, float(msg.param_value))  # on refusal, the reply carries the old value
                self._param_value(self.param_names.index(name), ep)
        # everything else from the peers: nothing to do

    def _command(self, msg, p: list, frame: int, ep: Endpoint) -> None:
        if msg.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:  # this link's rate, not the others'
            result, mid, interval = self.ap.message_interval(p)
            if result == mavlink.MAV_RESULT_ACCEPTED:
                if interval is None:
                    ep.intervals.pop(mid, None)
                else:
                    ep.intervals[mid] = interval
                    ep.next_due[mid] = self.ap.now_s
        else:
            result = self.ap.command(msg.command, p, frame)
        self._send(self.mav.command_ack_encode(msg.command, result, 0, 0, msg.get_srcSystem(),
                                               msg.get_srcComponent()), ep)
        if self.ap.status_texts:
            self._flush_status()

    def _mission(self, msg, ep: Endpoint) -> None:
        """The mission protocol (download, upload, clear) for plain missions; fence and rally
        lists are empty. ArduPilot keeps home as item 0; PX4 does not."""
        ap, kind = self.ap, msg.get_type()
        mtype = getattr(msg, "mission_type", mavlink.MAV_MISSION_TYPE_MISSION)
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        items = ap.mission_items if mtype == mavlink.MAV_MISSION_TYPE_MISSION else []
        if kind == "MISSION_REQUEST_LIST":
            count = len(items) + (1 if not ap.px4 and mtype == mavlink.MAV_MISSION_TYPE_MISSION else 0)
            self._send(self.mav.mission_count_encode(*src, count, mtype), ep)
        elif kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            seq = msg.seq
            home = not ap.px4 and mtype == mavlink.MAV_MISSION_TYPE_MISSION
            if home and seq == 0:
                lat, lon, alt, _ = ap.global_of(ap.home_ned)
                item = (0, mavlink.MAV_FRAME_GLOBAL_INT, mavlink.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0, lat, lon,
                        alt / 1000.0)
            else:
                i = seq - (1 if home else 0)
                if not 0 <= i < len(items):
                    self._send(self.mav.mission_ack_encode(*src, mavlink.MAV_MISSION_INVALID_SEQUENCE, mtype), ep)
                    return
                item = (seq, *items[i][1:])
            self._send(self.mav.mission_item_int_encode(*src, item[0], item[1], item[2], item[3], item[4], *item[5:9],
                                                        item[9], item[10], item[11], mtype), ep)
        elif kind == "MISSION_COUNT":
            if mtype != mavlink.MAV_MISSION_TYPE_MISSION and msg.count > 0:
                self._send(self.mav.mission_ack_encode(*src, mavlink.MAV_MISSION_UNSUPPORTED, mtype), ep)
                return
            ep.upload = {"count": int(msg.count), "items": [], "type": mtype}
            if msg.count == 0:
                ap.mission_items = [] if mtype == mavlink.MAV_MISSION_TYPE_MISSION else ap.mission_items
                ep.upload = None
                self._send(self.mav.mission_ack_encode(*src, mavlink.MAV_MISSION_ACCEPTED, mtype), ep)
            else:
                self._send(self.mav.mission_request_int_encode(*src, 0, mtype), ep)
        elif kind in ("MISSION_ITEM_INT", "MISSION_ITEM") and msg.current == 2 and not ap.px4:
            # ArduPilot's "guided mode" item (MAVProxy's `guided`, Mission Planner's fly-to-here):
            # fly there in GUIDED, acknowledged with MISSION_ACK
            lat, lon = (msg.x / 1e7, msg.y / 1e7) if kind == "MISSION_ITEM_INT" else (msg.x, msg.y)
            ok = ap.mode == "GUIDED" and ap._reposition([math.nan, 0.0, 0.0, math.nan, lat, lon, msg.z],
                                                         msg.frame) == mavlink.MAV_RESULT_ACCEPTED
            self._send(self.mav.mission_ack_encode(*src, mavlink.MAV_MISSION_ACCEPTED if ok else mavlink.MAV_MISSION_ERROR,
                                                   mtype), ep)
        elif kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            up = ep.upload
            if up is None or msg.seq != len(up["items"]):
                self._send(self.mav.mission_ack_encode(*src, mavlink.MAV_MISSION_INVALID_SEQUENCE, mtype), ep)
                return
            x, y = (msg.x, msg.y) if kind == "MISSION_ITEM_INT" else (int(msg.x * 1e7), int(msg.y * 1e7))
            up["items"].append((msg.seq, msg.frame, msg.command, msg.current, msg.autocontinue, msg.param1,
                                msg.param2, msg.param3, msg.param4, x, y, msg.z))
            if len(up["items"]) < up["count"]:
                self._send(self.mav.mission_request_int_encode(*src, len(up["items"]), mtype), ep)
                return
            stored = up["items"][1:] if not ap.px4 else up["items"]  # ArduPilot: item 0 is home
            ap.mission_items = list(stored)
            ep.upload = None
            self._send(self.mav.mission_ack_encode(*src, mavlink.MAV_MISSION_ACCEPTED, mtype), ep)
        elif kind == "MISSION_CLEAR_ALL":
            if mtype in (mavlink.MAV_MISSION_TYPE_MISSION, mavlink.MAV_MISSION_TYPE_ALL):
                ap.mission_items = []
            self._send(self.mav.mission_ack_encode(*src, mavlink.MAV_MISSION_ACCEPTED, mtype), ep)
        # MISSION_ACK, MISSION_SET_CURRENT...: nothing to do

    def _receive(self, ep: Endpoint) -> None:
        parser = self.rx[id(ep)]
        while True:
            try:
                if ep.stream:
                    data, addr = ep.sock.recv(65535), ep.sock.getpeername()
                    if not data:
                        self._drop(ep)  # the client closed its end
                        return
                else:
                    data, addr = ep.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                if ep.stream:
                    self._drop(ep)
                return
            self.ap.counters.received += 1
            if ep.stream:  # a stream: frames span reads, nothing is dropped at a read's end
                try:
                    msgs = parser.parse_buffer(data) or []
                except Exception:
                    msgs = []
                    self.ap.counters.bad_data += 1
                self._take(msgs, ep, addr)
                continue
            try:
                msgs = parser.parse_buffer(data) or []
            except Exception:  # pymavlink raises on some malformed input even in robust mode
                msgs = []
                self.ap.counters.bad_data += 1
            if drop_partial_frame(parser):
                self.ap.counters.bad_data += 1
            self._take(msgs, ep, addr)

    def _take(self, msgs: list, ep: Endpoint, addr) -> None:
        for msg in msgs:
            if msg.get_type() != "BAD_DATA":
                # telemetry goes only where a valid (with signing: a genuinely signed) packet
                # came from; a stray datagram cannot redirect it
                ep.peer = addr
            self._handle(msg, ep)

    def _flush_status(self) -> None:
        while self.ap.status_texts:
            text = self.ap.status_texts.pop(0)
            self._send(self.mav.statustext_encode(mavlink.MAV_SEVERITY_CRITICAL, text.encode()[:50]))

    def receive(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` real seconds for packets and handle what came."""
        socks = [ep.sock for ep in self.endpoints] + ([self.listener] if self.listener is not None else [])
        ready, _, _ = select.select(socks, [], [], max(0.0, timeout_s))
        if self.listener is not None and self.listener in ready:
            self._accept()
        for ep in list(self.endpoints):
            if ep.sock in ready:
                self._receive(ep)

    def poll(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` real seconds for packets, handle them, step and stream."""
        self.receive(timeout_s)
        now = self.vehicle_time()
        self.ap.step(now)
        if self.truth is not None and self.lockstep is None:  # in lockstep, mission time stamps it
            self.truth.add(self.monotonic(), self.ap)
        self._after_step(now)

    def _after_step(self, now: float) -> None:
        """Status texts and the streams due at vehicle time ``now``."""
        if self.ap.status_texts:
            self._flush_status()
        due = self.ap.due_streams(now)  # on the vehicle's own rates
        wanted: dict[int, list] = {}  # message id -> the endpoints it is due on now
        for ep in list(self.endpoints):
            if ep.peer is None:
                continue
            for mid in due:
                if mid not in ep.intervals:
                    wanted.setdefault(mid, []).append(ep)
            for mid, interval in ep.intervals.items():  # the rates this link asked for
                if math.isfinite(interval) and now >= ep.next_due.get(mid, 0.0):
                    ep.next_due[mid] = max(ep.next_due.get(mid, now) + interval, now)
                    if mid in POSITION_MESSAGES and not self.ap.ekf_ready:
                        continue  # no position before the EKF has one, as on the vehicle's own rates
                    wanted.setdefault(mid, []).append(ep)
        for mid, eps in wanted.items():
            self._stream(mid, eps)  # packed once for all the links it is due on
        if self.signing_key is not None:
            self.signing_state.save(self._codecs())

    def _codecs(self) -> list:
        return [self.mav, *self.rx.values()]

    def use_lockstep(self, clock, mission_started: Callable[[], bool]) -> None:
        """Step on ``clock``'s grants once ``mission_started()`` (the epoch is announced: every
        agent holds its vehicle), real time before that and after the last tick."""
        self.lockstep, self._mission_started = clock, mission_started
        for name, ep in zip(("companion", "gcs"), self.endpoints[:2]):
            self._owed[id(ep)] = PortOwed(self, ep, to_vehicle(self.ap.sysid, name))

    def _read_port(self, ep: Endpoint, owed: dict, seen: set | None = None) -> int:
        """Lockstep's counted read of one UDP port: each sender's datagrams until what it is owed
        (``owed``: source port -> messages, decremented), a sender owed nothing (an agent that
        restarts, not counting yet; an outsider) read and answered as it comes, and a counted
        sender's next datagram, beyond what it is owed, left for the next tick (MSG_PEEK)."""
        taken = 0
        while True:
            try:
                _, addr = ep.sock.recvfrom(1, socket.MSG_PEEK)
            except (BlockingIOError, InterruptedError, OSError):
                return taken
            counted = addr[1] in owed
            if counted and owed[addr[1]] <= 0:
                return taken
            try:
                data, addr = ep.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError, OSError):
                return taken
            self.ap.counters.received += 1
            parser = self.rx[id(ep)]
            try:
                msgs = parser.parse_buffer(data) or []
            except Exception:
                msgs = []
                self.ap.counters.bad_data += 1
            if drop_partial_frame(parser):
                self.ap.counters.bad_data += 1
            if seen is not None and any(m.get_type() != "BAD_DATA" for m in msgs):
                seen.add(addr[1])  # a sender of valid (with signing: genuinely signed) messages
            if counted:
                n = sum(1 for m in msgs if m.get_type() != "BAD_DATA")
                owed[addr[1]] -= n
                taken += n
            self._take(msgs, ep, addr)

    def _freeze(self) -> None:
        """The mission starts: settle on the held target, vehicle time becomes mission time 0,
        and report ready; the physics waits for the clock from now on."""
        self.ap.settle()
        self.ap.rebase(0.0)
        if self.truth is not None:
            self.truth.add(0.0, self.ap)  # where it is at mission time 0
        for ep in self.endpoints:
            ep.next_due = {mid: 0.0 for mid in ep.next_due}
        self._frozen = True
        self.k_done = READY
        self.lockstep.report(READY)

    def _start_up_tick(self, k: int) -> None:
        """``DRAIN``: what came before the mission is read (and acted on: the last hold setpoints);
        ``PRIME``: where it is, to every peer, counted, so tick 0 starts from it everywhere."""
        if k == DRAIN:
            for ep in self.endpoints:
                if id(ep) in self._owed:
                    self._owed[id(ep)].drain()
                elif ep.stream:
                    self._receive(ep)
        else:
            self._stream(mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, [ep for ep in self.endpoints if ep.peer is not None])
        self.k_done = k
        self.lockstep.report(k)

    def _thaw(self) -> None:
        """After the last tick: real time again, from where mission time left the vehicle."""
        self._frozen = False
        self._t0 = self.monotonic() - self.ap.now_s / self.speedup

    def _lockstep_tick(self, k: int) -> None:
        clock = self.lockstep
        clock.settle([self._owed[id(ep)] for ep in self.endpoints if id(ep) in self._owed], k)
        if self.listener is not None:  # a TCP client (MAVProxy, MAVSDK) is read as it comes: not counted
            self._accept()
            for ep in [e for e in self.endpoints if e.stream]:
                self._receive(ep)
        dt = clock.dt_s
        t_end = (k + 1) * dt
        start = self.ap.now_s
        # rate_hz sub-steps a tick; after ticks this vehicle missed, every sub-step of the gap
        steps = max(1, round(dt * self.rate_hz)) * max(1, round((t_end - start) / dt))
        for j in range(1, steps + 1):
            now = t_end if j == steps else start + (t_end - start) * j / steps
            self.ap.step(now)
            if self.truth is not None:
                self.truth.add(now, self.ap)
        self._after_step(t_end)
        if self.truth is not None:
            # on disk before the tick is reported: the last tick's rows are there when the ground
            # station merges, which in a deployment it does while the vehicles still run
            self.truth.flush()
        self.k_done = k
        clock.report(k)

    def _serve_lockstep(self) -> bool:
        """One pass of the lockstep loop; False once the vehicle is back in real time."""
        clock = self.lockstep
        if clock.ended and (clock.granted_k is None or self.k_done >= clock.granted_k):
            self._thaw()
            return False
        k = clock.wait_beyond(self.k_done, 0.05)
        if k is not None and k > self.k_done:
            if k < 0:
                self._start_up_tick(k)
            else:
                self._lockstep_tick(k)
            self._waiting_since = self._held_peer = None
        else:
            now = self.monotonic()
            self._waiting_since = self._waiting_since or now
            if self.k_done >= 0 and now - self._waiting_since > HELD_SERVICE_AFTER_S:
                self._held_service(now)
        return True

    def _held_service(self, now: float) -> None:
        """The clock held for a fault (an agent restarting): a companion computer that connects
        meanwhile is answered, its vehicle frozen where it is, as an autopilot answers whatever the
        physics does. What a counted sender sent stays for the tick; nothing sent here is counted."""
        ep = self.endpoints[0]
        if self._held_peer is None:
            self._held_peer = ep.peer or ("", 0)
        owed = self._owed.get(id(ep))
        # senders owed something keep their datagrams for the tick; a new one is read and answered
        self._read_port(ep, {src: 0 for src in owed.by_source} if owed is not None else {})
        if ep.peer is not None and ep.peer != self._held_peer and now - self._held_streamed >= 0.1:
            self._held_streamed = now
            self._counting = False
            try:
                mids = [mavlink.MAVLINK_MSG_ID_HEARTBEAT] + [m for m, i in self.ap.intervals.items()
                                                             if math.isfinite(i) and m != mavlink.MAVLINK_MSG_ID_HEARTBEAT]
                for mid in mids + [m for m in ep.intervals if m not in mids]:
                    self._stream(mid, [ep])
            finally:
                self._counting = True

    def serve(self, until: Callable[[], bool] | None = None) -> None:
        period = 1.0 / self.rate_hz
        next_t = self.monotonic()
        while not self._stop.is_set() and not (until and until()):
            if self._frozen:
                if not self._serve_lockstep():
                    next_t = self.monotonic()
                continue
            if self.lockstep is not None and self.k_done < READY and self._mission_started():
                self._freeze()
                continue
            now = self.monotonic()
            if now < next_t:
                # packets wake the wait, but the physics keeps its own cadence: counting a step per
                # packet ran the schedule ahead of real time (200 setpoints/s at a speed-up of 4),
                # and when the agent died the vehicle froze for as long as it had run ahead
                self.receive(next_t - now)
                continue
            self.poll(0.0)
            next_t = max(next_t + period, now)  # late: the next step at once, but never a burst

    def start(self) -> "VehicleServer":
        """Serve on a background thread (tests, or several vehicles in one process)."""
        self._stop.clear()
        self._thread = threading.Thread(target=self.serve, name=f"vehicle-{self.ap.sysid}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
            self._thread = None

    @property
    def serving(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def close(self) -> None:
        for ep in list(self.endpoints):
            ep.sock.close()
        if self.listener is not None:
            self.listener.close()
        if self.signing_key is not None:
            self.signing_state.save(self._codecs(), force=True)
        if self.truth is not None:
            self.truth.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()
        self.close()


def vehicle_from_mission(mission, vid: str, port: int, gcs_port: int | None, *, speedup: float = 1.0,
                         host: str = "127.0.0.1", run_dir: Path | None = None, signing_key: bytes | None = None,
                         signing_state_path: Path | None = None, tcp_port: int | None = None,
                         autopilot: str | None = None) -> VehicleServer:
    """A vehicle server for mission vehicle ``vid``: its ``mavlink`` section, model limits, start.
    ``signing_key`` (else the mission's ``signing_key_hex``) signs both ports; its timestamps
    persist in ``signing_state_path`` across restarts."""
    spec = mission.vehicle(vid)
    cfg = mission.mavlink(vid)
    model = cfg.get("model") or "multirotor"
    home = cfg.get("home") or {}
    m = spec.model
    limits = Limits(m.max_speed_mps if math.isfinite(m.max_speed_mps) else 2.0,
                    m.max_accel_mps2 if math.isfinite(m.max_accel_mps2) else 2.0,
                    m.max_yaw_rate_radps if math.isfinite(m.max_yaw_rate_radps) else float(cfg.get("max_yaw_rate_radps") or 2.84))
    start = spec.trajectory.position_enu_m(spec.gamma0_s)[0]
    start_ned = (start[1], start[0], 0.0)  # on the ground at the start of its path
    key_hex = cfg.get("signing_key_hex")
    ap = Autopilot(int(cfg.get("sysid") or mission.ids.index(vid) + 1), model, limits,
                   float(home.get("lat_deg", DEFAULT_HOME[0])), float(home.get("lon_deg", DEFAULT_HOME[1])),
                   float(home.get("alt_m", DEFAULT_HOME[2])), start_ned,
                   setpoint_timeout_s=float(cfg.get("setpoint_timeout_s") or 1.0),
                   flavour=autopilot or str(cfg.get("autopilot") or "ardupilot"),
                   ekf_init_s=float(cfg.get("ekf_init_s") if cfg.get("ekf_init_s") is not None else 1.0))
    if model == "ground":
        # face along the path at the start, as a robot placed on its track would
        v = spec.trajectory.velocity_enu_mps(spec.gamma0_s)[0]
        if np.linalg.norm(v[:2]) > 0:
            ap.dyn.yaw = math.atan2(v[0], v[1])  # NED heading from north: atan2(east, north)
    return VehicleServer(ap, port, gcs_port, host, speedup=speedup,
                         signing_key=signing_key or (bytes.fromhex(key_hex) if key_hex else None),
                         signing_state_path=signing_state_path, tcp_port=tcp_port,
                         truth=TruthLog(truth_path(Path(run_dir) / "parts", vid)) if run_dir is not None else None)
