"""Zenoh and UDP endpoints with real sessions and sockets on 127.0.0.1 (multicast scouting off)."""

import argparse
import json
import logging
import socket
import struct
import threading
import time
import zlib

import pytest

from tracker.errors import InputError, TrackerError
from tracker.transport import zenoh_io
from tracker.transport.fanout import FanOut, Publisher
from tracker.transport.messages import Reading, encode_json, encode_udp
from tracker.transport.udp_io import (SeqFilter, UdpPublisher, UdpReceiver, parse_hostport,
                                      seq_newer)
from tracker.transport.zenoh_io import (JsonPublisher, JsonSubscriber, ZenohPublisher,
                                        ZenohSubscriber, add_zenoh_arguments, config_from_args,
                                        make_config, open_session)

WAIT_S = 10.0  # upper bound on waiting for delivery; a pass never takes it


def free_port(kind=socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(predicate, poke=None, timeout_s=WAIT_S) -> bool:
    """Poll `predicate` (calling `poke` between polls, e.g. to re-publish) until true or timeout."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        if poke is not None:
            poke()
        time.sleep(0.01)
    return predicate()


def reading(seq, h=250.0, status="ok", t=None):
    # A lost reading has no tip: its depth is null on the wire, like its height.
    return Reading(seq, 1000.0 + seq / 30 if t is None else t, h, status,
                   None if status == "lost" else 700.0)


@pytest.fixture
def endpoint():
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def pair(endpoint):
    """A publisher-side peer listening on a free loopback port and a subscriber-side peer connected to it."""
    pub_session = open_session(make_config(listen=endpoint))
    sub_session = open_session(make_config(connect=endpoint))
    yield pub_session, sub_session
    sub_session.close()
    pub_session.close()


# --- Zenoh configuration ---------------------------------------------------------------------

def test_default_config_is_a_loopback_peer_without_scouting(endpoint):
    cfg = make_config(listen=endpoint)
    assert json.loads(cfg.get_json("mode")) == "peer"
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    # exactly our endpoint: not Zenoh's default peer listener on every interface
    assert json.loads(cfg.get_json("listen/endpoints")) == [endpoint]
    assert json.loads(cfg.get_json("connect/endpoints")) == []
    sub = make_config(connect=endpoint)
    assert json.loads(sub.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]  # loopback only
    assert json.loads(sub.get_json("connect/endpoints")) == [endpoint]


def test_arguments_give_listen_for_publishers_and_connect_for_subscribers(endpoint):
    for publisher in (True, False):
        parser = argparse.ArgumentParser()
        add_zenoh_arguments(parser, publisher=publisher)
        args = parser.parse_args([])
        assert args.zenoh_endpoint == zenoh_io.DEFAULT_ENDPOINT == "tcp/127.0.0.1:7447"
        assert args.zenoh_config is None
        args = parser.parse_args(["--zenoh-endpoint", endpoint])
        cfg = config_from_args(args, publisher=publisher)
        listen, connect = ([endpoint], []) if publisher else (["tcp/127.0.0.1:0"], [endpoint])
        assert json.loads(cfg.get_json("listen/endpoints")) == listen
        assert json.loads(cfg.get_json("connect/endpoints")) == connect


def _assert_one_clear_line(exc: InputError, *words):
    text = str(exc)
    assert "\n" not in text and ".rs:" not in text, text
    for word in words:
        assert word in text, text


def test_bad_zenoh_config_files_give_one_line_input_errors(tmp_path):
    with pytest.raises(InputError) as info:
        make_config(tmp_path / "missing.json5")
    _assert_one_clear_line(info.value, "missing.json5", "no such file")
    bad = tmp_path / "bad.json5"
    bad.write_text("{mode: peer,,, ")
    with pytest.raises(InputError) as info:
        make_config(bad)
    _assert_one_clear_line(info.value, "bad.json5")
    wrong = tmp_path / "wrong.json5"
    wrong.write_text("{mode: 'banana'}")
    with pytest.raises(InputError) as info:
        make_config(str(wrong))
    _assert_one_clear_line(info.value, "wrong.json5", "banana")
    # ... and through the argument group, as a CLI would use it
    parser = argparse.ArgumentParser()
    add_zenoh_arguments(parser, publisher=True)
    with pytest.raises(InputError):
        config_from_args(parser.parse_args(["--zenoh-config", str(bad)]), publisher=True)


def test_a_good_config_file_is_used_unchanged(tmp_path, endpoint):
    path = tmp_path / "z.json5"
    path.write_text("// a comment, JSON5\n{mode: 'peer', scouting: {multicast: {enabled: false}},\n"
                    f" listen: {{endpoints: ['{endpoint}']}}, connect: {{endpoints: []}}}}\n")
    cfg = make_config(path, listen="tcp/127.0.0.1:1", connect="tcp/127.0.0.1:2")
    assert json.loads(cfg.get_json("listen/endpoints")) == [endpoint]
    assert json.loads(cfg.get_json("connect/endpoints")) == []
    open_session(cfg).close()


@pytest.mark.parametrize("bad", ["garbage", "tcp/127.0.0.1:99999", ""])
def test_bad_endpoint_is_an_input_error(bad):
    with pytest.raises(InputError) as info:
        make_config(listen=bad)
    _assert_one_clear_line(info.value, "endpoint")


def test_busy_endpoint_gives_one_line_input_error(endpoint):
    first = open_session(make_config(listen=endpoint))
    try:
        with pytest.raises(InputError) as info:
            open_session(make_config(listen=endpoint))
        _assert_one_clear_line(info.value, "already in use", endpoint.split("/")[1])
    finally:
        first.close()


# --- Zenoh publish / subscribe ---------------------------------------------------------------

def test_reading_round_trip_between_two_peer_sessions(pair):
    pub_session, sub_session = pair
    got, raw = [], []
    sub = ZenohSubscriber(sub_session, "rt/head/height", got.append)
    raw_sub = sub_session.declare_subscriber(
        "rt/head/height", lambda s: raw.append((s.payload.to_bytes(), str(s.encoding))))
    pub = ZenohPublisher(pub_session)
    assert pub.key == zenoh_io.DEFAULT_KEY
    probe = reading(0)
    assert wait_until(lambda: got, lambda: pub.publish(probe)), "no sample crossed the link"
    start = len(got)
    sent = [reading(i, h=240.0 + i / 8) for i in range(1, 40)] + [reading(40, None, "lost")]
    for r in sent:
        pub.publish(r)
    assert wait_until(lambda: len(got) >= start + len(sent))
    assert [r for r in got[start:] if r.seq > 0] == sent  # in order, each field intact
    # The raw subscriber's callback runs on its own: wait for it to see the last sample too.
    assert wait_until(lambda: raw and raw[-1][0] == encode_json(sent[-1]))
    assert raw[-1] == (encode_json(sent[-1]), "application/json")
    assert sub.counts["accepted"] == len(got) and sub.counts["json"] == sub.counts["field"] == 0
    raw_sub.undeclare()
    sub.close()
    pub.close()


def test_malformed_samples_are_counted_not_fatal(pair):
    pub_session, sub_session = pair
    got, errors = [], []
    sub = ZenohSubscriber(sub_session, "rt/head/height", got.append, errors.append)
    raw = pub_session.declare_publisher("rt/head/height")
    probe = encode_json(reading(0))
    assert wait_until(lambda: got, lambda: raw.put(probe))
    bad = [b"{not json", b"\xff\xfe", b"[1, 2]",
           b'{"v": 1, "seq": 1, "t": 1.0, "height_mm": null, "status": "ok", "z_mm": null}',
           b'{"v": 1, "seq": 1, "t": 1.0, "height_mm": NaN, "status": "ok", "z_mm": null}',
           b'{"v": 9, "seq": 1, "t": 1.0, "height_mm": 2.0, "status": "ok", "z_mm": null}']
    n_before = len(got)
    for payload in bad:
        raw.put(payload)
    raw.put(encode_json(reading(99)))
    assert wait_until(lambda: len(got) > n_before)
    assert got[-1].seq == 99  # still alive after the bad ones
    assert sub.counts["json"] == 3 and sub.counts["field"] == 3
    assert [e.kind for e in errors] == ["json"] * 3 + ["field"] * 3
    sub.close()


def test_a_failing_handler_is_counted_and_reception_goes_on(pair, caplog):
    pub_session, sub_session = pair
    seen = []

    def handler(r):
        seen.append(r.seq)
        if r.seq % 2:
            raise RuntimeError("consumer bug")

    sub = ZenohSubscriber(sub_session, "rt/head/height", handler)
    pub = ZenohPublisher(pub_session, "rt/head/height")
    assert wait_until(lambda: seen, lambda: pub.publish(reading(0)))
    with caplog.at_level(logging.ERROR, logger="tracker.transport"):
        for seq in range(1, 7):
            pub.publish(reading(seq))
        assert wait_until(lambda: 6 in seen)
    assert sub.counts["handler"] == 3
    assert sum("handler failed" in rec.getMessage() for rec in caplog.records) == 1  # logged once
    sub.close()


def test_json_helpers_on_other_keys(pair):
    pub_session, sub_session = pair
    got, errors = [], []
    sub = JsonSubscriber(sub_session, "rt/control/setpoint", got.append, errors.append)
    pub = JsonPublisher(pub_session, "rt/control/setpoint")
    obj = {"setpoint_mm": 253.2, "source": "cli", "t": 12.5}
    assert wait_until(lambda: got, lambda: pub.put(obj))
    assert got[0] == obj
    pub.put_bytes(b"{oops")
    pub.put(None)
    assert wait_until(lambda: None in got)
    assert errors and errors[0].kind == "json" and sub.counts["json"] == 1
    with pytest.raises(ValueError):
        pub.put({"height_mm": float("nan")})  # NaN is not JSON: send None
    sub.close()
    pub.close()


def test_subscriber_started_first_and_publisher_restarted(endpoint):
    # the subscriber side comes up before anybody listens, as the controller may
    sub_session = open_session(make_config(connect=endpoint))
    got = []
    sub = ZenohSubscriber(sub_session, zenoh_io.DEFAULT_KEY, got.append)
    try:
        for run in range(2):  # the tracker starts, is killed, starts again on the same endpoint
            pub_session = open_session(make_config(listen=endpoint))
            pub = ZenohPublisher(pub_session)
            marker = reading(1000 * run)
            assert wait_until(lambda: marker in got, lambda: pub.publish(marker)), f"run {run}"
            pub_session.close()
    finally:
        sub.close()
        sub_session.close()


def test_two_connecting_sides_reach_each_other_through_the_rendezvous(endpoint):
    # tracker listens; controller and twin connect: the controller's valve commands must reach
    # the twin although neither listens on a known endpoint
    tracker = open_session(make_config(listen=endpoint))
    controller = open_session(make_config(connect=endpoint))
    twin = open_session(make_config(connect=endpoint))
    got = []
    sub = JsonSubscriber(twin, "rt/valve/command", got.append)
    pub = JsonPublisher(controller, "rt/valve/command")
    try:
        assert wait_until(lambda: got, lambda: pub.put({"u": 0.5}))
        assert got[0] == {"u": 0.5}
        tracker.close()  # and they stay linked when the tracker goes away
        n = len(got)
        assert wait_until(lambda: len(got) > n, lambda: pub.put({"u": 0.25}))
    finally:
        sub.close()
        pub.close()
        for s in (twin, controller, tracker):
            s.close()


def test_publish_never_raises_when_nobody_listens(endpoint):
    session = open_session(make_config(listen=endpoint))
    pub = ZenohPublisher(session)
    for seq in range(200):
        pub.publish(reading(seq))
    assert pub.matching is False
    pub.close()
    session.close()
    # after the session is gone, publish raises a TrackerError, which FanOut contains
    with pytest.raises(TrackerError):
        ZenohPublisher.publish(pub, reading(0))


def test_one_process_session_talks_to_itself():
    session = open_session(make_config())  # no endpoints: the in-process loop's session
    got = []
    sub = ZenohSubscriber(session, "rt/head/height", got.append)
    pub = ZenohPublisher(session)
    pub.publish(reading(5))
    assert wait_until(lambda: got) and got[0] == reading(5)
    sub.close()
    session.close()


# --- UDP ---------------------------------------------------------------------------------------

def test_parse_hostport():
    assert parse_hostport("127.0.0.1:9870") == ("127.0.0.1", 9870)
    assert parse_hostport(" localhost:1 ") == ("localhost", 1)
    assert parse_hostport("[::1]:9870") == ("::1", 9870)
    assert parse_hostport("127.0.0.1:0", allow_port_zero=True) == ("127.0.0.1", 0)
    for bad in ["", "127.0.0.1", ":9870", "127.0.0.1:", "127.0.0.1:x", "127.0.0.1:0",
                "127.0.0.1:65536", "::1:9870", "[]:5"]:
        with pytest.raises(InputError) as info:
            parse_hostport(bad)
        assert "HOST:PORT" in str(info.value) or "port" in str(info.value)


def test_seq_order_wraps_at_2_to_32():
    assert seq_newer(1, 0) and not seq_newer(0, 1) and not seq_newer(5, 5)
    assert seq_newer(0, 2**32 - 1) and seq_newer(3, 2**32 - 2)
    assert not seq_newer(2**32 - 1, 0)


def test_seq_filter_accepts_across_the_wrap_and_drops_stale():
    f = SeqFilter()
    seqs = [2**32 - 3, 2**32 - 2, 2**32 - 1, 0, 1, 2]
    t = {s: 1000.0 + i / 30 for i, s in enumerate(seqs + [3, 4])}
    assert [f.accept(encode_udp(reading(s, t=t[s]))).seq for s in seqs] == seqs
    # late, from before the wrap, sent again now (a newer capture time): seq order drops it
    assert f.accept(encode_udp(reading(2**32 - 1, t=t[4] + 1))) is None
    assert f.last_error.kind == "stale" and "late" in str(f.last_error)
    assert f.accept(encode_udp(reading(2, t=t[2]))) is None  # duplicated
    assert "duplicated" in str(f.last_error)
    assert f.accept(encode_udp(reading(4, t=t[4] + 1))).seq == 4  # a gap is fine: 3 was lost
    assert f.counts["accepted"] == 7 and f.counts["stale"] == 2


def test_seq_filter_drop_kinds():
    f = SeqFilter()
    good = encode_udp(reading(10))
    cases = [(b"", "length"), (good[:20], "length"), (good + b"\0", "length"),
             (b"JUNK" + good[4:], "magic"), (good[:-1] + bytes([good[-1] ^ 1]), "crc"),
             (good[:20] + b"\x07" + good[21:24] + struct.pack("!I", zlib.crc32(good[:20] + b"\x07" + good[21:24])),
              "field")]
    assert f.accept(good) is not None
    for data, kind in cases:
        assert f.accept(data) is None
        assert f.last_error.kind == kind
    assert f.counts == {"accepted": 1, "length": 3, "magic": 1, "crc": 1, "field": 1, "stale": 0,
                        "resync": 0}


def test_seq_filter_follows_a_restarted_sender_but_not_replays():
    f = SeqFilter(resync_after=5)
    for s in range(100, 200):
        f.accept(encode_udp(reading(s)))
    # replays of old datagrams interleaved with the live stream never get through
    live = 200
    for old in [150, 151, 152, 153, 154, 155, 156]:
        assert f.accept(encode_udp(reading(old))) is None
        assert f.accept(encode_udp(reading(live))).seq == live
        live += 1
    # the same datagram replayed many times in a row is not a new stream either
    for _ in range(10):
        assert f.accept(encode_udp(reading(50))) is None
    assert f.counts["resync"] == 0
    # a restarted sender counts from 0 again: dropped at first, followed after 5 in order
    out = [f.accept(encode_udp(reading(s, t=2000.0 + s / 30))) for s in range(8)]
    assert [r is None for r in out] == [True] * 4 + [False] * 4
    assert [r.seq for r in out[4:]] == [4, 5, 6, 7]
    assert f.counts["resync"] == 1 and f.last_seq == 7


def test_seq_filter_follows_a_restarted_sender_that_sends_the_same_times_again():
    """Only seq decides (spec/messages.md): a tracker restarted on the same recording sends
    its capture times `t` again, and a sender may send no clock at all (t constant)."""
    f = SeqFilter()
    for s in range(30):
        assert f.accept(encode_udp(reading(s))) is not None
    again = [f.accept(encode_udp(reading(s))) for s in range(30)]   # the same datagrams
    assert [r is None for r in again] == [True] * 14 + [False] * 16
    assert f.counts["resync"] == 1 and f.counts["stale"] == 14 and f.last_seq == 29
    g = SeqFilter()
    assert all(g.accept(encode_udp(reading(s, t=0.0))) is not None for s in range(20))


def test_udp_publisher_to_receiver_with_every_bad_kind():
    got, drops = [], []
    rx = UdpReceiver("127.0.0.1", 0, got.append, drops.append)
    try:
        assert rx.port > 0
        pub = UdpPublisher([("127.0.0.1", rx.port)])
        sent = [reading(i, h=245.0 + i) for i in range(5)] + [reading(5, None, "lost")]
        for r in sent:
            pub.publish(r)
        assert pub.counts == {"sent": 6, "dropped": 0, "error": 0}
        assert wait_until(lambda: len(got) == 6)
        assert got == [Reading(r.seq, r.t_s, r.height_mm, r.status, None) for r in sent]
        good = encode_udp(reading(6))
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
            for data in [b"garbage", good[:27], good + b"x", b"XXXX" + good[4:],
                         good[:8] + b"\0" * 8 + good[16:],  # t zeroed, CRC now wrong
                         encode_udp(sent[2]),   # replayed
                         encode_udp(reading(3)),  # late
                         good, good]:            # the last one duplicated
                raw.sendto(data, ("127.0.0.1", rx.port))
        assert wait_until(lambda: sum(rx.counts.values()) - rx.counts["handler"] == 15)
        c = rx.counts
        assert (c["accepted"], c["length"], c["magic"], c["crc"], c["stale"]) == (7, 3, 1, 1, 3)
        assert got[-1].seq == 6
        assert [e.kind for e in drops] == ["length"] * 3 + ["magic", "crc"] + ["stale"] * 3
        pub.close()
    finally:
        rx.close()


def test_udp_seq_wraparound_end_to_end():
    got = []
    with UdpReceiver("127.0.0.1", 0, got.append) as rx, \
            UdpPublisher([("127.0.0.1", rx.port)]) as pub:
        seqs = [2**32 - 2, 2**32 - 1, 2**32, 2**32 + 1]  # the tracker's counter goes on; the wire wraps
        for s in seqs:
            pub.publish(reading(s))
        assert wait_until(lambda: len(got) == 4)
        assert [r.seq for r in got] == [2**32 - 2, 2**32 - 1, 0, 1]
        assert rx.counts["stale"] == 0


def test_udp_publish_never_raises_when_nobody_listens_and_the_live_target_gets_everything():
    dead = free_port(socket.SOCK_DGRAM)
    got = []
    with UdpReceiver("127.0.0.1", 0, got.append) as rx:
        pub = UdpPublisher([("127.0.0.1", dead), ("127.0.0.1", rx.port)])
        for seq in range(300):
            pub.publish(reading(seq))
            if seq % 50 == 49:
                assert wait_until(lambda: len(got) == seq + 1)  # pace: never overrun rx's buffer
        assert [r.seq for r in got] == list(range(300))
        assert pub.target_counts[("127.0.0.1", rx.port)] == {"sent": 300, "dropped": 0, "error": 0}
        pub.close()


class _FullSocket(socket.socket):
    """A real UDP socket whose send buffer is always full (loopback never fills one)."""

    def sendto(self, *_args):
        raise BlockingIOError(11, "Resource temporarily unavailable")


def test_udp_sender_counts_a_full_buffer_as_dropped():
    from tracker.transport.udp_io import UdpSender
    sender = UdpSender([("127.0.0.1", free_port(socket.SOCK_DGRAM))])
    target, sock, addr = sender._dest[0]
    full = _FullSocket(socket.AF_INET, socket.SOCK_DGRAM)
    sender._dest[0] = (target, full, addr)
    try:
        for _ in range(3):
            sender.send(b"x" * 28)
        assert sender.counts == {"sent": 0, "dropped": 3, "error": 0}
        assert sender.target_counts[target]["dropped"] == 3
    finally:
        full.close()
        sender.close()


def test_udp_bad_host_and_busy_port_are_input_errors():
    with pytest.raises(InputError):
        UdpPublisher([("no-such-host.invalid", 9870)])
    with UdpReceiver("127.0.0.1", 0, lambda r: None) as rx:
        with pytest.raises(InputError) as info:
            UdpReceiver("127.0.0.1", rx.port, lambda r: None)
        assert str(rx.port) in str(info.value)


def test_udp_receiver_survives_a_failing_handler():
    got = []

    def handler(r):
        got.append(r.seq)
        raise ValueError("consumer bug")

    with UdpReceiver("127.0.0.1", 0, handler) as rx, UdpPublisher([("127.0.0.1", rx.port)]) as pub:
        for s in range(3):
            pub.publish(reading(s))
        assert wait_until(lambda: len(got) == 3)
        assert rx.counts["handler"] == 3 and rx.counts["accepted"] == 3


# --- FanOut ------------------------------------------------------------------------------------

class _Recorder:
    def __init__(self):
        self.got, self.closed = [], False

    def publish(self, r):
        self.got.append(r)

    def close(self):
        self.closed = True


class _Failing(_Recorder):
    def publish(self, r):
        raise OSError("network is down")


class _Stuck(_Recorder):
    def __init__(self):
        super().__init__()
        self.release, self.entered = threading.Event(), threading.Event()

    def publish(self, r):
        self.entered.set()
        self.release.wait()
        self.got.append(r)


def test_fanout_isolates_a_failing_and_a_stuck_transport(caplog):
    good, failing, stuck = _Recorder(), _Failing(), _Stuck()
    assert isinstance(good, Publisher)
    fan = FanOut({"good": good, "failing": failing, "stuck": stuck})
    done = threading.Event()

    def frame_loop():
        for seq in range(50):
            fan.publish(reading(seq))
            time.sleep(0.002)  # a frame loop, not a tight one
        done.set()

    with caplog.at_level(logging.WARNING, logger="tracker.transport"):
        threading.Thread(target=frame_loop, daemon=True).start()
        assert done.wait(WAIT_S), "the caller was stalled by a stuck transport"
        c = fan.counts
        assert wait_until(lambda: c["good"]["published"] + c["good"]["overrun"] == 50
                          and c["failing"]["error"] + c["failing"]["overrun"] == 50)
    seqs = [r.seq for r in good.got]
    assert seqs[-1] == 49 and seqs == sorted(set(seqs))  # newest delivered, in order, no repeats
    assert stuck.entered.is_set() and stuck.got == []
    assert c["stuck"]["overrun"] == 48  # one blocked in flight, 48 replaced, #49 pending
    assert c["failing"]["published"] == 0 and c["failing"]["error"] >= 1
    assert sum("failing: publish failed" in r.getMessage() for r in caplog.records) == 1
    stuck.release.set()
    fan.close()
    assert len(stuck.got) == 2 and stuck.got[-1].seq == 49  # the freshest, not a backlog
    assert good.closed and failing.closed and stuck.closed


def test_fanout_deeper_mailbox_keeps_a_bounded_backlog():
    stuck = _Stuck()
    fan = FanOut([stuck], depth=10)
    for seq in range(30):
        fan.publish(reading(seq))
    assert stuck.entered.wait(WAIT_S)
    stuck.release.set()
    fan.close()
    seqs = [r.seq for r in stuck.got]
    assert seqs[-10:] == list(range(20, 30)) and len(seqs) <= 11
    assert fan.counts["_Stuck#0"]["overrun"] == 30 - len(seqs)


def test_fanout_close_abandons_a_transport_stuck_for_good():
    stuck = _Stuck()
    fan = FanOut({"stuck": stuck})
    fan.publish(reading(0))
    assert stuck.entered.wait(WAIT_S)
    fan.close(timeout_s=0.2)  # returns although the transport never comes back
    assert not stuck.closed
    stuck.release.set()


def test_fanout_inline_contains_errors_and_real_transports_work_together(endpoint):
    session = open_session(make_config())
    zgot, ugot = [], []
    sub = ZenohSubscriber(session, "rt/head/height", zgot.append)
    with UdpReceiver("127.0.0.1", 0, ugot.append) as rx:
        fan = FanOut([ZenohPublisher(session), UdpPublisher([("127.0.0.1", rx.port)]), _Failing()],
                     threaded=False)
        for seq in range(10):
            fan.publish(reading(seq))
        assert wait_until(lambda: len(zgot) == 10 and len(ugot) == 10)
        assert [c["error"] for c in fan.counts.values()] == [0, 0, 10]
        fan.close()
    sub.close()
    session.close()


def test_put_on_a_closed_session_is_a_tracker_error_with_one_line():
    from tracker.errors import TrackerError
    session = open_session(make_config(None))
    pub = ZenohPublisher(session)
    json_pub = zenoh_io.JsonPublisher(session, "rt/test/closed")
    session.close()
    for call in (lambda: pub.publish(reading(1)), lambda: json_pub.put({"a": 1})):
        with pytest.raises(TrackerError) as info:
            call()
        assert "\n" not in str(info.value) and "rt/" in str(info.value)
