"""pymavlink codec helpers for datagram endpoints."""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mavlink


def new_codec(sysid: int, compid: int) -> mavlink.MAVLink:
    """A MAVLink 2 codec that skips garbage instead of raising on it."""
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    mav.robust_parsing = True
    return mav


def drop_partial_frame(parser: mavlink.MAVLink) -> bool:
    """A datagram carries whole frames: a truncated one left at its end is garbage, and kept it
    would swallow the start of the next (good) datagram. Returns whether one was dropped."""
    if parser.buf_len() == 0:
        return False
    parser.buf = bytearray()
    parser.buf_index = 0
    parser.expected_length = mavlink.HEADER_LEN_V1 + 2
    return True
