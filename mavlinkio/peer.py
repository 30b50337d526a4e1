"""A MAVLink 2 peer that sends to a UDP endpoint and reads what comes back (``udpout``): the
GCS-side link of the ground station and the tests, and the old ``HOST:PORT`` vehicle form.
It is a ``MavConnection``: pymavlink's mavutil underneath, our signed codec on top."""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from .connection import LinkUrl, MavConnection


class MavPeer(MavConnection):
    def __init__(self, host: str, port: int, *, sysid: int = 255, compid: int = mavlink.MAV_COMP_ID_MISSIONPLANNER,
                 signing_key: bytes | None = None):
        super().__init__(LinkUrl("udpout", host=host, port=int(port)), sysid=sysid, compid=compid,
                         signing_key=signing_key)
