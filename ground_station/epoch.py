"""Mission time 0: the ground station announces the epoch on its own clock (the mission's
reference, fleetlink/clock.py), serves the clock exchange, and writes the notes the tooling off
the fleet link reads (``parts/epoch.json``, ``parts/ready.json``)."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

from fleetlink.clock import ClockServer
from fleetlink.lockstep import LockstepClock
from fleetlink.wire import EpochMsg, encode_epoch

EPOCH_PERIOD_S = 0.2  # real seconds between epoch announcements (late joiners learn it quickly)
EPOCH_SEQ_STEP = 1_000_000  # each incarnation's announcements count on from here: never taken for replays


class FleetNotReady(RuntimeError):
    """Some processes never said they were ready: the mission does not start without them."""

    def __init__(self, missing: list[str], timeout_s: float):
        super().__init__(f"not ready after {timeout_s:g} s: {', '.join(missing)}")
        self.missing = missing


def write_note(run_dir: Path | None, name: str, data: dict) -> None:
    """``parts/<name>`` written whole: readers (another process, a killed writer's next
    incarnation) never see half of one."""
    if run_dir is not None:
        path = Path(run_dir) / "parts" / name
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(data, indent=1, default=float))
        tmp.replace(path)


class Epoch:
    """The epoch's announcements and the reference clock this process's clock maps to UTC once
    (so the epoch crosses machines; the others estimate their offset to it)."""

    def __init__(self, transport, keys, clock, incarnation: int = 0):
        self.transport, self.keys, self.clock = transport, keys, clock
        self._seq = incarnation * EPOCH_SEQ_STEP
        self._utc_base_s = time.time() - time.monotonic()
        self._last_real = -math.inf
        self.server = ClockServer(transport, keys, self.reference_clock)

    def reference_clock(self) -> float:
        """The ground station's clock on the UTC scale: what the epoch and the clock replies are on."""
        return self.clock.monotonic() + self._utc_base_s

    def announce(self, force: bool = False) -> None:
        now = time.monotonic()
        if force or now - self._last_real >= EPOCH_PERIOD_S:
            self._seq += 1
            self.transport.publish(self.keys.epoch, encode_epoch(
                EpochMsg(self._seq, self.clock.epoch_s + self._utc_base_s, self.clock.speedup)))
            self._last_real = now

    def note(self, duration_s: float) -> dict:
        """Mission time 0 on the host's monotonic clock and on the wall clock, for what is not on
        the fleet link: the launcher and container tooling schedule faults by it, and the merge
        maps the vehicles' own (monotonic) truth records to mission time with it."""
        c = self.clock
        if isinstance(c, LockstepClock):  # mission time is granted: the vehicles stamp their truth with it
            return {"clock": "lockstep", "epoch_monotonic_s": 0.0, "epoch_unix_s": time.time(), "epoch_utc_s": 0.0,
                    "speedup": 1.0, "duration_s": duration_s}
        return {"epoch_monotonic_s": c.epoch_s, "epoch_unix_s": time.time() + (c.epoch_s - time.monotonic()),
                "epoch_utc_s": c.epoch_s + self._utc_base_s, "speedup": c.speedup, "duration_s": duration_s}

    def close(self) -> None:
        self.server.close()
