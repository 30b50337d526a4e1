"""Reading mission files (YAML) with command-line overrides into a validated ``Mission``."""

from __future__ import annotations

from pathlib import Path

import yaml

from coordination.mission import Mission, MissionError, mission_from_dict


def parse_override(text: str) -> tuple[list[str], object]:
    """``field.path=value``: the value is read as YAML, so ``gains.a=2`` is a number."""
    if "=" not in text:
        raise MissionError("--set", text, "expected field=value, e.g. gains.a=2 or vehicles.0.model.type=ideal")
    key, value = text.split("=", 1)
    parts = [p for p in key.strip().split(".") if p]
    if not parts:
        raise MissionError("--set", text, "empty field name")
    try:
        parsed = yaml.safe_load(value) if value.strip() else None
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
    except OSError as exc:
        raise MissionError(source, "", f"cannot read: {exc.strerror}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "YAML"
        raise MissionError(source, where, f"not valid YAML ({getattr(exc, 'problem', exc)})") from None
    if not isinstance(data, dict):
        raise MissionError(source, "(top level)", "must be a mapping of mission fields")
    return data


def load_mission(path: str | Path, overrides: list[str] | None = None, *, seed: int | None = None) -> Mission:
    """Read, override and validate a mission file."""
    data = read_mission_data(path)
    apply_overrides(data, list(overrides or []))
    if seed is not None:
        data["seed"] = seed
    return mission_from_dict(data, source=str(path))


def dump_mission(mission: Mission) -> str:
    return yaml.safe_dump(mission.resolved, sort_keys=False, default_flow_style=None)
