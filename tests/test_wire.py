"""Wire codec round trips and rejections."""

from __future__ import annotations

import math

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fleetlink import wire

ids = st.text(st.characters(min_codepoint=48, max_codepoint=122), min_size=1, max_size=12)


@settings(max_examples=200, deadline=None)
@given(vid=ids, seq=st.integers(0, 2**62), t=st.floats(-100, 1e6), g=st.floats(-1e5, 1e5),
       gd=st.floats(0, 3), role=st.sampled_from(["leader", "follower"]), over=st.booleans())
def test_state_round_trip(vid, seq, t, g, gd, role, over):
    m = wire.StateMsg(vid, seq, t, g, gd, role, over)
    assert wire.decode_state(wire.encode_state(m)) == m


def test_a_state_that_overrides_nothing_is_the_bytes_it_always_was():
    m = wire.StateMsg("a", 1, 0.0, 1.0, 1.0, "leader")
    assert wire.encode_state(m) == _state()
    assert wire.encode_state(wire.StateMsg("a", 1, 0.0, 1.0, 1.0, "leader", True)) == _state(over=True)


@settings(max_examples=100, deadline=None)
@given(seq=st.integers(0, 2**40), t=st.floats(0, 1e5), p=st.floats(0, 3), pd=st.floats(-10, 10))
def test_pace_round_trip(seq, t, p, pd):
    m = wire.PaceMsg(seq, t, p, pd)
    assert wire.decode_pace(wire.encode_pace(m)) == m


def test_sensor_and_epoch_round_trip():
    s = wire.SensorMsg(3, 1.5, (1.0, 2.0, 0.0), (0.4, 0.0, 0.0))
    assert wire.decode_sensor(wire.encode_sensor(s)) == s
    e = wire.EpochMsg(1, 12345.5, 4.0)
    assert wire.decode_epoch(wire.encode_epoch(e)) == e


def _state(**over):
    d = {"v": wire.SCHEMA, "type": "state", "id": "a", "seq": 1, "t": 0.0, "gamma": 1.0, "gamma_dot": 1.0,
         "role": "leader", **over}
    return msgpack.packb(d)


@pytest.mark.parametrize("payload,reason", [
    (b"\xc1\xff garbage", "malformed"),
    (msgpack.packb([1, 2, 3]), "malformed"),
    (_state(v=1), "schema"),
    (_state(v=wire.SCHEMA + 1), "schema"),
    (_state(gamma=math.nan), "non_finite"),
    (_state(gamma_dot=math.inf), "non_finite"),
    (_state(gamma_dot=50.0), "out_of_range"),
    (_state(gamma="1.0"), "malformed"),
    (_state(seq=-1), "malformed"),
    (_state(role="boss"), "malformed"),
    (_state(over=1), "malformed"),  # a flag is true or false, not a number
    (_state(over="yes"), "malformed"),
    (_state(type="pace"), "malformed"),
    (_state(id="a" * 300), "oversized"),  # a state is 256 bytes at most: never decoded
    (_state(extra=[1]), "malformed"),  # a state has no arrays: msgpack stops at the header
    (_state(**{f"k{i}": i for i in range(16)}), "malformed"),  # nor more than 16 fields
])
def test_bad_payloads_are_rejected_with_a_reason(payload, reason):
    with pytest.raises(wire.WireError) as info:
        wire.decode_state(payload)
    assert info.value.reason == reason


def test_the_safe_state_names_its_vehicles_in_one_string():
    m = wire.SafeMsg(4, 2.0, ("robot1", "robot2"))
    assert wire.decode_safe(wire.encode_safe(m)) == m
    assert wire.decode_safe(wire.encode_safe(wire.SafeMsg(5, 2.0, ()))).hold == ()
    for hold in ([["robot1"]] * 100, "robot1,,robot2", 7):  # a list, an empty id, not a string
        payload = msgpack.packb({"v": wire.SCHEMA, "type": "safe", "seq": 1, "t": 0.0, "hold": hold})
        with pytest.raises(wire.WireError):
            wire.decode_safe(payload)


def test_the_obstacle_estimate_round_trips_flat():
    m = wire.ObstacleMsg(5, 1.0, 2.5, 0.9)
    assert wire.decode_obstacle(wire.encode_obstacle(m)) == m
    with pytest.raises(wire.WireError):  # a fleet-sized map is no longer read (too big, too many fields)
        wire.decode_obstacle(msgpack.packb({"v": wire.SCHEMA, "type": "obstacle", "seq": 1, "t": 0.0, "s": 1.0,
                                            "pace_o": 1.0, "gamma_delta": {f"r{i}": 0.0 for i in range(20)}}))


def test_the_worst_payload_within_a_kinds_cap_is_rejected_cheaply():
    """The count that bounds the cost, not a timer: every hostile payload of bench/wire_rejection.py
    that fits a kind's cap is refused by msgpack's container caps or the size check."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("wr", Path(__file__).parent.parent / "bench" / "wire_rejection.py")
    wr = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(wr)
    decoders = {"state": wire.decode_state, "clock_req": wire.decode_clock_request, "sensor": wire.decode_sensor,
                "safe": wire.decode_safe, "obstacle": wire.decode_obstacle, "pace": wire.decode_pace}
    for kind, decode in decoders.items():
        for name, payload in wr.bombs(kind).items():
            assert len(payload) <= wire.LIMITS[kind].max_bytes
            with pytest.raises(wire.WireError) as info:
                decode(payload)
            assert info.value.reason == "malformed", (kind, name)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_random_bytes_never_crash_the_decoder(data):
    try:
        wire.decode_state(data)
    except wire.WireError:
        pass


def test_keys():
    k = wire.Keys("pk", "m")
    assert k.state("a") == "pk/m/agent/a/state"
    assert k.pace == "pk/m/pace" and k.epoch == "pk/m/epoch" and k.alive("a") == "pk/m/alive/a"
