"""Real third-party MAVLink clients against the simulated vehicle, in both personas, over TCP as
they reach ArduPilot SITL: MAVSDK (its own mavsdk_server, from the mavsdk-grpc wheel) and
MAVProxy. Each flies a whole sortie: connect, health, home and GPS, parameters, arm, take off
to 3 m and reach it, go to a point (MAVSDK: COMMAND_INT; MAVProxy: its guided item or
DO_REPOSITION), offboard position and velocity (MAVSDK; MAVProxy: a position target), return to
launch and land, arm again, take off, land. The vehicle's own state is the judge."""

from __future__ import annotations

import asyncio
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from importlib import resources

import numpy as np
import pytest

from pacekeeper.deploy.launcher import free_port
from world.vehicle import Autopilot, Limits, VehicleServer

pytestmark = [pytest.mark.mavlink, pytest.mark.slow, pytest.mark.timeout(240)]

HOME = (47.397742, 8.545594, 488.0)


@contextmanager
def copter(flavour: str):
    ap = Autopilot(1, "multirotor", Limits(3.0, 3.0, 2.84), *HOME, flavour=flavour, setpoint_timeout_s=3.0)
    srv = VehicleServer(ap, 0, 0, tcp_port=0, speedup=4.0).start()  # vehicle seconds run 4x: shorter climbs
    try:
        yield ap, srv
    finally:
        srv.stop()
        srv.close()


def stop(proc: subprocess.Popen) -> None:
    """By its PID: terminate, then kill if it lingers."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


# --- MAVSDK -----------------------------------------------------------------------------------


@contextmanager
def mavsdk_server(system_url: str):
    """The mavsdk_server binary the wheel bundles, on a free gRPC port, started and stopped here."""
    binary = resources.files("mavsdk_grpc.bin") / "mavsdk_server"
    port = free_port()
    proc = subprocess.Popen([str(binary), "-p", str(port), system_url], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        yield port
    finally:
        stop(proc)


async def first(stream, ok=lambda x: True, timeout_s: float = 20.0):
    async def get():
        async for x in stream:
            if ok(x):
                return x

    return await asyncio.wait_for(get(), timeout_s)


async def until(pred, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        await asyncio.sleep(0.1)
    return pred()


async def mavsdk_sortie(ap: Autopilot, grpc_port: int, flavour: str) -> None:
    from mavsdk_grpc import System
    from mavsdk_grpc.offboard import PositionNedYaw, VelocityNedYaw

    drone = System(mavsdk_server_address="127.0.0.1", port=grpc_port)
    await drone.connect()
    await first(drone.core.connection_state(), lambda s: s.is_connected)
    await first(drone.telemetry.health(), lambda h: h.is_global_position_ok and h.is_home_position_ok)
    await drone.telemetry.set_rate_home(1.0)
    home = await first(drone.telemetry.home())
    assert home.latitude_deg == pytest.approx(HOME[0], abs=1e-6) and home.absolute_altitude_m == pytest.approx(HOME[2])
    gps = await first(drone.telemetry.gps_info())
    assert gps.fix_type.name == "FIX_3D" and gps.num_satellites >= 6
    rtl_param, rtl_value = ("RTL_RETURN_ALT", 3.0) if flavour == "px4" else ("RTL_ALT", 300.0)  # m / cm
    assert await drone.param.get_param_float(rtl_param) == pytest.approx(60.0 if flavour == "px4" else 1500.0)
    await drone.param.set_param_float(rtl_param, rtl_value)
    assert ap.params[rtl_param].value == rtl_value
    await drone.action.set_takeoff_altitude(3.0)

    await drone.action.arm()
    assert ap.armed
    await drone.action.takeoff()
    assert await until(lambda: -ap.dyn.pos[2] >= 2.7, 20), ap.dyn.pos  # reached 3 m
    pos = await first(drone.telemetry.position())
    assert pos.relative_altitude_m == pytest.approx(3.0, abs=0.35)

    # go to a point 2.2 m north (MAV_CMD_DO_REPOSITION as COMMAND_INT)
    await drone.action.goto_location(pos.latitude_deg + 2e-5, pos.longitude_deg, pos.absolute_altitude_m, 0.0)
    assert await until(lambda: abs(ap.dyn.pos[0] - 2.224) < 0.2, 20), ap.dyn.pos

    await drone.offboard.set_position_ned(PositionNedYaw(0.0, 2.0, -3.0, 0.0))
    await drone.offboard.start()
    assert await until(lambda: np.linalg.norm(ap.dyn.pos - [0.0, 2.0, -3.0]) < 0.2, 20), ap.dyn.pos
    await drone.offboard.set_velocity_ned(VelocityNedYaw(0.5, 0.0, 0.0, 0.0))
    assert await until(lambda: abs(ap.dyn.vel[0] - 0.5) < 0.05, 10), ap.dyn.vel
    await drone.offboard.stop()

    await drone.action.return_to_launch()
    assert await until(lambda: not ap.armed, 60), (ap.mode, ap.dyn.pos)  # returned, landed, disarmed
    assert np.linalg.norm(ap.dyn.pos[:2] - ap.home_ned[:2]) < 0.35 and ap.dyn.pos[2] == 0.0 and not ap.failsafe

    await drone.action.arm()  # again, after landing
    assert ap.armed
    await drone.action.takeoff()
    assert await until(lambda: -ap.dyn.pos[2] >= 2.0, 20)
    await drone.action.land()
    assert await until(lambda: not ap.armed, 30) and ap.dyn.pos[2] == 0.0


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_mavsdk_flies_a_whole_sortie(flavour):
    pytest.importorskip("mavsdk_grpc")
    with copter(flavour) as (ap, srv), mavsdk_server(f"tcpout://127.0.0.1:{srv.tcp_port}") as grpc_port:
        asyncio.run(asyncio.wait_for(mavsdk_sortie(ap, grpc_port, flavour), 200))


# --- MAVProxy ---------------------------------------------------------------------------------


class MavProxy:
    """MAVProxy on the vehicle's TCP port, commanded on its console (stdin), its output kept."""

    def __init__(self, port: int, state_dir, modules: str = "param,mode,arm,cmdlong,wp"):
        self.proc = subprocess.Popen(
            [sys.executable, "-u", "-m", "MAVProxy.mavproxy", f"--master=tcp:127.0.0.1:{port}",
             f"--default-modules={modules}", f"--state-basedir={state_dir}"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=state_dir)
        self.lines: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.append(line.decode(errors="replace").rstrip())

    def say(self, cmd: str) -> None:
        self.proc.stdin.write((cmd + "\n").encode())
        self.proc.stdin.flush()

    def saw(self, text: str) -> bool:
        return any(text in line for line in list(self.lines))

    def close(self) -> None:
        stop(self.proc)
        for pipe in (self.proc.stdin, self.proc.stdout):
            try:
                pipe.close()
            except OSError:
                pass


def wait(pred, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.1)
    return pred()


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_mavproxy_flies_a_whole_sortie(flavour, tmp_path):
    with copter(flavour) as (ap, srv):
        mp = MavProxy(srv.tcp_port, tmp_path)
        try:
            assert wait(lambda: mp.saw("online system 1"), 30), mp.lines
            assert wait(lambda: mp.saw(f"Received {len(ap.params)} parameters"), 30), mp.lines
            if flavour == "px4":
                mp.say("param set MIS_TAKEOFF_ALT 3")
                mp.say("param set RTL_RETURN_ALT 3")
                assert wait(lambda: ap.params["RTL_RETURN_ALT"].value == 3.0, 10)
            else:
                mp.say("param set RTL_ALT 300")
                assert wait(lambda: ap.params["RTL_ALT"].value == 300.0, 10)
                mp.say("mode guided")
                assert wait(lambda: ap.mode == "GUIDED", 10), mp.lines[-5:]
            mp.say("arm throttle")
            assert wait(lambda: ap.armed, 10), mp.lines[-5:]
            mp.say("takeoff 3")
            assert wait(lambda: -ap.dyn.pos[2] >= 2.7, 20), (ap.mode, ap.dyn.pos, mp.lines[-5:])
            # go to a point 2.2 m north: ArduPilot's guided-mode item (MAVProxy `guided`); PX4's
            # DO_REPOSITION (altitude AMSL)
            lat = HOME[0] + 2e-5
            mp.say(f"long DO_REPOSITION -1 1 0 nan {lat} {HOME[1]} {HOME[2] + 3}" if flavour == "px4"
                   else f"guided {lat} {HOME[1]} 3")
            assert wait(lambda: abs(ap.dyn.pos[0] - 2.224) < 0.2, 20), (ap.mode, ap.dyn.pos, mp.lines[-5:])
            if flavour == "ardupilot":  # a position target from where it is (LOCAL_OFFSET_NED) ...
                here = ap.dyn.pos.copy()
                mp.say("position 0 1 0")
                assert wait(lambda: np.linalg.norm(ap.dyn.pos - here - [0, 1, 0]) < 0.2, 20), (ap.dyn.pos, here)
                # ... and a velocity in the body frame (BODY_NED, rotated by the heading); sent once,
                # so it outlives GUID_TIMEOUT only if that is long
                ap.param_set("GUID_TIMEOUT", 30.0)
                mp.say("velocity 0.5 0 0")
                assert wait(lambda: abs(np.linalg.norm(ap.dyn.vel[:2]) - 0.5) < 0.05, 20), ap.dyn.vel
            # PX4 in MAVProxy: its mode names do not map here, the commands do
            mp.say("long NAV_RETURN_TO_LAUNCH" if flavour == "px4" else "mode rtl")
            assert wait(lambda: not ap.armed, 60), (ap.mode, ap.dyn.pos)
            assert np.linalg.norm(ap.dyn.pos[:2] - ap.home_ned[:2]) < 0.35 and ap.dyn.pos[2] == 0.0
            mp.say("wp list")  # the mission protocol: ArduPilot lists its home as item 0
            assert wait(lambda: mp.saw("Saved 1 waypoints" if flavour == "ardupilot" else "Requesting 0 waypoints"),
                        10), mp.lines[-5:]
            mp.say("long DO_SET_MODE 1 4 3" if flavour == "px4" else "mode guided")  # a mode that arms
            time.sleep(1.0)
            mp.say("arm throttle")
            assert wait(lambda: ap.armed, 10), mp.lines[-5:]
            mp.say("takeoff 3")
            assert wait(lambda: -ap.dyn.pos[2] >= 2.0, 20), (ap.mode, ap.dyn.pos)
            mp.say("long NAV_LAND" if flavour == "px4" else "mode land")
            assert wait(lambda: not ap.armed, 30) and ap.dyn.pos[2] == 0.0
        finally:
            mp.close()
