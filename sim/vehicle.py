"""A MAVLink 2 simulated vehicle, SITL-like: one system per vehicle on its own UDP endpoint, plus
a second endpoint for a ground control station. Every byte goes through pymavlink.

It presents itself as ArduPilot (Copter for the multirotor model, Rover for the ground robot):
honest HEARTBEAT (type, autopilot, base mode, custom mode, system status), SYS_STATUS, ATTITUDE,
LOCAL_POSITION_NED and GLOBAL_POSITION_INT streams whose rates MAV_CMD_SET_MESSAGE_INTERVAL
changes, MAV_CMD_REQUEST_MESSAGE (AUTOPILOT_VERSION included), arming rules, takeoff, mode
changes, SET_POSITION_TARGET_LOCAL_NED honouring type_mask and frame, parameters, a failsafe on
lost setpoints, and optional MAVLink 2 signing. Bad input is counted, never acted on.

Port convention (like ArduPilot SITL's ``-I`` instances): vehicle ``i`` listens for its
companion computer on UDP ``14560 + 10 i`` and for a GCS on ``14561 + 10 i``; the vehicle
answers whoever last sent to each endpoint ("udpin").
"""

from __future__ import annotations

import math
import select
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from pymavlink.dialects.v20 import ardupilotmega as mavlink  # the MAVLink 2 codec

from coordination.geo import DEFAULT_HOME  # noqa: F401  (re-exported for callers)
from coordination.tracking import Dynamics, Limits, Setpoint, _wrap  # noqa: F401  (Limits: re-exported for callers)
from fleetlink.runtime import CsvRecorder, fmt
from mavlinkio.codec import drop_partial_frame
from mavlinkio.signing import SigningState, signed_codec, stamp

PORT_BASE = 14560
COPTER_MODES = {"STABILIZE": 0, "GUIDED": 4, "LOITER": 5, "RTL": 6, "LAND": 9, "BRAKE": 17}
ROVER_MODES = {"MANUAL": 0, "HOLD": 4, "GUIDED": 15, "RTL": 11}
# PX4 packs custom_mode as main_mode << 16 | sub_mode << 24; OFFBOARD plays the role of GUIDED,
# AUTO.LOITER that of BRAKE/HOLD, AUTO.LAND that of LAND.
PX4_MODES = {"MANUAL": 1 << 16, "POSCTL": 3 << 16, "GUIDED": 6 << 16, "BRAKE": (4 << 16) | (3 << 24),
             "HOLD": (4 << 16) | (3 << 24), "LAND": (4 << 16) | (6 << 24)}
PX4_OFFBOARD_NEEDS_SETPOINTS_S = 0.5  # PX4 refuses OFFBOARD unless setpoints are already streaming
EARTH_RADIUS_M = 6_378_137.0
SETPOINT_POS_LIMIT_M = 1e4
SETPOINT_VEL_LIMIT_MPS = 50.0
DEFAULT_INTERVALS_S = {  # message id -> interval [vehicle seconds]
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 0.1,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 0.1,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.2,
}
STREAMABLE = set(DEFAULT_INTERVALS_S)

# type_mask bits of SET_POSITION_TARGET_LOCAL_NED (POSITION_TARGET_TYPEMASK)
IGNORE_POS = 0b111
IGNORE_VEL = 0b111 << 3
IGNORE_ACC = 0b111 << 6
FORCE_SET = 1 << 9
IGNORE_YAW = 1 << 10
IGNORE_YAW_RATE = 1 << 11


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


class Autopilot:
    """The vehicle's autopilot logic: no sockets, time passed in (vehicle seconds)."""

    def __init__(self, sysid: int, model: str, limits: Limits, home_lat_deg: float, home_lon_deg: float,
                 home_alt_m: float, start_pos_ned_m=(0.0, 0.0, 0.0), setpoint_timeout_s: float = 1.0,
                 flavour: str = "ardupilot"):
        if model not in ("multirotor", "ground"):
            raise ValueError(f"unknown vehicle model {model!r}")
        if flavour not in ("ardupilot", "px4"):
            raise ValueError(f"unknown autopilot flavour {flavour!r}")
        self.sysid, self.model, self.flavour = sysid, model, flavour
        if flavour == "px4":
            self.modes = dict(PX4_MODES)
            self.mode = "MANUAL"
        else:
            self.modes = COPTER_MODES if model == "multirotor" else ROVER_MODES
            self.mode = "STABILIZE" if model == "multirotor" else "MANUAL"
        self.armed = False
        self.failsafe = False
        self.dyn = Dynamics(model, limits, start_pos_ned_m)
        self.home = (home_lat_deg, home_lon_deg, home_alt_m)
        self.setpoint: Setpoint | None = None
        self.last_setpoint_s = -math.inf
        self.takeoff_alt_m: float | None = None
        self.boot_s = 0.0
        self.now_s = 0.0
        self.intervals = dict(DEFAULT_INTERVALS_S)
        self.next_due = {mid: 0.0 for mid in self.intervals}
        self.counters = Counters()
        self.status_texts: list[str] = []
        self.params = {
            "PK_MAX_SPEED": Param(limits.max_speed_mps, 0.01, 50.0),
            "PK_MAX_ACCEL": Param(limits.max_accel_mps2, 0.01, 50.0),
            "PK_MAX_YAWRATE": Param(limits.max_yaw_rate_radps, 0.01, 20.0),
            "PK_SP_TIMEOUT": Param(setpoint_timeout_s, 0.05, 60.0),
            "SR_POSITION_HZ": Param(10.0, 0.0, 100.0),
            "SR_ATTITUDE_HZ": Param(10.0, 0.0, 100.0),
        }

    # --- identity --------------------------------------------------------------------------

    @property
    def mav_type(self) -> int:
        return mavlink.MAV_TYPE_QUADROTOR if self.model == "multirotor" else mavlink.MAV_TYPE_GROUND_ROVER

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

    # --- commands ---------------------------------------------------------------------------

    @property
    def autopilot_id(self) -> int:
        return mavlink.MAV_AUTOPILOT_PX4 if self.flavour == "px4" else mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA

    def set_mode(self, custom_mode: int) -> int:
        names = {}
        for k, v in self.modes.items():
            names.setdefault(v, k)
        if custom_mode not in names:
            return mavlink.MAV_RESULT_DENIED
        if (self.flavour == "px4" and names[custom_mode] == "GUIDED"
                and self.now_s - self.last_setpoint_s > PX4_OFFBOARD_NEEDS_SETPOINTS_S):
            return mavlink.MAV_RESULT_DENIED
        self.mode = names[custom_mode]
        if self.mode == "GUIDED":
            self.failsafe = False
            self.last_setpoint_s = self.now_s  # a fresh start: the timeout counts from now
            self.setpoint = None
        return mavlink.MAV_RESULT_ACCEPTED

    def command(self, cmd: int, p: list) -> int:
        self.counters.commands += 1
        if not all(math.isfinite(x) for x in p if x is not None):
            return mavlink.MAV_RESULT_DENIED
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] == 1.0:
                if self.mode in ("LAND", "RTL"):
                    return mavlink.MAV_RESULT_DENIED  # arming in a mode that forbids it
                if self.failsafe:
                    return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
                self.armed = True
                return mavlink.MAV_RESULT_ACCEPTED
            if p[0] == 0.0:
                if self.dyn.flying and p[1] != 21196.0:  # 21196: the forced-disarm magic number
                    return mavlink.MAV_RESULT_DENIED
                self.armed = False
                return mavlink.MAV_RESULT_ACCEPTED
            return mavlink.MAV_RESULT_DENIED
        if cmd == mavlink.MAV_CMD_NAV_TAKEOFF:
            if self.model != "multirotor":
                return mavlink.MAV_RESULT_UNSUPPORTED
            if not self.armed or self.mode != "GUIDED" or not p[6] > 0:
                return mavlink.MAV_RESULT_DENIED
            self.takeoff_alt_m = float(p[6])
            self.setpoint = Setpoint(np.array([self.dyn.pos[0], self.dyn.pos[1], -self.takeoff_alt_m]), None, None, None)
            self.last_setpoint_s = self.now_s
            return mavlink.MAV_RESULT_ACCEPTED
        if cmd == mavlink.MAV_CMD_NAV_LAND:
            if self.model != "multirotor":
                return mavlink.MAV_RESULT_UNSUPPORTED
            self.mode = "LAND"
            return mavlink.MAV_RESULT_ACCEPTED
        if cmd == mavlink.MAV_CMD_DO_SET_MODE:
            if not int(p[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return mavlink.MAV_RESULT_DENIED
            if self.flavour == "px4":  # param2 main mode, param3 sub mode
                return self.set_mode((int(p[1]) << 16) | (int(p[2]) << 24))
            return self.set_mode(int(p[1]))
        if cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            mid, interval_us = int(p[0]), p[1]
            if mid not in STREAMABLE:
                return mavlink.MAV_RESULT_UNSUPPORTED
            if interval_us == -1:
                self.intervals[mid] = math.inf
            elif interval_us == 0:
                self.intervals[mid] = DEFAULT_INTERVALS_S[mid]
            elif interval_us > 0:
                self.intervals[mid] = interval_us / 1e6
            else:
                return mavlink.MAV_RESULT_DENIED
            self.next_due[mid] = self.now_s
            return mavlink.MAV_RESULT_ACCEPTED
        return mavlink.MAV_RESULT_UNSUPPORTED

    def position_target(self, msg) -> None:
        """SET_POSITION_TARGET_LOCAL_NED: fields used or ignored as type_mask says."""
        mask = msg.type_mask
        values = [msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz, msg.afx, msg.afy, msg.afz]
        if msg.coordinate_frame not in (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_OFFSET_NED):
            self.counters.bad_setpoint += 1
            return
        pos = None if mask & IGNORE_POS == IGNORE_POS else np.array(values[0:3])
        vel = None if mask & IGNORE_VEL == IGNORE_VEL else np.array(values[3:6])
        acc = None if mask & IGNORE_ACC == IGNORE_ACC else np.array(values[6:9])
        used = [x for x in (pos, vel, acc) if x is not None]
        if not used or not all(np.all(np.isfinite(x)) for x in used):
            self.counters.bad_setpoint += 1
            return
        if (pos is not None and np.max(np.abs(pos)) > SETPOINT_POS_LIMIT_M) or (
                vel is not None and np.max(np.abs(vel)) > SETPOINT_VEL_LIMIT_MPS) or (
                acc is not None and np.max(np.abs(acc)) > 100.0):
            self.counters.bad_setpoint += 1
            return
        if self.mode != "GUIDED" or not self.armed:
            self.counters.ignored_setpoint += 1
            if self.flavour == "px4":
                self.last_setpoint_s = self.now_s  # PX4 watches the stream before OFFBOARD
            return
        if pos is not None and msg.coordinate_frame == mavlink.MAV_FRAME_LOCAL_OFFSET_NED:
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

    def step(self, now_s: float) -> None:
        dt = max(0.0, now_s - self.now_s)
        self.now_s = now_s
        if dt == 0.0:
            return
        timeout = self.params["PK_SP_TIMEOUT"].value
        if self.mode == "GUIDED" and self.armed and now_s - self.last_setpoint_s > timeout:
            # Failsafe: brake and hold; it takes a fresh mode change to GUIDED to resume.
            self.failsafe = True
            self.mode = "BRAKE" if self.model == "multirotor" else "HOLD"
            self.setpoint = None
            self.status_texts.append(f"Failsafe: no setpoint for {timeout:g} s, {self.mode}")
        if not self.armed:
            sp = None
            self.dyn.vel[:] = 0.0
            return
        if self.mode == "LAND":
            sp = Setpoint(None, np.array([0.0, 0.0, 0.5]), None, None)
            if not self.dyn.flying and self.dyn.pos[2] >= 0.0:
                self.armed = False  # landed: disarm, as ArduPilot does
        elif self.mode == "GUIDED":
            sp = self.setpoint
        else:
            sp = None
        self.dyn.step(sp, dt)

    def due_streams(self, now_s: float) -> list[int]:
        out = []
        for mid, interval in self.intervals.items():
            if math.isfinite(interval) and now_s >= self.next_due[mid]:
                out.append(mid)
                self.next_due[mid] = max(self.next_due[mid] + interval, now_s)
        return out

    def global_position(self) -> tuple[int, int, int, int]:
        lat0, lon0, alt0 = self.home
        n, e, d = self.dyn.pos
        lat = lat0 + math.degrees(n / EARTH_RADIUS_M)
        lon = lon0 + math.degrees(e / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
        return int(round(lat * 1e7)), int(round(lon * 1e7)), int(round((alt0 - d) * 1000)), int(round(-d * 1000))


TRUTH_COLUMNS = ("mono_s", "x_m", "y_m", "z_m", "vx_mps", "vy_mps", "vz_mps", "armed", "mode")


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

    def close(self) -> None:
        self.rec.close()


def truth_path(parts: Path, vid: str) -> Path:
    return Path(parts) / f"vehicle-{vid}.csv"


@dataclass
class Endpoint:
    sock: socket.socket
    peer: tuple | None = None


class VehicleServer:
    """Sockets, codec and timing around an ``Autopilot``; run it in a thread or a process."""

    def __init__(self, autopilot: Autopilot, port: int, gcs_port: int | None = None, host: str = "127.0.0.1",
                 *, speedup: float = 1.0, rate_hz: float = 100.0, signing_key: bytes | None = None,
                 signing_state_path: Path | None = None,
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
        self.rx = {id(ep): signed_codec(autopilot.sysid, mavlink.MAV_COMP_ID_AUTOPILOT1, signing_key, floor_ticks=floor)
                   for ep in self.endpoints}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = monotonic()
        self.sent = 0
        self.param_names = list(self.ap.params)

    @staticmethod
    def _bind(host: str, port: int) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind((host, port))
        s.setblocking(False)
        return s

    def vehicle_time(self) -> float:
        return (self.monotonic() - self._t0) * self.speedup

    # --- sending ------------------------------------------------------------------------------

    def _send(self, msg, ep: Endpoint | None = None) -> None:
        stamp(self.mav)
        data = msg.pack(self.mav)
        for e in ([ep] if ep is not None else self.endpoints):
            if e.peer is not None:
                try:
                    e.sock.sendto(data, e.peer)
                    self.sent += 1
                except OSError:
                    pass  # a peer that went away: the next packet from it sets a new one

    def _stream(self, mid: int, ep: Endpoint | None = None) -> None:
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
                self._send(self.mav.command_ack_encode(msg.command, mavlink.MAV_RESULT_ACCEPTED if supported
                                                       else mavlink.MAV_RESULT_UNSUPPORTED, 0, 0,
                                                       msg.get_srcSystem(), msg.get_srcComponent()), ep)
                if supported:
                    self._stream(mid, ep)
                return
            result = ap.command(msg.command, p)
            self._send(self.mav.command_ack_encode(msg.command, result, 0, 0, msg.get_srcSystem(),
                                                   msg.get_srcComponent()), ep)
            if ap.status_texts:
                self._flush_status()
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
        # HEARTBEAT and everything else from the peers: nothing to do

    def _receive(self, ep: Endpoint) -> None:
        parser = self.rx[id(ep)]
        while True:
            try:
                data, addr = ep.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            self.ap.counters.received += 1
            try:
                msgs = parser.parse_buffer(data) or []
            except Exception:  # pymavlink raises on some malformed input even in robust mode
                msgs = []
                self.ap.counters.bad_data += 1
            if drop_partial_frame(parser):
                self.ap.counters.bad_data += 1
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
        socks = [ep.sock for ep in self.endpoints]
        ready, _, _ = select.select(socks, [], [], max(0.0, timeout_s))
        for ep in self.endpoints:
            if ep.sock in ready:
                self._receive(ep)

    def poll(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` real seconds for packets, handle them, step and stream."""
        self.receive(timeout_s)
        now = self.vehicle_time()
        self.ap.step(now)
        if self.truth is not None:
            self.truth.add(self.monotonic(), self.ap)
        if self.ap.status_texts:
            self._flush_status()
        for mid in self.ap.due_streams(now):
            self._stream(mid)
        if self.signing_key is not None:
            self.signing_state.save(self._codecs())

    def _codecs(self) -> list:
        return [self.mav, *self.rx.values()]

    def serve(self, until: Callable[[], bool] | None = None) -> None:
        period = 1.0 / self.rate_hz
        next_t = self.monotonic()
        while not self._stop.is_set() and not (until and until()):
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
        for ep in self.endpoints:
            ep.sock.close()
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
                         signing_state_path: Path | None = None) -> VehicleServer:
    """A vehicle server for mission vehicle ``vid``: its ``mavlink`` section, model limits, start.
    ``signing_key`` (else the mission's ``signing_key_hex``) signs both ports; its timestamps
    persist in ``signing_state_path`` across restarts."""
    spec = mission.vehicle(vid)
    cfg = dict(mission.resolved["vehicles"][mission.ids.index(vid)].get("mavlink") or {})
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
                   setpoint_timeout_s=float(cfg.get("setpoint_timeout_s") or 1.0))
    if model == "ground":
        # face along the path at the start, as a robot placed on its track would
        v = spec.trajectory.velocity_enu_mps(spec.gamma0_s)[0]
        if np.linalg.norm(v[:2]) > 0:
            ap.dyn.yaw = math.atan2(v[0], v[1])  # NED heading from north: atan2(east, north)
    return VehicleServer(ap, port, gcs_port, host, speedup=speedup,
                         signing_key=signing_key or (bytes.fromhex(key_hex) if key_hex else None),
                         signing_state_path=signing_state_path,
                         truth=TruthLog(truth_path(Path(run_dir) / "parts", vid)) if run_dir is not None else None)
