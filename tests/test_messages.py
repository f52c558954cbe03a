"""Codecs of spec/messages.md, tested on bytes."""

import json
import math
import struct
import zlib

import pytest

from tracker.errors import InputError
from tracker.transport.messages import (UDP_FORMAT, UDP_SIZE, MessageError, Reading, decode_json,
                                        decode_udp, encode_json, encode_udp)

OK = Reading(412, 1765591234.125, 263.41, "ok", 446.59, 251.02)


def _datagram(magic=b"HHT1", seq=7, t=12.5, h=250.25, status=0, pad=b"\0\0\0"):
    body = struct.pack("!4sIdfB", magic, seq, t, h, status) + pad
    return body + struct.pack("!I", zlib.crc32(body))


# --- JSON -----------------------------------------------------------------------------------

def test_json_matches_the_spec_example_byte_for_byte():
    assert encode_json(OK) == (b'{"v": 1, "seq": 412, "t": 1765591234.125, "height_mm": 263.41, '
                               b'"status": "ok", "z_mm": 446.59, "region_height_mm": 251.02}')


def test_json_round_trip_keeps_full_time_precision():
    r = Reading(3, 1765591234.123456789, 250.123456, "held", 700.0)
    back = decode_json(encode_json(r))
    assert back.t_s == r.t_s  # capture time is not rounded
    assert back.height_mm == pytest.approx(250.1235, abs=1e-9)
    assert (back.seq, back.status, back.z_mm) == (3, "held", 700.0)


def test_json_lost_goes_out_as_null_even_with_a_stale_height():
    obj = json.loads(encode_json(Reading(5, 1.0, 249.0, "lost", None)))
    assert obj["height_mm"] is None and obj["z_mm"] is None and obj["status"] == "lost"
    assert obj["region_height_mm"] is None
    assert decode_json(encode_json(Reading(5, 1.0, math.nan, "lost", math.nan))).height_mm is None


@pytest.mark.parametrize("payload,kind", [
    (b"{not json", "json"),
    (b"\xff\xfe", "json"),
    (b"[1, 2]", "json"),
    (b'{"v": 2, "seq": 0, "t": 1.0, "height_mm": 1.0, "status": "ok", "z_mm": null}', "field"),
    (b'{"v": true, "seq": 0, "t": 1.0, "height_mm": 1.0, "status": "ok", "z_mm": null}', "field"),
    (b'{"v": 1, "seq": -1, "t": 1.0, "height_mm": 1.0, "status": "ok", "z_mm": null}', "field"),
    (b'{"v": 1, "seq": 1.5, "t": 1.0, "height_mm": 1.0, "status": "ok", "z_mm": null}', "field"),
    (b'{"v": 1, "seq": 0, "t": "now", "height_mm": 1.0, "status": "ok", "z_mm": null}', "field"),
    (b'{"v": 1, "seq": 0, "t": 1.0, "height_mm": 1.0, "status": "fine", "z_mm": null}', "field"),
    (b'{"v": 1, "seq": 0, "t": 1.0, "height_mm": null, "status": "ok", "z_mm": null}', "field"),
    (b'{"v": 1, "seq": 0, "t": 1.0, "height_mm": NaN, "status": "ok", "z_mm": null}', "field"),
    (b'{"v": 1, "seq": 0, "t": 1.0, "height_mm": "250", "status": "held", "z_mm": null}', "field"),
    (b'{"v": 1, "seq": 0, "t": 1.0, "status": "ok"}', "field"),
])
def test_json_bad_messages_name_their_kind(payload, kind):
    with pytest.raises(MessageError) as info:
        decode_json(payload)
    assert info.value.kind == kind
    assert isinstance(info.value, InputError)


# --- UDP ------------------------------------------------------------------------------------

def test_udp_layout_is_exactly_the_spec_struct():
    assert UDP_FORMAT == "!4sIdfB3xI" and UDP_SIZE == 28
    data = encode_udp(Reading(0x01020304, 2.0, 250.5, "held", 701.0))
    assert len(data) == 28
    assert data[0:4] == b"HHT1"
    assert data[4:8] == b"\x01\x02\x03\x04"  # network byte order
    assert data[8:16] == struct.pack("!d", 2.0)
    assert data[16:20] == struct.pack("!f", 250.5)
    assert data[20] == 1  # held
    assert data[21:24] == b"\0\0\0"
    assert data[24:28] == struct.pack("!I", zlib.crc32(data[:24]))
    assert data == _datagram(seq=0x01020304, t=2.0, h=250.5, status=1)


def test_udp_round_trip_and_statuses():
    for code, status in enumerate(("ok", "held", "lost")):
        h = None if status == "lost" else 251.75
        back = decode_udp(encode_udp(Reading(9, 3.25, h, status, 700.0)))
        assert back == Reading(9, 3.25, h, status, None)  # no z_mm on UDP
        assert encode_udp(Reading(9, 3.25, h, status, None))[20] == code


def test_udp_nan_height_round_trips_as_lost():
    data = encode_udp(Reading(1, 1.0, None, "lost", None))
    assert math.isnan(struct.unpack("!f", data[16:20])[0])
    assert decode_udp(data).height_mm is None
    # a lost reading never leaks a stale height onto the wire
    assert math.isnan(struct.unpack("!f", encode_udp(Reading(1, 1.0, 249.0, "lost", None))[16:20])[0])
    assert decode_udp(_datagram(h=math.nan, status=2)) == Reading(7, 12.5, None, "lost", None)


def test_udp_seq_wraps_at_2_to_32():
    assert decode_udp(encode_udp(Reading(2**32 + 5, 1.0, 1.0, "ok", None))).seq == 5
    assert decode_udp(encode_udp(Reading(2**32 - 1, 1.0, 1.0, "ok", None))).seq == 2**32 - 1


@pytest.mark.parametrize("data,kind", [
    (b"", "length"),
    (_datagram()[:27], "length"),
    (_datagram() + b"\0", "length"),
    (b"x" * 28, "magic"),
    (_datagram(magic=b"HHT2"), "magic"),
    (_datagram()[:24] + b"\0\0\0\0", "crc"),
    (bytes([_datagram()[0]]) + _datagram()[1:10] + b"\x55" + _datagram()[11:], "crc"),
    (_datagram(status=3), "field"),
    (_datagram(h=math.nan, status=0), "field"),  # ok needs a height
    (_datagram(h=math.inf, status=1), "field"),
    (_datagram(t=math.nan), "field"),
])
def test_udp_bad_datagrams_name_their_kind(data, kind):
    with pytest.raises(MessageError) as info:
        decode_udp(data)
    assert info.value.kind == kind


# --- head pose --------------------------------------------------------------------------------

from tracker.transport.messages import (POSE_UDP_SIZE, Pose, decode_pose_json,  # noqa: E402
                                        decode_pose_udp, encode_pose_json, encode_pose_udp)

POSE_OK = Pose(412, 1765591234.125, "ok", 0.12, -0.40, 8.05, 0.10, -1.52, 0.03, 0.61)


def test_pose_json_matches_the_spec_example_byte_for_byte():
    assert encode_pose_json(POSE_OK) == (
        b'{"v": 1, "seq": 412, "t": 1765591234.125, "status": "ok", "tx_mm": 0.12, '
        b'"ty_mm": -0.4, "tz_mm": 8.05, "roll_deg": 0.1, "pitch_deg": -1.52, "yaw_deg": 0.03, '
        b'"rms_mm": 0.61}')
    assert decode_pose_json(encode_pose_json(POSE_OK)) == POSE_OK


def test_pose_lost_has_every_number_null_on_both_transports():
    lost = Pose(9, 2.0, "lost", 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 0.5)  # stale numbers never leave
    obj = json.loads(encode_pose_json(lost))
    assert obj["status"] == "lost"
    assert all(obj[k] is None for k in ("tx_mm", "ty_mm", "tz_mm", "roll_deg", "pitch_deg",
                                        "yaw_deg", "rms_mm"))
    d = encode_pose_udp(lost)
    assert all(math.isnan(x) for x in struct.unpack("!6f", d[16:40]))
    assert decode_pose_udp(d) == Pose(9, 2.0, "lost")


def test_pose_udp_layout_is_the_spec_struct():
    d = encode_pose_udp(POSE_OK)
    assert len(d) == POSE_UDP_SIZE == 48
    magic, seq, t, *vals, status, crc = struct.unpack("!4sId6fB3xI", d)
    assert (magic, seq, t, status) == (b"HHP1", 412, 1765591234.125, 0)
    assert vals == pytest.approx([0.12, -0.40, 8.05, 0.10, -1.52, 0.03], abs=1e-6)
    assert d[41:44] == b"\0\0\0" and crc == zlib.crc32(d[:44])
    back = decode_pose_udp(d)
    assert back.rms_mm is None and back.tz_mm == pytest.approx(8.05, abs=1e-6)


@pytest.mark.parametrize("mutate,kind", [
    (lambda d: d[:47], "length"),
    (lambda d: b"HHT1" + d[4:], "magic"),
    (lambda d: d[:20] + bytes([d[20] ^ 1]) + d[21:], "crc"),
])
def test_pose_udp_bad_datagrams_name_their_kind(mutate, kind):
    with pytest.raises(MessageError) as info:
        decode_pose_udp(mutate(encode_pose_udp(POSE_OK)))
    assert info.value.kind == kind


@pytest.mark.parametrize("payload", [
    b'{"v": 1, "seq": 0, "t": 1.0, "status": "ok", "tx_mm": 1.0}',
    b'{"v": 1, "seq": 0, "t": 1.0, "status": "wobbly"}',
    b'{"v": 2, "seq": 0, "t": 1.0, "status": "lost"}',
    b'not json',
])
def test_pose_json_bad_messages_are_refused(payload):
    with pytest.raises(MessageError):
        decode_pose_json(payload)
