"""``pacekeeper check MISSION --sitl``: the exact ArduPilot SITL commands for a mission's vehicles
and the ``run`` arguments that fly them, with what the plan asks of each autopilot."""

from __future__ import annotations

import numpy as np

from coordination.geo import DEFAULT_HOME
from coordination.mission import Mission

SERIAL0_PORT = 5760  # SITL instance I listens on 5760 + 10 I (serial 0), 5762 + 10 I (1), 5763 + 10 I (2)
PORTS_PER_INSTANCE = 10
# the airframe of each simulated MAVLink model, as ArduPilot's SITL names it
AIRFRAMES = {"multirotor": ("arducopter", "+", "copter.parm"), "ground": ("ardurover", "rover", "rover.parm")}


def plan_demands(mission: Mission, vid: str) -> dict:
    """The fastest speed [m/s] and turn rate [rad/s] the plan asks of a vehicle, at eq. 5's top
    rate ``1 + gamma_dot_max``, over the virtual times a mission can reach."""
    traj = mission.vehicle(vid).trajectory
    top = mission.bounds.gamma_dot_high
    g = np.linspace(0.0, mission.duration_s * top, 2001)
    v = traj.velocity_enu_mps(g)[:, :2]  # dp/dgamma, horizontal
    speed = np.linalg.norm(v, axis=1)
    heading = np.unwrap(np.arctan2(v[:, 1], v[:, 0]))
    turn = np.abs(np.gradient(heading, g)) * top  # d heading / dt at the top rate
    moving = speed > 1e-6
    return {"speed_mps": float(speed.max() * top),
            "turn_rate_radps": float(turn[moving].max()) if moving.any() else 0.0}


def sitl_plan(mission: Mission) -> list[dict]:
    """One entry a real vehicle: its SITL command (run it in its own folder), the ``run``
    arguments, and the parameters to check."""
    out = []
    real = [v for v in mission.vehicles if not v.virtual]
    for i, v in enumerate(real):
        cfg = mission.mavlink(v.id)
        model = cfg.get("model") or "multirotor"
        binary, frame, parm = AIRFRAMES[model]
        home = cfg.get("home") or {}
        lat, lon, alt = (float(home.get(k, d)) for k, d in zip(("lat_deg", "lon_deg", "alt_m"), DEFAULT_HOME))
        base = SERIAL0_PORT + PORTS_PER_INSTANCE * i
        need = plan_demands(mission, v.id)
        if model == "ground":
            params = [f"CRUISE_SPEED >= {need['speed_mps']:.2f} (m/s)",
                      f"ATC_STR_RAT_MAX >= {np.degrees(need['turn_rate_radps']):.0f} (deg/s)",
                      f"the mission's vehicles.{mission.ids.index(v.id)}.mavlink.rover_targets: velocity "
                      "(ArduRover drops the velocity of a position target)"]
        else:
            params = [f"WPNAV_SPEED >= {100 * need['speed_mps']:.0f} (cm/s)", "GUID_TIMEOUT (s): targets lapse after it"]
        out.append({
            "id": v.id, "instance": i, "model": model,
            "command": (f"{binary} -w --model {frame} --speedup 1 --slave 0 --defaults {parm} --sim-address=127.0.0.1 "
                        f"-I{i} --home {lat:.6f},{lon:.6f},{alt:g},0"),
            # serial 0 (which ArduPilot takes unsigned, as a USB link) sets the key; the agent
            # and the ground station's own link use serial 1 and 2, signed
            "key": f"keys/{v.id}.key", "setup": f"tcp:127.0.0.1:{base}",
            "vehicle": f"{v.id}=tcp:127.0.0.1:{base + 2}", "vehicle_gcs": f"{v.id}=tcp:127.0.0.1:{base + 3}",
            "speed_mps": need["speed_mps"], "turn_rate_radps": need["turn_rate_radps"], "params": params,
        })
    return out


def format_sitl_plan(mission: Mission, source: str) -> str:
    plan = sitl_plan(mission)
    lines = [f"ArduPilot SITL for {mission.name}: each command in its own folder, from the folder of the SITL build "
             "(heading 0 = north: it turns the airframe only; the frame is the home's)"]
    for p in plan:
        lines.append(f"  {p['id']} ({p['model']}): ./{p['command']}")
        lines.append(f"    the plan asks up to {p['speed_mps']:.2f} m/s and {np.degrees(p['turn_rate_radps']):.0f} deg/s: "
                     f"check {'; '.join(p['params'])}")
    lines.append("then a signing key for each, set over its serial 0 (docs/security.md):")
    lines += [f"  pacekeeper keys new {p['key']} && pacekeeper keys setup --vehicle {p['setup']} --key {p['key']}"
              for p in plan]
    args = " ".join(f"--vehicle {p['vehicle']} --vehicle-gcs {p['vehicle_gcs']} --signing-key {p['id']}={p['key']}"
                    for p in plan)
    lines.append(f"and fly: pacekeeper run {source} --speedup 1 {args}")
    return "\n".join(lines)
