"""Faults on the deployed loop, real processes on loopback: one commander, the valve board's UDP port under garbage and replays, kills and restarts."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time

import pytest

from tracker.control.command import ValveCommand
from tracker.control.valves import SentCommand, encode_valve

from .test_control_service import ENV, HeightSender, Inbox, free_port, hub, start, stop  # noqa: F401
from .util import REPO
from tracker.transport.messages import encode_json
from tracker.transport.zenoh_io import JsonPublisher


@pytest.mark.timeout(120)
def test_a_second_controller_is_refused_and_the_valves_keep_their_commander(hub):
    session, endpoint = hub
    twin_ep = f"tcp/127.0.0.1:{free_port()}"
    twin_state = Inbox(session, "rt/twin/state")
    height_pub = JsonPublisher(session, "rt/head/height")
    sender = HeightSender(lambda r: height_pub.put_bytes(encode_json(r)))
    sender.height_mm = 250.0
    sender.start()
    twin = start(["twin", "--zenoh-listen", twin_ep], endpoint)
    first = start(["controller", "--setpoint-mm", "250", "--valve", "sim:zenoh", "--zenoh-connect", twin_ep],
                  endpoint)
    second = None
    try:
        m = twin_state.wait(lambda m: m.get("commander") is not None, "the twin following a commander")
        commander = m["commander"]
        second = start(["controller", "--setpoint-mm", "251", "--valve", "sim:zenoh", "--zenoh-connect", twin_ep],
                       endpoint)
        out, err = second.communicate(timeout=60)
        assert second.returncode == 2, err
        assert "refusing to start a second" in err and commander in err and err.count("\n") <= 3
        twin_state.clear()
        later = twin_state.wait(lambda m: m["counts"]["commands"] > 0, "twin state after")
        assert later["commander"] == commander and first.poll() is None
    finally:
        sender.stop.set()
        code, err1 = stop(first)
        tcode, terr = stop(twin)
    assert code == 0 and tcode == 0, (err1, terr)


@pytest.mark.timeout(120)
def test_valve_port_under_garbage_and_replays_follows_only_its_commander(hub):
    session, endpoint = hub
    twin_state = Inbox(session, "rt/twin/state")
    port = free_port()
    twin = start(["twin", "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}", "--valve-udp", f"127.0.0.1:{port}",
                  "--command-timeout-s", "2"], endpoint)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        twin_state.wait(lambda m: True, "twin up")
        up = ValveCommand.from_u(200.0, -250.0, 250.0)
        sent = [encode_valve(SentCommand(0xA, i, time.time(), up)) for i in range(20)]
        for d in sent:
            tx.sendto(d, ("127.0.0.1", port))
            time.sleep(0.02)
        m = twin_state.wait(lambda m: m["counts"]["commands"] == 20, "the board following commander a")
        assert m["commander"] == f"{0xA:016x}"
        hold = encode_valve(SentCommand(0xA, 20, time.time(), ValveCommand.hold_command()))
        tx.sendto(hold, ("127.0.0.1", port))
        twin_state.wait(lambda m: m["hold"] and m["counts"]["commands"] == 21, "hold")
        # 10,000 datagrams: garbage, bit flips, replays of the old commands, another commander
        other = encode_valve(SentCommand(0xB, 1000, time.time(), up))
        for i in range(10_000):
            k = i % 4
            d = (os.urandom(i % 60) if k == 0 else sent[i % 20][:30] + b"\xff" + sent[i % 20][31:]
                 if k == 1 else sent[i % 20] if k == 2 else other)
            tx.sendto(d, ("127.0.0.1", port))
            if i % 50 == 49:
                time.sleep(0.002)    # bounded in time (~0.5 s) as well as in count
        twin_state.clear()
        # (a loaded kernel may drop some of the burst itself: most must arrive and be counted)
        m = twin_state.wait(lambda m: m["counts"]["bad"] + m["counts"]["replayed"] + m["counts"]["refused"]
                            >= 5000, "the burst counted")
        assert m["hold"] is True and m["counts"]["commands"] == 21     # nothing moved the valves
        assert m["commander"] == f"{0xA:016x}"
    finally:
        tx.close()
        code, err = stop(twin)
    assert code == 0, err
    # each kind logged once, then only counted
    assert err.count("dropped a replayed valve command") == 1
    assert err.count("refused valve commands from commander 000000000000000b") == 1
    assert err.count("dropped a valve command (length") == 1 and err.count("dropped a valve command (crc") == 1


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_fault_run_kills_stops_garbage_second_controller_and_storm(tmp_path):
    """benchmarks/soak.py --faults, short: every fault recovered, counted once, nothing lost from a CSV."""
    out = tmp_path / "faults.json"
    r = subprocess.run([sys.executable, str(REPO / "benchmarks" / "soak.py"), "--faults", "--kills", "4",
                        "--out", str(tmp_path / "run"), "--json", str(out)],
                       env=dict(os.environ, PYTHONPATH=str(REPO)), capture_output=True, text=True, timeout=560)
    assert r.returncode == 0, r.stdout + r.stderr
    s = json.loads(out.read_text())
    assert all(x.get("recovered", x.get("in_control_after")) for x in s["results"]), r.stdout
    assert s["missing_from_csv"] == 0 and all(broken == 0 for _, _, broken in s["csvs"])
    assert s["stale_log_lines"] == s["outages"], r.stdout
    assert not s["tracebacks"], r.stdout
    second = next(x for x in s["results"] if x["fault"].startswith("a second controller"))
    assert second["exit_status"] == 2
    storm = next(x for x in s["results"] if x["fault"].startswith("storm"))
    assert storm["setpoint_after"] == pytest.approx(253.2)
    kills = [x for x in s["results"] if x["fault"] == "SIGKILL controller"]
    assert all(x["twin_watchdog_hold"] for x in kills)
