"""Reading mission files (YAML) with command-line overrides into a validated ``Mission``."""

from __future__ import annotations

import copy

import math
import re
from pathlib import Path

import yaml

from coordination.mission import CLOCK_MODES, Mission, MissionError, mission_from_dict


class YamlLoader(yaml.SafeLoader):
    """PyYAML's safe loader with YAML 1.2's floats: ``1e-5``, ``2E3`` and ``.5`` are numbers (YAML
    1.1, which PyYAML follows, wants a dot before the exponent and read ``1e-5`` as a string)."""


# after the int resolver (added before this one), so "5" stays an int
YamlLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?$"),
    list("-+0123456789."))


def load_yaml(text: str):
    return yaml.load(text, Loader=YamlLoader)  # noqa: S506 (a SafeLoader subclass)


def parse_override(text: str) -> tuple[list[str], object]:
    """``field.path=value``: the value is read as YAML, so ``gains.a=2`` is a number."""
    if "=" not in text:
        raise MissionError("--set", text, "expected field=value, e.g. gains.a=2 or vehicles.0.model.type=ideal")
    key, value = text.split("=", 1)
    parts = [p for p in key.strip().split(".") if p]
    if not parts:
        raise MissionError("--set", text, "empty field name")
    try:
        parsed = load_yaml(value) if value.strip() else None
    except yaml.YAMLError as exc:
        raise MissionError("--set", key, f"value is not valid YAML: {exc}") from None
    return parts, parsed


def apply_overrides(data: dict, overrides: list[str]) -> dict:
    """Set each ``field.path=value`` in ``data`` (list items by index: ``vehicles.0.role``)."""
    for text in overrides:
        parts, value = parse_override(text)
        node = data
        for depth, part in enumerate(parts[:-1]):
            node = _child(node, part, parts[: depth + 1], create=True)
        last = parts[-1]
        if isinstance(node, list):
            node[_index(node, last, parts)] = value
        elif isinstance(node, dict):
            node[last] = value
        else:
            raise MissionError("--set", ".".join(parts), "cannot set a field inside a plain value")
    return data


def _index(node: list, part: str, parts) -> int:
    try:
        i = int(part)
    except ValueError:
        raise MissionError("--set", ".".join(parts), f"{part!r} is not a list index") from None
    if not -len(node) <= i < len(node):
        raise MissionError("--set", ".".join(parts), f"index {i} out of range (list has {len(node)} items)")
    return i


def _child(node, part, parts, create):
    if isinstance(node, list):
        return node[_index(node, part, parts)]
    if isinstance(node, dict):
        if part not in node or node[part] is None:
            node[part] = {}
        return node[part]
    raise MissionError("--set", ".".join(parts), "cannot set a field inside a plain value")


def read_mission_data(path: str | Path) -> dict:
    source = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise MissionError(source, "", "file not found") from None
    except UnicodeDecodeError as exc:
        raise MissionError(source, f"byte {exc.start}", "not a text file (a mission is YAML in UTF-8)") from None
    except OSError as exc:
        raise MissionError(source, "", f"cannot read: {exc.strerror}") from None
    try:
        data = load_yaml(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "YAML"
        raise MissionError(source, where, f"not valid YAML ({getattr(exc, 'problem', exc)})") from None
    if not isinstance(data, dict):
        raise MissionError(source, "(top level)", "must be a mapping of mission fields")
    return data


# Link faults for every directed link from the environment (a compose deployment passes the
# user's LOSS / DELAY_MS / JITTER_MS to every container under these names).
FAULT_ENV = {"PACEKEEPER_LOSS": "loss probability in [0, 1)", "PACEKEEPER_DELAY_MS": "mean delay [ms] >= 0",
             "PACEKEEPER_JITTER_MS": "delay jitter [ms] >= 0"}


def env_fault_overrides(environ) -> list[str]:
    """``--set`` overrides of ``network.faults.default`` from PACEKEEPER_LOSS, PACEKEEPER_DELAY_MS and
    PACEKEEPER_JITTER_MS; unset or empty variables leave the mission's own faults alone."""
    values = {}
    for name, meaning in FAULT_ENV.items():
        text = (environ.get(name) or "").strip()
        if not text:
            continue
        try:
            x = float(text)
        except ValueError:
            raise MissionError("environment", name, f"{text!r} is not a number ({meaning})") from None
        if not math.isfinite(x) or x < 0 or (name == "PACEKEEPER_LOSS" and x >= 1):
            raise MissionError("environment", name, f"{text!r} is out of range ({meaning})")
        values[name] = x
    out = []
    if "PACEKEEPER_LOSS" in values:
        out.append(f"network.faults.default.loss={{model: bernoulli, p: {values['PACEKEEPER_LOSS']!r}}}")
    if "PACEKEEPER_DELAY_MS" in values:
        out.append(f"network.faults.default.delay.mean_s={values['PACEKEEPER_DELAY_MS'] / 1000.0!r}")
    if "PACEKEEPER_JITTER_MS" in values:
        out.append(f"network.faults.default.delay.jitter_s={values['PACEKEEPER_JITTER_MS'] / 1000.0!r}")
    return out


# The clock mode for every process of a deployment (compose passes the user's CLOCK under this
# name): lockstep, realtime or auto, as the mission field clock.mode.
CLOCK_ENV = "PACEKEEPER_CLOCK"


def env_clock_overrides(environ) -> list[str]:
    """A ``--set clock.mode=...`` from PACEKEEPER_CLOCK; unset or empty leaves the mission's."""
    text = (environ.get(CLOCK_ENV) or "").strip()
    if not text:
        return []
    if text not in CLOCK_MODES:
        raise MissionError("environment", CLOCK_ENV, f"{text!r} is not a clock mode ({', '.join(CLOCK_MODES)})")
    return [f"clock.mode={text}"]


def load_mission(path: str | Path, overrides: list[str] | None = None, *, seed: int | None = None,
                 environ=None) -> Mission:
    """Read, override and validate a mission file; with ``environ``, its PACEKEEPER_* link faults
    and clock mode apply first (the command line's ``--set`` wins)."""
    data = read_mission_data(path)
    env = env_fault_overrides(environ) + env_clock_overrides(environ) if environ is not None else []
    apply_overrides(data, env + list(overrides or []))
    if seed is not None:
        data["seed"] = seed
    try:
        mission = mission_from_dict(data, source=str(path))
    except MissionError as exc:
        raise _blame_override(exc, [("environment", t) for t in env] + [("--set", t) for t in overrides or []],
                              seed) from None
    check_connections(mission, str(path))
    return mission


def _blame_override(exc: MissionError, given: list[tuple[str, str]], seed: int | None) -> MissionError:
    """A field the command line (or the environment) set is its fault, not the mission file's:
    the error names the ``--set`` that gave the bad value."""
    if seed is not None and exc.field == "seed":
        return MissionError("--seed", "seed", exc.reason)
    field = re.sub(r"\[(\d+)\]", r".\1", exc.field or "")  # vehicles[1].x as --set writes it: vehicles.1.x
    for where, text in reversed(given):  # the last one given wins, as in apply_overrides
        key = ".".join(p for p in text.split("=", 1)[0].strip().split(".") if p)
        if key and (field == key or field.startswith(key + ".") or key.startswith(field + ".")):
            return MissionError(f"{where} {text}", exc.field, exc.reason)
    return exc


def mission_connections(mission: Mission, ids: list[str] | None = None, field: str = "connection") -> dict:
    """Vehicle id -> the external autopilot its mission entry names (``mavlink.connection``;
    ``field="gcs_connection"``: the ground station's own link to it)."""
    out = {}
    for vid in mission.ids if ids is None else ids:
        url = mission.mavlink(vid).get(field)
        if url:
            out[vid] = str(url)
    return out


def check_connections(mission: Mission, source: str) -> None:
    """Each vehicle's ``mavlink.connection`` (an external autopilot) must be a MAVLink link."""
    from mavlinkio.connection import LinkUrlError, parse_link_url

    for field in ("connection", "gcs_connection"):
        for vid, url in mission_connections(mission, field=field).items():
            try:
                parse_link_url(url)
            except LinkUrlError as exc:
                raise MissionError(source, f"vehicles[{mission.ids.index(vid)}].mavlink.{field}", str(exc)) from None


SECRET_FIELDS = ("signing_key_hex",)  # under a vehicle's mavlink section


def with_clock(mission: Mission, mode: str) -> Mission:
    """The same mission on another clock mode (``clock.mode``)."""
    data = copy.deepcopy(mission.resolved)
    data["clock"] = {**(data.get("clock") or {}), "mode": mode}
    return mission_from_dict(data, mission.source)


def dump_mission(mission: Mission, *, redact: bool = False) -> str:
    """The resolved mission as YAML; ``redact`` leaves out every secret (the MAVLink signing keys),
    for a copy others may read (the run directory's mission.yaml)."""
    data = copy.deepcopy(mission.resolved)
    if redact:
        for v in data.get("vehicles") or []:
            for f in SECRET_FIELDS:
                (v.get("mavlink") or {}).pop(f, None)
    return yaml.safe_dump(data, sort_keys=False, default_flow_style=None)
