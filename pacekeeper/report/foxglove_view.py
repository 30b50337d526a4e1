"""The fleet in Foxglove: one set of channels, written to ``run.mcap`` after every run and served
live on a Foxglove WebSocket by the ground station while a run goes (the Foxglove SDK does the
protocol and the file format; docs/architecture.md, "what the user sees").

Channels (frame ``world``: the mission's ENU frame, metres):

- ``/scene`` (foxglove.SceneUpdate): every vehicle as a sphere with its label and a disc of
  radius d_safe/2 (two discs overlap exactly when two vehicles are closer than d_safe), the
  obstacle with a red disc of radius d_safe (a vehicle's centre inside it breaks d_safe), and
  every planned path as a line;
- ``/gamma`` (JSON): each vehicle's virtual time;
- ``/pace`` (JSON): the mission pace and the obstacle's estimated pace;
- ``/distances`` (JSON): each vehicle's distance to the obstacle, the smallest separation, d_safe;
- ``/events`` (foxglove.Log): the fleet's events (left, joined, hold, release, stale, ...).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import foxglove
from foxglove.channels import LogChannel, SceneUpdateChannel
from foxglove.messages import (Color, CylinderPrimitive, LinePrimitive, LinePrimitiveLineType, Log, LogLevel, Point3,
                               Pose, Quaternion, SceneEntity, SceneUpdate, SpherePrimitive, TextPrimitive, Timestamp,
                               Vector3)

from coordination.mission import Mission
from fleetlink.runtime import RuntimeFault

TOPICS = ("/scene", "/gamma", "/pace", "/distances", "/events")
FRAME = "world"
PATHS_EVERY_S = 2.0  # mission seconds between two sendings of the planned paths (a late viewer gets them)
PATH_STEP_S = 0.25  # virtual seconds between two points of a drawn path
# the paper's Figure 6: the leader cyan, the robots blue, green, yellow, the obstacle red
COLOURS = [(0.0, 0.75, 0.85), (0.12, 0.35, 0.85), (0.15, 0.65, 0.2), (0.9, 0.75, 0.0), (0.55, 0.3, 0.75),
           (0.95, 0.5, 0.1), (0.45, 0.45, 0.45), (0.85, 0.35, 0.6)]
OBSTACLE = (0.85, 0.1, 0.1)


class LiveViewError(RuntimeFault):
    """The live view could not be served (its port is taken, say)."""


def _number_schema(names) -> dict:
    return {"type": "object", "properties": {"t_s": {"type": "number"},
                                             **{n: {"type": ["number", "null"]} for n in names}}}


def _num(x) -> float | None:
    return float(x) if x is not None and math.isfinite(x) else None


def _stamp(log_time_ns: int) -> Timestamp:
    return Timestamp(sec=log_time_ns // 1_000_000_000, nsec=log_time_ns % 1_000_000_000)


def _pose(x: float, y: float, z: float) -> Pose:
    return Pose(position=Vector3(x=x, y=y, z=z), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))


def _colour(rgb, a: float = 1.0) -> Color:
    return Color(r=rgb[0], g=rgb[1], b=rgb[2], a=a)


class FleetChannels:
    """The channels of one mission in one Foxglove context (an MCAP file, or a live server)."""

    def __init__(self, mission: Mission, context: foxglove.Context):
        self.mission = mission
        self.ids = [v.id for v in mission.vehicles]
        self.colour = {vid: COLOURS[i % len(COLOURS)] for i, vid in enumerate(self.ids)}
        real = [v.id for v in mission.vehicles if not v.virtual]
        self.scene = SceneUpdateChannel("/scene", context=context)
        self.gamma = foxglove.Channel("/gamma", schema=_number_schema(self.ids), message_encoding="json",
                                      context=context)
        self.pace = foxglove.Channel("/pace", schema=_number_schema(("pace", "pace_o")), message_encoding="json",
                                     context=context)
        self.distances = foxglove.Channel("/distances", schema=_number_schema(
            [f"obstacle_{v}" for v in real] + ["min_separation_m", "d_safe_m"]), message_encoding="json",
            context=context)
        self.events = LogChannel("/events", context=context)
        self._paths = self._path_lines()
        self._paths_at = -math.inf

    def _path_lines(self) -> list[LinePrimitive]:
        """Every planned path, and the obstacle's, as a line (sampled every PATH_STEP_S)."""
        m = self.mission

        def line(trajectory, end_s: float, rgb) -> LinePrimitive:
            pts = trajectory.position_enu_m(np.arange(0.0, end_s + PATH_STEP_S / 2, PATH_STEP_S))
            return LinePrimitive(type=LinePrimitiveLineType.LineStrip, pose=_pose(0.0, 0.0, 0.0), thickness=0.02,
                                 scale_invariant=False, points=[Point3(x=p[0], y=p[1], z=p[2]) for p in pts],
                                 color=_colour(rgb, 0.5))

        out = [line(v.trajectory, m.duration_s * (1 + m.bounds.gamma_dot_max), self.colour[v.id]) for v in m.vehicles]
        if m.obstacle is not None:
            out.append(line(m.obstacle.trajectory, m.obstacle.horizon_s, OBSTACLE))
        return out

    def log(self, t_s: float, log_time_ns: int, positions: dict, gammas: dict, pace: float, pace_o,
            obstacle_enu_m, events: list = ()) -> None:
        """One instant: ``positions`` vehicle -> (x, y, z), ``gammas`` vehicle -> gamma."""
        m, d_safe = self.mission, self.mission.d_safe_m
        stamp = _stamp(log_time_ns)
        entities = []
        for vid, p in positions.items():
            x, y, z = (float(c) for c in p)
            col = self.colour.get(vid, COLOURS[-1])
            entities.append(SceneEntity(
                timestamp=stamp, frame_id=FRAME, id=f"vehicle/{vid}",
                spheres=[SpherePrimitive(pose=_pose(x, y, z), size=Vector3(x=0.15, y=0.15, z=0.15), color=_colour(col))],
                cylinders=[CylinderPrimitive(pose=_pose(x, y, z), size=Vector3(x=d_safe, y=d_safe, z=0.01),
                                             bottom_scale=1.0, top_scale=1.0, color=_colour(col, 0.25))],
                texts=[TextPrimitive(pose=_pose(x, y, z + 0.3), billboard=True, font_size=14.0, scale_invariant=True,
                                     color=_colour(col), text=vid)]))
        if obstacle_enu_m is not None:
            x, y, z = (float(c) for c in obstacle_enu_m)
            entities.append(SceneEntity(
                timestamp=stamp, frame_id=FRAME, id="obstacle",
                spheres=[SpherePrimitive(pose=_pose(x, y, z), size=Vector3(x=0.2, y=0.2, z=0.2),
                                         color=_colour(OBSTACLE))],
                cylinders=[CylinderPrimitive(pose=_pose(x, y, z), size=Vector3(x=2 * d_safe, y=2 * d_safe, z=0.01),
                                             bottom_scale=1.0, top_scale=1.0, color=_colour(OBSTACLE, 0.3))],
                texts=[TextPrimitive(pose=_pose(x, y, z + 0.35), billboard=True, font_size=14.0, scale_invariant=True,
                                     color=_colour(OBSTACLE), text="obstacle")]))
        if t_s - self._paths_at >= PATHS_EVERY_S:
            self._paths_at = t_s
            entities.append(SceneEntity(timestamp=stamp, frame_id=FRAME, id="paths", lines=self._paths))
        self.scene.log(SceneUpdate(entities=entities), log_time=log_time_ns)
        self.gamma.log({"t_s": t_s, **{v: _num(g) for v, g in gammas.items()}}, log_time=log_time_ns)
        self.pace.log({"t_s": t_s, "pace": _num(pace), "pace_o": _num(pace_o)}, log_time=log_time_ns)
        self.distances.log({"t_s": t_s, **distances(m, positions, obstacle_enu_m)}, log_time=log_time_ns)
        self.log_events(log_time_ns, events)

    def log_events(self, log_time_ns: int, events) -> None:
        stamp = _stamp(log_time_ns)
        for ev in events:
            text = f"t={ev.get('t_s')} s: {ev.get('who')} {ev.get('event')}" + (f" ({ev['why']})" if ev.get("why") else "")
            level = LogLevel.Warning if ev.get("event") in ("left", "stale", "hold", "lagging", "sensor_suspect") \
                else LogLevel.Info
            self.events.log(Log(timestamp=stamp, level=level, message=text, name="pacekeeper", file="", line=0),
                            log_time=log_time_ns)

    def close(self) -> None:
        for ch in (self.scene, self.gamma, self.pace, self.distances, self.events):
            ch.close()


def distances(mission: Mission, positions: dict, obstacle_enu_m) -> dict:
    """Each vehicle's distance to the obstacle and the smallest separation at one instant."""
    real = [v.id for v in mission.vehicles if not v.virtual]
    out = {}
    for vid in real:
        p = positions.get(vid)
        out[f"obstacle_{vid}"] = (float(np.linalg.norm(np.subtract(p, obstacle_enu_m)))
                                  if p is not None and obstacle_enu_m is not None else None)
    pts = [np.asarray(positions[v], dtype=float) for v in real if v in positions]
    sep = [float(np.linalg.norm(a - b)) for i, a in enumerate(pts) for b in pts[i + 1:]]
    out["min_separation_m"] = min(sep) if sep else None
    out["d_safe_m"] = mission.d_safe_m
    return out


def write_mcap(path: Path, mission: Mission, ids: list[str], record, events: list = (),
               start_unix_s: float | None = None) -> Path:
    """``run.mcap``: the run's record on the live view's channels, one message per channel per
    recorded tick (the ticks of ``timeseries.csv``), the events at their times."""
    ctx = foxglove.Context()
    base_ns = int(round((time.time() if start_unix_s is None else start_unix_s) * 1e9))
    path = Path(path)
    pending = sorted((e for e in events if e.get("t_s") is not None), key=lambda e: e["t_s"])
    early = [e for e in events if e.get("t_s") is None]  # before the mission had a time
    real = [i for i, v in enumerate(mission.vehicles) if not v.virtual]
    with foxglove.open_mcap(path, allow_overwrite=True, context=ctx):
        ch = FleetChannels(mission, ctx)
        for r, t in enumerate(record.t_s):
            t = float(t)
            due = early + [e for e in pending if e["t_s"] <= t]
            early, pending = [], [e for e in pending if e["t_s"] > t]
            pos = {ids[i]: record.pos_enu_m[r, i] for i in real if np.all(np.isfinite(record.pos_enu_m[r, i]))}
            ob = record.obstacle_enu_m[r]
            ch.log(t, base_ns + int(round(t * 1e9)), pos, dict(zip(ids, record.gamma[r])), float(record.pace[r]),
                   float(record.pace_o[r]), ob if np.all(np.isfinite(ob)) else None, due)
        for ev in early + pending:  # after the last recorded tick (the fleet leaving at the end)
            ch.log_events(base_ns + int(round(float(ev.get("t_s") or 0.0) * 1e9)), [ev])
        ch.close()
    return path


class LiveView:
    """The fleet live on a Foxglove WebSocket (``ws://HOST:PORT``; Foxglove: Open connection,
    Foxglove WebSocket). Fed the ground station's frames (ground_station/view.py)."""

    def __init__(self, mission: Mission, host: str = "127.0.0.1", port: int = 8765, *,
                 origins: tuple[str, ...] | None = None, token: str | None = None):
        from .live_gate import DEFAULT_ORIGINS, LiveGate, LiveGateError, upstream_tls

        self.context = foxglove.Context()
        cert, key = upstream_tls()
        try:  # on loopback only, TLS on a certificate only the gate trusts: every client comes through the
            # gate, which checks its Origin (live_gate.py)
            self.server = foxglove.start_server(name=f"pacekeeper {mission.name}", host="127.0.0.1", port=0,
                                                context=self.context, tls_cert=cert, tls_key=key)
        except Exception as exc:  # the SDK raises its own error types
            raise LiveViewError(f"live view: cannot start the Foxglove server: {exc}") from exc
        try:
            self.gate = LiveGate(host, port, self.server.port, origins=origins or DEFAULT_ORIGINS, token=token,
                                 upstream_cert=cert)
        except LiveGateError as exc:
            self.server.stop()
            raise LiveViewError(str(exc)) from exc
        self.port = self.gate.port
        self.channels = FleetChannels(mission, self.context)

    def __call__(self, frame) -> None:
        self.channels.log(frame.t_s, time.time_ns(), frame.positions_enu_m, frame.gammas, frame.pace, frame.pace_o,
                          frame.obstacle_enu_m, frame.events)

    def close(self) -> None:
        self.gate.close()
        self.channels.close()
        self.server.stop()
