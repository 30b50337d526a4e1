"""Mission files: the shipped missions validate; every kind of mistake names file, field and reason."""

from __future__ import annotations

import copy

import pytest
import yaml

from coordination.mission import MissionError, mission_from_dict
from pacekeeper.missionfile import apply_overrides, load_mission

from .conftest import CONFIGS, minimal_mission


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("*.yaml")), ids=lambda p: p.name)
def test_shipped_missions_are_valid(path):
    m = load_mission(path)
    assert m.version == 1 and m.n_leaders >= 1


def test_defaults_are_written_into_the_resolved_mission():
    m = mission_from_dict(minimal_mission())
    assert m.resolved["network"]["topology"] == "all_to_all"
    assert m.resolved["rate_hz"] == 50
    assert m.resolved["initial"] == {"gamma_s": 0.0, "gamma_dot": 1.0, "chi_i": 1.0}
    # the resolved mapping is itself a valid mission that gives the same result
    again = mission_from_dict(copy.deepcopy(m.resolved))
    assert again.network.edges == m.network.edges


def _set(data, path, value):
    node = data
    parts = path.split(".")
    for p in parts[:-1]:
        node = node[int(p)] if isinstance(node, list) else node[p]
    last = parts[-1]
    if value is _DELETE:
        del node[last]
    elif isinstance(node, list):
        node[int(last)] = value
    else:
        node[last] = value
    return data


_DELETE = object()

MISTAKES = [
    # (what, field to change, new value, field named in the error, words in the reason)
    ("missing field", "d_safe_m", _DELETE, "d_safe_m", "missing required field"),
    ("wrong type", "duration_s", "long", "duration_s", "must be a number"),
    ("negative gain", "gains.b", -1.0, "gains.b", "must be > 0"),
    ("bound outside (0, 1)", "bounds.gamma_dot_max", 1.5, "bounds.gamma_dot_max", "must be < 1"),
    ("zero leaders", "vehicles.0.role", "follower", "vehicles", "role: leader"),
    ("unknown role", "vehicles.1.role", "boss", "vehicles[1].role", "must be one of leader, follower"),
    ("unknown vehicle in an edge", "network", {"edges": [["a", "zz"]]}, "network.edges[0].b", "unknown vehicle 'zz'"),
    ("self loop", "network", {"edges": [["a", "a"]]}, "network.edges[0]", "own neighbour"),
    ("disconnected graph", "vehicles", None, "network", "not connected"),
    ("unknown topology", "network", {"topology": "mesh"}, "network.topology", "must be one of"),
    ("typo in a field", "gains.kk", 1.0, "gains.kk", "unknown field"),
    ("bad version", "version", 7, "version", "unsupported schema version 7"),
    ("NaN value", "gains.a", float("nan"), "gains.a", "must be finite"),
    ("probability above 1", "network", {"faults": {"default": {"loss": {"model": "bernoulli", "p": 1.5}}}},
     "network.faults.default.loss.p", "must be <= 1"),
    ("duplicate id", "vehicles.1.id", "a", "vehicles[1].id", "duplicate vehicle id"),
    ("unknown trajectory", "vehicles.0.trajectory", {"type": "spiral"}, "vehicles[0].trajectory.type", "must be one of"),
    ("negative radius", "vehicles.0.trajectory.radius_m", -1, "vehicles[0].trajectory.radius_m", "must be > 0"),
    ("pace schedule out of order", "pace", {"schedule": [{"t_s": 5, "pace": 1.0}, {"t_s": 2, "pace": 0.9}]},
     "pace.schedule[1].t_s", "must increase"),
    ("pace outside eq. 19", "pace", {"schedule": [{"t_s": 0, "pace": 1.5}]}, "pace.schedule[0].pace", "must lie in"),
    ("case 1 with negative gamma_safe", "avoidance", {"enabled": False, "case": 1, "gamma_safe_s": -2},
     "avoidance.gamma_safe_s", "case 1 needs gamma_safe_s > 0"),
    ("avoidance without obstacle", "avoidance", {"enabled": True}, "avoidance.enabled", "needs an obstacle"),
    ("partition with unknown vehicle", "network",
     {"faults": {"partitions": [{"start_s": 1, "end_s": 2, "groups": [["q"]]}]}},
     "network.faults.partitions[0].groups[0].0", "unknown vehicle 'q'"),
    ("bad MAVLink signing secret", "vehicles.1.mavlink", {"signing_key_hex": "zz"},
     "vehicles[1].mavlink.signing_key_hex", "64 hex digits"),
    ("MAVLink system id out of range", "vehicles.1.mavlink", {"sysid": 300}, "vehicles[1].mavlink.sysid", "at most 250"),
    ("window that ends first", "network", {"faults": {"down": [{"from": "a", "start_s": 3, "end_s": 1}]}},
     "network.faults.down[0].end_s", "must be after start_s"),
]


@pytest.mark.parametrize("what,field,value,named,reason", MISTAKES, ids=[m[0] for m in MISTAKES])
def test_each_mistake_gets_one_clear_error(tmp_path, what, field, value, named, reason):
    data = minimal_mission()
    if what == "disconnected graph":
        data["vehicles"].append({"id": "c", "role": "follower", "trajectory": {"type": "hover", "position_m": [5, 5, 0]}})
        data["network"] = {"edges": [["a", "b"]]}
    else:
        _set(data, field, value)
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(MissionError) as info:
        load_mission(path)
    err = info.value
    assert err.source == str(path)
    assert err.field == named, str(err)
    assert reason in err.reason, str(err)
    assert str(err).startswith(f"{path}: {named}: ")


def test_file_level_errors(tmp_path):
    with pytest.raises(MissionError, match="file not found"):
        load_mission(tmp_path / "nope.yaml")
    bad = tmp_path / "syntax.yaml"
    bad.write_text("version: 1\nname: [unclosed\n")
    with pytest.raises(MissionError, match=r"syntax.yaml: line \d+, column \d+: not valid YAML"):
        load_mission(bad)
    top = tmp_path / "list.yaml"
    top.write_text("- 1\n- 2\n")
    with pytest.raises(MissionError, match="must be a mapping"):
        load_mission(top)


@pytest.mark.parametrize("content", [b"\x89PNG\r\n\x1a\n\x00\x00\xff\xfe", "name: caf\u00e9\n".encode("latin-1")])
def test_a_binary_or_non_utf8_file_is_a_bad_input_named_not_a_traceback(tmp_path, capsys, content):
    from pacekeeper.cli import main

    bad = tmp_path / "picture.yaml"
    bad.write_bytes(content)
    with pytest.raises(MissionError, match=r"picture.yaml: byte \d+: not a text file"):
        load_mission(bad)
    for command in ("check", "sim"):
        assert main([command, str(bad)]) == 2  # a bad input, not "the mission has errors" (1)
        assert "picture.yaml: byte" in capsys.readouterr().err


def test_overrides():
    data = minimal_mission()
    apply_overrides(data, ["gains.a=2", "vehicles.1.model.type=ideal", "network.faults.default.loss.p=0.3"])
    assert data["gains"]["a"] == 2
    assert data["vehicles"][1]["model"]["type"] == "ideal"
    assert data["network"]["faults"]["default"]["loss"]["p"] == 0.3
    with pytest.raises(MissionError, match="out of range"):
        apply_overrides(data, ["vehicles.9.role=leader"])
    with pytest.raises(MissionError, match="expected field=value"):
        apply_overrides(data, ["gains.a"])


def test_cli_reports_errors_in_one_line(tmp_path, capsys):
    from pacekeeper.cli import main

    path = tmp_path / "m.yaml"
    data = minimal_mission()
    data["gains"]["b"] = -3
    path.write_text(yaml.safe_dump(data))
    assert main(["check", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: {path}: gains.b: must be > 0 (got -3)"]


def test_numbers_are_read_as_yaml_12_in_files_and_overrides(tmp_path, mission_72_data):
    """Issue: what the user sees. ``1e-5`` is a number (PyYAML's YAML 1.1 reads it as a string);
    ``5`` stays an integer."""
    import yaml

    from pacekeeper.missionfile import load_mission, parse_override

    assert parse_override("network.faults.default.loss.p=1e-5")[1] == 1e-5
    assert parse_override("seed=5")[1] == 5 and isinstance(parse_override("seed=5")[1], int)
    text = yaml.safe_dump(mission_72_data).replace("d_safe_m: 0.4", "d_safe_m: 4e-1")
    assert "4e-1" in text
    path = tmp_path / "m.yaml"
    path.write_text(text)
    m = load_mission(str(path), ["network.faults.default.loss.p=1e-5", "network.faults.default.loss.model=bernoulli"])
    assert m.d_safe_m == 0.4 and m.network.faults.default.loss.p == 1e-5 and m.seed == 2


def test_every_option_of_every_command_says_what_it_does():
    import argparse

    from pacekeeper.cli import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    silent = [(name, a.option_strings or a.dest) for name, p in sub.choices.items() for a in p._actions
              if not isinstance(a, argparse._HelpAction) and a.help != argparse.SUPPRESS and not a.help]
    assert silent == []


def test_a_bad_override_is_blamed_on_the_override_not_the_mission_file(capsys):
    """Issue: what the user sees. ``--set gains.a=-1`` is the command line's mistake: the error
    names the --set that gave it (a field the file set wrong still names the file)."""
    from pacekeeper.cli import main

    path = "configs/paper-7.2-collision-avoidance.yaml"
    assert main(["check", path, "--set", "gains.a=-1"]) == 2
    assert capsys.readouterr().err.strip() == "error: --set gains.a=-1: gains.a: must be > 0 (got -1)"
    assert main(["check", path, "--set", "vehicles.1.trajectory.radius_m=-2"]) == 2
    assert capsys.readouterr().err.strip() == (
        "error: --set vehicles.1.trajectory.radius_m=-2: vehicles[1].trajectory.radius_m: must be > 0 (got -2)")


@pytest.mark.timeout(60)
def test_version_and_help_import_nothing_heavy():
    """``--version`` and every ``--help`` are argparse alone: numpy, scipy, zenoh and matplotlib
    (seconds of import on a small machine) wait until a command runs."""
    import subprocess
    import sys

    code = ("import sys\nfrom pacekeeper.cli import build_parser\n"
            "for argv in (['--version'], ['--help'], ['run', '--help'], ['check', '--help']):\n"
            "    try:\n        build_parser().parse_args(argv)\n    except SystemExit:\n        pass\n"
            "print(sorted(m for m in ('numpy', 'scipy', 'zenoh', 'matplotlib', 'pymavlink') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=50, check=True)
    assert out.stdout.strip().splitlines()[-1] == "[]", out.stdout
    assert "pacekeeper 0.1.0" in out.stdout


def test_a_misspelled_field_is_named_with_a_did_you_mean(tmp_path):
    data = minimal_mission()
    data["dsafe_m"] = data.pop("d_safe_m")
    path = tmp_path / "typo.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(MissionError) as info:
        load_mission(path)
    assert info.value.field == "d_safe_m" and "there is 'dsafe_m': did you mean 'd_safe_m'?" in info.value.reason
    data = minimal_mission()
    data["vehicles"][0]["trajectory"]["omega_rads"] = 0.2  # beside the right one: unknown
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(MissionError) as info:
        load_mission(path)
    assert info.value.field.endswith("omega_rads") and "did you mean 'omega_radps'?" in info.value.reason
