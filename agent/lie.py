"""An insider's lie, injected for tests of the ground station's dispute rule (docs/law.md,
disputed states; docs/security.md): the agent flies its vehicle as the law says, but tells the
fleet its gamma is ``offset_s`` further along than it is, from ``from_s`` until ``until_s``
(mission seconds). It is what a compromised companion computer with the vehicle's key can do."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

_SPEC = re.compile(r"^lie:(?P<id>[^+\-@:]+)(?P<offset>[+-][0-9.]+(?:e[+-]?\d+)?)s?@(?P<from>[0-9.]+)"
                   r"(?::until@(?P<until>[0-9.]+))?$")


class LieError(ValueError):
    """A lie's spec that cannot be read."""


@dataclass(frozen=True)
class StateLie:
    target: str
    offset_s: float
    from_s: float = 0.0
    until_s: float = math.inf

    @classmethod
    def parse(cls, text: str) -> "StateLie":
        """``lie:ID+1.0@20`` (from 20 s on) or ``lie:ID-1@20:until@52``."""
        m = _SPEC.match(text.strip())
        if m is None:
            raise LieError("expected lie:ID+OFFSET@T[:until@T2] (virtual seconds, mission seconds), e.g. "
                           "lie:robot2+1.0@20:until@52")
        until = float(m["until"]) if m["until"] else math.inf
        lie = cls(m["id"], float(m["offset"]), float(m["from"]), until)
        if not math.isfinite(lie.offset_s) or lie.offset_s == 0.0:
            raise LieError(f"the offset must be a non-zero number of seconds, got {m['offset']!r}")
        if lie.until_s <= lie.from_s:
            raise LieError("until must come after the start")
        return lie

    def spec(self) -> str:
        until = f":until@{self.until_s:g}" if math.isfinite(self.until_s) else ""
        return f"lie:{self.target}{self.offset_s:+g}@{self.from_s:g}{until}"

    def gamma_said_s(self, gamma_s: float, t_s: float) -> float:
        """The gamma the lying agent publishes at mission time ``t_s``."""
        return gamma_s + self.offset_s if self.from_s <= t_s < self.until_s else gamma_s
