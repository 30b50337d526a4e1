"""The agent's flight state machine: what a real autopilot needs before, during and after a
mission, on any link that reports the vehicle's state and carries its commands.

Before the mission (``prepare``): wait for a usable position (position messages arriving, a 3D
GPS fix and an EKF horizontal position where the autopilot reports them), set the mode that
takes external targets (ArduPilot GUIDED; PX4 OFFBOARD, after targets have been streaming),
arm (retried while the autopilot refuses: a slow EKF, pre-arm checks), and for a copter take off
and wait until the altitude is reached before streaming a single target (ArduCopter's GUIDED
leaves its take-off sub-mode on the first target, and ignores position targets on the ground).
A vehicle that is already armed and flying is joined as it is: no arming, no take-off.

During the mission (``watch``, every poll): if the mode changes or the vehicle disarms while
the agent has been streaming, someone else (a pilot, a GCS) has taken over: the agent yields,
stops streaming and says so, and takes control back only when the mode is given back to it. If
the mode changed after the agent itself fell silent (frozen, link lost), that was the
autopilot's failsafe answering the silence: the agent asks for its mode again.

At the end (``finish``): hold (ArduPilot GUIDED holds without targets; a rover or PX4 switches
to its hold mode) or land, as the mission says. Refusals are reported and retried, never fatal
before the overall time-out. Clock and sleep are injected: the unit tests script the autopilot.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

log = logging.getLogger("pacekeeper.flight")

ARDUPILOT_GUIDED = {mavlink.MAV_TYPE_QUADROTOR: 4, mavlink.MAV_TYPE_GROUND_ROVER: 15}
ARDUPILOT_HOLD = {mavlink.MAV_TYPE_QUADROTOR: 4, mavlink.MAV_TYPE_GROUND_ROVER: 4}  # copter GUIDED holds; rover HOLD
ARDUPILOT_LAND = 9  # Copter LAND
PX4_MAIN_OFFBOARD, PX4_MAIN_AUTO = 6, 4
PX4_SUB_LOITER = 3
FLYING_TYPES = (mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_TYPE_HEXAROTOR, mavlink.MAV_TYPE_OCTOROTOR,
                mavlink.MAV_TYPE_TRICOPTER, mavlink.MAV_TYPE_COAXIAL, mavlink.MAV_TYPE_HELICOPTER)
EKF_HORIZ_POS = mavlink.EKF_POS_HORIZ_ABS | mavlink.EKF_POS_HORIZ_REL
START_TOLERANCE_M = 0.15  # how near the start of its path a vehicle must be before it is ready
TO_START_S = 30.0  # real seconds it may take to get there before it starts from where it is
POSITION_FRESH_S = 1.0  # real seconds: a position older than this is not "arriving"
IN_AIR_ALT_M = 0.5  # without EXTENDED_SYS_STATE: above this, airborne
RETRY_S = 1.0  # between two tries of a refused step
STREAM_GAP_S = 0.5  # the agent's own silence longer than this explains an autopilot failsafe
PX4_PRESTREAM_S = 1.0  # PX4 takes OFFBOARD only while targets are already arriving
RESULT_NAMES = {mavlink.MAV_RESULT_ACCEPTED: "accepted", mavlink.MAV_RESULT_TEMPORARILY_REJECTED: "temporarily rejected",
                mavlink.MAV_RESULT_DENIED: "denied", mavlink.MAV_RESULT_UNSUPPORTED: "unsupported",
                mavlink.MAV_RESULT_FAILED: "failed", None: "no answer"}


class VehicleError(RuntimeError):
    """The vehicle could not be made ready within the time allowed (the last refusal named)."""


@dataclass
class VehicleState:
    """What the autopilot last said about itself (times on the agent's real clock)."""

    sysid: int | None = None
    mav_type: int | None = None
    autopilot: int | None = None
    heartbeat_s: float = -math.inf
    armed: bool = False
    custom_mode: int | None = None
    system_status: int | None = None
    pos_enu_m: np.ndarray | None = None
    vel_enu_mps: np.ndarray | None = None
    position_s: float = -math.inf
    relative_alt_m: float | None = None  # GLOBAL_POSITION_INT, above home
    gps_fix_type: int | None = None  # GPS_RAW_INT; None: not reported
    ekf_flags: int | None = None  # EKF_STATUS_REPORT; None: not reported
    landed_state: int | None = None  # EXTENDED_SYS_STATE; None: not reported
    texts: list = field(default_factory=list)

    @property
    def px4(self) -> bool:
        return self.autopilot == mavlink.MAV_AUTOPILOT_PX4

    @property
    def flies(self) -> bool:
        return self.mav_type in FLYING_TYPES

    def altitude_m(self) -> float | None:
        if self.pos_enu_m is not None:
            return float(self.pos_enu_m[2])
        return self.relative_alt_m

    def in_air(self) -> bool:
        if not self.flies:
            return False
        if self.landed_state not in (None, mavlink.MAV_LANDED_STATE_UNDEFINED):
            return self.landed_state in (mavlink.MAV_LANDED_STATE_IN_AIR, mavlink.MAV_LANDED_STATE_LANDING)
        alt = self.altitude_m()
        return alt is not None and alt > IN_AIR_ALT_M

    def position_problem(self, now_s: float) -> str | None:
        """Why the position cannot be flown on yet (None: it can)."""
        if self.gps_fix_type is not None and self.gps_fix_type < mavlink.GPS_FIX_TYPE_3D_FIX:
            return f"no 3D GPS fix (fix type {self.gps_fix_type})"
        if self.ekf_flags is not None and not self.ekf_flags & EKF_HORIZ_POS:
            return f"EKF has no horizontal position (flags 0x{self.ekf_flags:x})"
        if now_s - self.position_s > POSITION_FRESH_S:
            return "no position messages"
        return None


class AutopilotLink(Protocol):
    """What the flight logic needs of a MAVLink link (``VehicleClient`` in the agent)."""

    state: VehicleState

    def poll(self) -> None: ...

    def command(self, cmd: int, *params: float, timeout_s: float = 3.0) -> int | None: ...

    def send_target(self, pos_enu_m, vel_enu_mps) -> None: ...


def guided_mode(state: VehicleState) -> tuple[tuple[float, float], int]:
    """``((DO_SET_MODE param2, param3), custom_mode in the heartbeat)`` of the mode that takes targets."""
    if state.px4:
        return (PX4_MAIN_OFFBOARD, 0), PX4_MAIN_OFFBOARD << 16
    mode = ARDUPILOT_GUIDED.get(state.mav_type, 4)
    return (mode, 0), mode


def mode_name(state: VehicleState, custom_mode: int | None) -> str:
    if custom_mode is None:
        return "unknown"
    if state.px4:
        return f"PX4 main {(custom_mode >> 16) & 0xFF} sub {(custom_mode >> 24) & 0xFF}"
    return f"custom mode {custom_mode}"


class Flight:
    """The flight of one vehicle under its agent."""

    def __init__(self, link: AutopilotLink, *, monotonic=time.monotonic, sleep=time.sleep, name: str = "vehicle"):
        self.link, self.monotonic, self.sleep, self.name = link, monotonic, sleep, name
        self.phase = "connected"
        self.joined_in_flight = False
        self.yields = 0  # times someone else took over
        self.regained = 0  # times control came back (the agent then rejoins from where the vehicle is)
        self.reguides = 0  # times the mode was asked for again after the autopilot's failsafe
        self.refusals: dict[str, int] = {}
        self.events: list[dict] = []
        self._last_target_s = -math.inf
        self._gap_end_s = -math.inf  # when the agent's own stream last resumed after a silence
        self._last_reguide_s = -math.inf
        self._guided_seen_s = -math.inf  # when the vehicle was last seen armed in the agent's mode
        self._said: set[str] = set()

    # --- helpers ------------------------------------------------------------------------------

    @property
    def state(self) -> VehicleState:
        return self.link.state

    @property
    def in_control(self) -> bool:
        """Targets go out only now (and in the stream-first steps of PX4's set-up)."""
        return self.phase == "ready"

    def _event(self, kind: str, why: str) -> None:
        self.events.append({"event": kind, "why": why, "at_s": round(self.monotonic(), 3)})
        log.warning("%s: %s (%s)", self.name, kind, why)

    def _refused(self, step: str, result: int | None) -> str:
        why = f"{step}: {RESULT_NAMES.get(result, f'result {result}')}"
        self.refusals[why] = self.refusals.get(why, 0) + 1
        if why not in self._said:  # reported once per kind, retried quietly
            self._said.add(why)
            texts = "; ".join(self.state.texts[-2:])
            log.warning("%s: %s, retrying%s", self.name, why, f" (autopilot says: {texts})" if texts else "")
        return why

    def target(self, pos_enu_m, vel_enu_mps) -> None:
        """One target to the vehicle, remembering when, so a later failsafe can be told from a takeover."""
        now = self.monotonic()
        if now - self._last_target_s > STREAM_GAP_S:
            self._gap_end_s = now
        self._last_target_s = now
        self.link.send_target(pos_enu_m, vel_enu_mps)

    def _set_mode(self, params: tuple[float, float]) -> int | None:
        return self.link.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, *params)

    def _hold_here(self) -> np.ndarray:
        st = self.state
        return np.array(st.pos_enu_m, dtype=float) if st.pos_enu_m is not None else np.zeros(3)

    # --- before the mission -------------------------------------------------------------------

    def prepare(self, start_enu_m, take_off_alt_m: float, timeout_s: float = 120.0) -> None:
        """Ready to take targets, or ``VehicleError`` after ``timeout_s`` real seconds."""
        deadline = self.monotonic() + timeout_s
        why = "no heartbeat"
        step = "position"
        above = np.array(start_enu_m, dtype=float)
        above[2] = take_off_alt_m
        to_start_until = None
        while True:
            self.link.poll()
            st, now = self.state, self.monotonic()
            if now > deadline:
                self.phase = "failed"
                raise VehicleError(f"{self.name}: not ready after {timeout_s:g} s: {why}")
            guided_params, guided_custom = guided_mode(st)
            climb = st.flies and take_off_alt_m > 0
            if step == "position":
                problem = st.position_problem(now) if st.heartbeat_s > -math.inf else "no heartbeat"
                if problem is None:
                    if st.armed and (not st.flies or st.in_air()):
                        self.joined_in_flight = True
                        log.info("%s: already armed%s: joining it as it is", self.name, " and flying" if st.flies else "")
                    step = "mode"
                    self.phase = "preparing"
                    continue
                why = f"waiting for a usable position: {problem}"
                if why not in self._said:
                    self._said.add(why)
                    log.info("%s: %s", self.name, why)
                self.sleep(0.1)
                continue
            if step == "mode":
                if st.custom_mode == guided_custom:
                    step = "arm"
                    continue
                if st.px4:  # targets first: where it is, or where it is going
                    t_end = self.monotonic() + PX4_PRESTREAM_S
                    hold = self._hold_here()
                    while self.monotonic() < t_end:
                        self.target(hold, (0.0, 0.0, 0.0))
                        self.sleep(0.05)
                result = self._set_mode(guided_params)
                if result == mavlink.MAV_RESULT_ACCEPTED:
                    self._wait_for(lambda s: s.custom_mode == guided_custom, 2.0, keep_streaming=st.px4)
                    continue
                why = self._refused("mode", result)
                self.sleep(RETRY_S)
                continue
            if step == "arm":
                if st.armed:
                    step = "take-off" if climb and not st.in_air() else "to-start"
                    continue
                result = self.link.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
                if result == mavlink.MAV_RESULT_ACCEPTED:
                    self._wait_for(lambda s: s.armed, 2.0, keep_streaming=st.px4)
                    continue
                why = self._refused("arming", result)
                if st.px4:
                    self._stream_for(RETRY_S, self._hold_here())
                else:
                    self.sleep(RETRY_S)
                if st.custom_mode != guided_custom:
                    step = "mode"
                continue
            if step == "take-off":
                if not st.armed:  # disarmed on the ground meanwhile (ArduCopter does after 10 s)
                    step = "arm"
                    continue
                if st.px4:  # in OFFBOARD a take-off is a target above the start
                    step = "climb"
                    continue
                result = self.link.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan,
                                           take_off_alt_m)
                if result == mavlink.MAV_RESULT_ACCEPTED:
                    step = "climb"
                    continue
                why = self._refused("take-off", result)
                self.sleep(RETRY_S)
                continue
            if step == "climb":
                alt = st.altitude_m()
                if alt is not None and alt >= take_off_alt_m - max(0.1, 0.05 * take_off_alt_m):
                    step = "to-start"
                    continue
                if not st.armed:
                    step = "arm"
                    continue
                why = f"climbing to {take_off_alt_m:g} m (at {alt if alt is not None else float('nan'):.2f} m)"
                if st.px4:
                    self._stream_for(0.1, above)
                else:
                    self.sleep(0.1)  # no targets during ArduCopter's take-off: one would end it on the ground
                continue
            if step == "to-start":
                # A real autopilot starts where it was switched on (SITL: at home), not where its
                # path does: two SITL copters at one home met at 0.07 m at mission time 0. It
                # goes to the start before it says it is ready (a simulated vehicle is there).
                # A vehicle joined in flight rejoins from where it is instead.
                if self.joined_in_flight or st.pos_enu_m is None:
                    step = "done"
                    continue
                # horizontally: the climb has seen to the height, and a rover's EKF height wanders
                # (ArduRover SITL: 0.2 m below its start, never "there" in 3D)
                off = float(np.linalg.norm(np.asarray(st.pos_enu_m)[:2] - np.asarray(start_enu_m)[:2]))
                if to_start_until is None:
                    to_start_until = now + TO_START_S
                if off <= START_TOLERANCE_M:
                    step = "done"
                    continue
                if now > to_start_until:
                    # a car-like rover circles a point inside its turning circle: it starts from
                    # where it got to, said, and the fleet's safe state watches it as any other
                    log.warning("%s: %.2f m from the start of its path after %.0f s: starting from there",
                                self.name, off, TO_START_S)
                    step = "done"
                    continue
                why = f"going to the start of its path ({off:.2f} m away)"
                if "to-start" not in self._said:  # once, not every 0.1 s
                    self._said.add("to-start")
                    log.info("%s: %s", self.name, why)
                if not st.armed:
                    step = "arm"
                    continue
                self._stream_for(0.1, start_enu_m)
                continue
            self.phase = "ready"
            self._guided_seen_s = self.monotonic()
            log.info("%s: ready (%s)", self.name, "joined in flight" if self.joined_in_flight else "armed and in its mode")
            return

    def _stream_for(self, seconds: float, pos_enu_m) -> None:
        t_end = self.monotonic() + seconds
        while self.monotonic() < t_end:
            self.target(pos_enu_m, (0.0, 0.0, 0.0))
            self.sleep(0.05)
            self.link.poll()

    def _wait_for(self, ok, seconds: float, *, keep_streaming: bool) -> bool:
        t_end = self.monotonic() + seconds
        hold = self._hold_here()
        while self.monotonic() < t_end:
            self.link.poll()
            if ok(self.state):
                return True
            if keep_streaming:
                self.target(hold, (0.0, 0.0, 0.0))
            self.sleep(0.05)
        return False

    # --- during the mission -------------------------------------------------------------------

    def watch(self) -> None:
        """After every poll: yield to whoever took over, take control back when given, ask for
        the mode again after the autopilot's failsafe answered the agent's own silence."""
        st, now = self.state, self.monotonic()
        _, guided_custom = guided_mode(st)
        if self.phase == "ready" and st.armed and st.custom_mode == guided_custom:
            self._guided_seen_s = now
        if self.phase == "ready":
            if not st.armed:
                self.phase = "yielded"
                self.yields += 1
                self._event("yielded", "the vehicle was disarmed")
            elif st.custom_mode is not None and st.custom_mode != guided_custom:
                # silent since the mode was last seen as ours: the change answered the silence
                silent = self._gap_end_s >= self._guided_seen_s or now - self._last_target_s > STREAM_GAP_S
                if silent or st.system_status == mavlink.MAV_STATE_CRITICAL:
                    if now - self._last_reguide_s >= RETRY_S:
                        self._last_reguide_s = now
                        self.reguides += 1
                        log.warning("%s: in %s after the agent's own silence (the autopilot's failsafe): "
                                    "asking for its mode again", self.name, mode_name(st, st.custom_mode))
                        params, _ = guided_mode(st)
                        self.link.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                          *params, timeout_s=0.0)
                else:
                    self.phase = "yielded"
                    self.yields += 1
                    self._event("yielded", f"mode changed to {mode_name(st, st.custom_mode)} by someone else "
                                           "(a pilot or a GCS); the agent stops sending targets")
        elif self.phase == "yielded" and st.armed and st.custom_mode == guided_custom:
            self.phase = "ready"
            self._guided_seen_s = now
            self.regained += 1
            self._event("control back", "armed and in the agent's mode again: rejoining from where the vehicle is")

    # --- after the mission --------------------------------------------------------------------

    def finish(self, at_end: str = "hold") -> None:
        """Hold or land the vehicle at the end, if it is still the agent's to command."""
        if self.phase != "ready":
            return
        st = self.state
        if at_end == "land" and st.flies:
            result = self.link.command(mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)
        elif st.px4:
            result = self._set_mode((PX4_MAIN_AUTO, PX4_SUB_LOITER))
        elif st.flies:
            self.target(self._hold_here(), (0.0, 0.0, 0.0))  # GUIDED holds its last target
            result = mavlink.MAV_RESULT_ACCEPTED
        else:
            result = self._set_mode((ARDUPILOT_HOLD.get(st.mav_type, 4), 0))
        self.phase = "finished"
        if result != mavlink.MAV_RESULT_ACCEPTED:
            log.warning("%s: %s at the end: %s", self.name, at_end, RESULT_NAMES.get(result, result))
