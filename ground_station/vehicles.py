"""The ground station's own view of every vehicle: the autopilots' MAVLink telemetry on their GCS
endpoints, which a real vehicle keeps sending when its companion computer (the agent) dies.

This is the truth the safety supervisor and the proxy states are built on, not what the agents
say about themselves over Zenoh.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from coordination.geo import ned_to_enu
from mavlinkio.connection import MavConnection
from mavlinkio.peer import MavPeer
from records.run_dir import TRUTH_COLUMNS, CsvRecorder

log = logging.getLogger("pacekeeper.ground_station")

GCS_SYSID = 255
STREAM_HZ = 10.0  # the position rate the ground station asks on its own link [vehicle Hz] (the agent keeps its own)
HEARTBEAT_EVERY_S = 0.5  # real seconds: the vehicle streams to the peers it hears from
# ArduPilot custom modes that stop and hold a vehicle: Rover HOLD, Copter BRAKE; PX4 AUTO.LOITER
HOLD_MODE = {mavlink.MAV_TYPE_GROUND_ROVER: 4, mavlink.MAV_TYPE_QUADROTOR: 17}
PX4_HOLD = (4, 3)  # DO_SET_MODE param2 main mode AUTO, param3 sub mode LOITER
GUIDED_MODE = {mavlink.MAV_TYPE_GROUND_ROVER: 15, mavlink.MAV_TYPE_QUADROTOR: 4}  # ArduPilot GUIDED
PX4_OFFBOARD = 6


@dataclass
class Seen:
    pos_enu_m: np.ndarray
    vel_enu_mps: np.ndarray
    t_s: float  # mission time it arrived


class VehicleWatch:
    """One GCS link per vehicle (``vid -> URL`` or ``(host, port)``, signed with the vehicle's key if it has one)."""

    def __init__(self, endpoints: dict, now_s, *, signing_keys: dict | None = None, monotonic=time.monotonic,
                 truth_paths: dict | None = None):
        self.now_s, self.monotonic = now_s, monotonic
        # external autopilots keep no record for the run: their truth is what this link hears,
        # stamped on this host's monotonic clock as a simulated vehicle stamps its own
        self.truth_records = {vid: CsvRecorder(Path(path), TRUTH_COLUMNS) for vid, path in (truth_paths or {}).items()}
        self.peers: dict[str, MavConnection] = {}
        for vid, where in endpoints.items():
            key = (signing_keys or {}).get(vid)
            self.peers[vid] = (MavPeer(*where, sysid=GCS_SYSID, signing_key=key) if isinstance(where, tuple) else
                               MavConnection(where, sysid=GCS_SYSID, signing_key=key))
        self.seen: dict[str, Seen] = {}
        self.mav_type: dict[str, int] = {}
        self.autopilot: dict[str, int] = {}
        self.sysid: dict[str, int] = {}
        self.received = {vid: 0 for vid in endpoints}
        self._last_hb = -math.inf
        # each vehicle's answer (MAV_RESULT) to this link's position stream: asked again, with
        # every heartbeat, until it answers (a request lost on a radio left the station blind)
        self.stream_result: dict[str, int] = {}

    def poll(self) -> None:
        now_real = self.monotonic()
        if now_real - self._last_hb >= HEARTBEAT_EVERY_S:
            self._last_hb = now_real
            for vid, peer in self.peers.items():
                peer.send(peer.mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                                    mavlink.MAV_STATE_ACTIVE))
                if vid not in self.stream_result and vid in self.sysid:
                    # its position at STREAM_HZ on this link (autopilots keep stream rates per link)
                    peer.send(peer.mav.command_long_encode(self.sysid[vid], 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                           mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                                                           1e6 / STREAM_HZ, 0, 0, 0, 0, 0))
        for vid, peer in self.peers.items():
            self._absorb(vid, peer.poll(0.0))

    @property
    def answering(self) -> bool:
        """Every vehicle's link known (its system id) and its position stream answered."""
        return all(v in self.sysid and v in self.stream_result for v in self.peers)

    def take(self, vid: str, limit: int | None) -> int:
        """Lockstep's counted read of one vehicle's link: at most ``limit`` messages (None: all)."""
        got = self.peers[vid].take(limit)
        self._absorb(vid, got)
        return len(got)

    def gate(self, clock) -> None:
        """Lockstep: the links are read by ``take`` only, and heartbeats follow mission time."""
        self.monotonic, self._last_hb = clock, -math.inf
        for peer in self.peers.values():
            peer.gated = True

    def _absorb(self, vid: str, msgs: list) -> None:
        t_s = self.now_s()
        for m in msgs:
            kind = m.get_type()
            self.received[vid] += 1
            if kind == "LOCAL_POSITION_NED":
                pos, vel = ned_to_enu((m.x, m.y, m.z)), ned_to_enu((m.vx, m.vy, m.vz))
                if np.all(np.isfinite(pos)) and np.all(np.isfinite(vel)):
                    self.seen[vid] = Seen(pos, vel, t_s)
                    if vid in self.truth_records:
                        self.truth_records[vid].add((f"{self.monotonic():.6f}", *(f"{x:.6f}" for x in (*pos, *vel))))
            elif kind == "COMMAND_ACK" and m.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
                if vid not in self.stream_result and m.result != mavlink.MAV_RESULT_ACCEPTED:
                    log.warning("%s refuses this link's position stream (MAV_RESULT %d): its own rate is used",
                                vid, m.result)
                self.stream_result[vid] = m.result
            elif kind == "HEARTBEAT" and m.autopilot != mavlink.MAV_AUTOPILOT_INVALID:
                self.mav_type[vid] = m.type
                self.autopilot[vid] = m.autopilot
                self.sysid[vid] = m.get_srcSystem()
        self.peers[vid].inbox.clear()

    def truth(self, vid: str, t_s: float, max_age_s: float) -> Seen | None:
        s = self.seen.get(vid)
        return s if s is not None and t_s - s.t_s <= max_age_s else None

    def hold(self, vid: str) -> bool:
        """Ask a vehicle without its agent to stop and hold (its own failsafe does it too, after
        its setpoint timeout): returns whether a command went out."""
        if self.autopilot.get(vid) == mavlink.MAV_AUTOPILOT_PX4:
            main, sub = PX4_HOLD
        else:
            main, sub = HOLD_MODE.get(self.mav_type.get(vid)), 0
        if main is None or vid not in self.sysid:
            return False
        peer = self.peers[vid]
        peer.send(peer.mav.command_long_encode(self.sysid[vid], 1, mavlink.MAV_CMD_DO_SET_MODE, 0,
                                               mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub, 0, 0, 0, 0))
        return True

    def give_back(self, vid: str) -> bool:
        """Hand a vehicle held by ``hold`` back to its agent, now that it is back: the mode that
        takes targets again (the agent yields to a GCS's hold and takes control back when given)."""
        if vid not in self.sysid:
            return False
        if self.autopilot.get(vid) == mavlink.MAV_AUTOPILOT_PX4:
            main, sub = PX4_OFFBOARD, 0
        else:
            main, sub = GUIDED_MODE.get(self.mav_type.get(vid), 4), 0
        peer = self.peers[vid]
        peer.send(peer.mav.command_long_encode(self.sysid[vid], 1, mavlink.MAV_CMD_DO_SET_MODE, 0,
                                               mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub, 0, 0, 0, 0))
        return True

    def close(self) -> None:
        for peer in self.peers.values():
            peer.close()
        for rec in self.truth_records.values():
            rec.close()
