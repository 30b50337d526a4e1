"""Shared test helpers: mission construction without files."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"


class MachineDisturbance(UserWarning):
    """A real-time run the machine stalled (a freeze, a lag, a starved process): reported in the
    test summary, never an error (pyproject.toml's filterwarnings shows it once)."""


def load_yaml(name: str) -> dict:
    return yaml.safe_load((CONFIGS / name).read_text())


@pytest.fixture(autouse=True)
def every_run_directory_is_judged_alike(request):
    """Every run directory a test makes in its tmp_path:

    - ``pacekeeper verify`` with no options exits with the run's own verdict (the code ``run``,
      ``demo``, ``compose-run`` and ``sim`` exit with: one judging function);
    - an agent is disputed (its word not where its vehicle is, docs/law.md) only in a run with
      an injected lie, or where a test marked ``disputed`` says why and checks it: a healthy
      fleet, a restart, a pause, a dead vehicle or a lost ground station never trips the rule."""
    yield
    root = getattr(request.node, "funcargs", {}).get("tmp_path")  # the folder outlives its fixture
    if root is None:
        return
    import contextlib
    import io
    import json

    from pacekeeper.cli import main
    from pacekeeper.report.verify import verdict

    for path in root.rglob("summary.json"):
        try:
            s = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        if not isinstance(s, dict) or "d_safe_m" not in s:
            continue  # not a run's summary (a test's own file)
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            got = main(["verify", str(path.parent)])
        if got != verdict(s)[0]:
            pytest.fail(f"{path.parent}: verify exits {got}, the run's verdict is {verdict(s)}")
        if s.get("disputes") and not s.get("lies") and request.node.get_closest_marker("disputed") is None:
            pytest.fail(f"{path.parent}: agents disputed without a lie: {s['disputes']}")


@pytest.fixture
def mission_71_data() -> dict:
    return copy.deepcopy(load_yaml("paper-7.1-time-coordination.yaml"))


@pytest.fixture
def mission_72_data() -> dict:
    return copy.deepcopy(load_yaml("paper-7.2-collision-avoidance.yaml"))


def minimal_mission(**extra) -> dict:
    data = {
        "version": 1,
        "name": "t",
        "duration_s": 10,
        "rate_hz": 50,
        "d_safe_m": 0.4,
        "gains": {"a": 1.0, "b": 1.5, "k": 0.5},
        "bounds": {"gamma_dot_max": 0.2, "gamma_ddot_max": 0.1, "pace_dot_max": 0.2, "pace_ddot_max": 0.1},
        "vehicles": [
            {"id": "a", "role": "leader", "trajectory": {"type": "circle", "radius_m": 1.5, "omega_radps": 0.15}},
            {"id": "b", "role": "follower",
             "trajectory": {"type": "circle", "radius_m": 1.5, "omega_radps": 0.15, "phase_rad": 3.14159}},
        ],
    }
    data.update(extra)
    return data


@pytest.fixture
def zenoh_endpoint():
    """A router-mode zenoh session on a free loopback port, multicast scouting off."""
    from fleetlink.transport import ZenohOptions, ZenohTransport
    from pacekeeper.deploy.launcher import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = ZenohTransport(ZenohOptions(listen=(endpoint,), mode="router", insecure=True))
    try:
        yield endpoint
    finally:
        router.close()
