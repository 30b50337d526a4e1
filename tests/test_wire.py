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
       gd=st.floats(0, 3), role=st.sampled_from(["leader", "follower"]))
def test_state_round_trip(vid, seq, t, g, gd, role):
    m = wire.StateMsg(vid, seq, t, g, gd, role)
    assert wire.decode_state(wire.encode_state(m)) == m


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
    (_state(v=2), "schema"),
    (_state(gamma=math.nan), "non_finite"),
    (_state(gamma_dot=math.inf), "non_finite"),
    (_state(gamma_dot=50.0), "out_of_range"),
    (_state(gamma="1.0"), "malformed"),
    (_state(seq=-1), "malformed"),
    (_state(role="boss"), "malformed"),
    (_state(type="pace"), "malformed"),
])
def test_bad_payloads_are_rejected_with_a_reason(payload, reason):
    with pytest.raises(wire.WireError) as info:
        wire.decode_state(payload)
    assert info.value.reason == reason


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
