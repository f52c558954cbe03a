"""The locked-down network: mutual TLS with certificates made here (openssl), access control by certificate name."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from tracker.control.command import ValveCommand
from tracker.control.valves import SentCommand, command_to_dict
from tracker.transport.zenoh_secure import make_certificates, write_configs

from .test_publish import free_port
from .util import REPO, run_cli

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl")


@pytest.fixture(scope="module")
def secure(tmp_path_factory):
    """CA, the four roles and an intruder (a certificate from the same CA, another name)."""
    folder = tmp_path_factory.mktemp("zenoh")
    ports = (free_port(), free_port())
    make_certificates(folder)
    make_certificates(folder, roles=("intruder",), ca=False)
    paths = write_configs(folder, tracker_port=ports[0], twin_port=ports[1])
    paths.update(write_configs(folder, tracker_port=ports[0], twin_port=ports[1], roles=("intruder",)))
    return folder, paths


def start(*args: str, log) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "tracker", *args],
                            env=dict(os.environ, PYTHONPATH=str(REPO)), stdout=subprocess.DEVNULL,
                            stderr=log)


def wait_for(pred, timeout_s: float, what: str):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return
        time.sleep(0.05)
    assert pred(), what


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_only_authorised_identities_move_the_setpoint_and_the_valves(secure, tmp_path):
    folder, cfg = secure
    log = open(tmp_path / "procs.log", "w")
    procs = []
    sessions = []
    lock = threading.Lock()
    ctl_state: list[dict] = []
    twin_state: list[dict] = []
    try:
        procs.append(start("--source", str(REPO / "recordings" / "step-320x240.npz"), "--quiet",
                           "--zenoh-config", str(cfg["tracker"]), log=log))
        procs.append(start("twin", "--zenoh-config", str(cfg["twin"]), log=log))
        procs.append(start("controller", "--setpoint-mm", "250", "--valve", "sim:zenoh",
                           "--zenoh-config", str(cfg["controller"]), log=log))
        operator = zenoh.open(zenoh.Config.from_file(str(cfg["operator"])))
        intruder = zenoh.open(zenoh.Config.from_file(str(cfg["intruder"])))
        sessions += [operator, intruder]

        def keep(store):
            def on(sample):
                with lock:
                    store.append(json.loads(sample.payload.to_bytes()))
            return on
        operator.declare_subscriber("rt/controller/state", keep(ctl_state))
        operator.declare_subscriber("rt/twin/state", keep(twin_state))
        # the tracker's heights reach the controller through the access control
        wait_for(lambda: ctl_state and ctl_state[-1]["counts"]["readings"] > 30, 90,
                 f"no heights at the controller: {(tmp_path / 'procs.log').read_text()}")
        wait_for(lambda: twin_state and twin_state[-1]["commander"] is not None, 30, "twin never commanded")
        commander = twin_state[-1]["commander"]

        # The intruder: set-points, valve commands (as a commander of its own, and under the
        # controller's id), fake heights and a fake twin state, many of each.
        fake = SentCommand(0x1234, 0, time.time(), ValveCommand(250.0, 1.0, 0.0, False))
        for i in range(50):
            intruder.put("rt/head/setpoint", json.dumps({"setpoint_mm": 260.0}))
            intruder.put("rt/valve/command", json.dumps(command_to_dict(
                SentCommand(0x1234, i, time.time(), fake.command))))
            intruder.put("rt/valve/command", json.dumps(command_to_dict(
                SentCommand(int(commander, 16), 2**31 + i, time.time(), fake.command))))
            intruder.put("rt/head/height", json.dumps({"v": 1, "seq": 10**6 + i, "t": time.time(),
                                                        "height_mm": 240.0, "status": "ok", "z_mm": 470.0}))
            time.sleep(0.02)
        time.sleep(1.0)
        # The operator may move the set-point.
        operator.put("rt/head/setpoint", json.dumps({"setpoint_mm": 251.0}))
        wait_for(lambda: ctl_state[-1]["setpoint_mm"] == 251.0, 10, "the operator's set-point not taken")
        with lock:
            seen_sp = {s["setpoint_mm"] for s in ctl_state}
            last_twin = twin_state[-1]
            heights = [s["height_mm"] for s in ctl_state if s["height_mm"] is not None]
        assert 260.0 not in seen_sp                     # never took the intruder's
        assert last_twin["commander"] == commander      # the valves still follow the controller
        assert last_twin["counts"]["refused"] == 0 and last_twin["counts"]["replayed"] == 0 \
            and last_twin["counts"]["bad"] == 0          # the intruder's commands never arrived
        assert min(heights) > 244.0                     # no fake 240 mm height was ever used
        assert all(p.poll() is None for p in procs[1:])
    finally:
        for s in sessions:
            s.close()
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
        log.close()


@pytest.mark.timeout(120)
def test_bad_configurations_exit_2_with_one_line_before_any_valve_moves(secure, tmp_path):
    folder, cfg = secure
    no_cert = tmp_path / "nocert.json5"
    no_cert.write_text(Path(cfg["controller"]).read_text().replace(
        str((folder / "controller.pem").resolve()), str(tmp_path / "missing.pem")))
    broken = tmp_path / "broken.json5"
    broken.write_text("{ mode: 'peer', listen: ")
    for config in (no_cert, broken, tmp_path / "absent.json5"):
        for cmd in (("controller", "--setpoint-mm", "250", "--valve", "sim:zenoh"), ("twin",)):
            r = run_cli(*cmd, "--zenoh-config", str(config), "--seconds", "2", cwd=tmp_path, timeout=60)
            assert r.returncode == 2, (cmd, config, r.stderr)
            assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr, r.stderr
    r = run_cli("--source", str(REPO / "recordings" / "step-320x240.npz"), "--zenoh-config",
                str(broken), "--max-frames", "2", cwd=tmp_path, timeout=60)
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    # an endpoint that cannot be bound: the twin's port already taken
    twin_port = json.loads("".join(Path(cfg["twin"]).read_text().splitlines()[1:]))["listen"]["endpoints"][0]
    host, port = twin_port.split("/")[1].rsplit(":", 1)
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # past an earlier test's TIME_WAIT
        s.bind((host, int(port)))
        s.listen()
        r = run_cli("twin", "--zenoh-config", str(cfg["twin"]), "--seconds", "2", cwd=tmp_path, timeout=60)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "in use" in r.stderr, r.stderr


@pytest.mark.timeout(60)
def test_the_generator_refuses_to_overwrite_a_ca(secure):
    folder, _ = secure
    r = subprocess.run([sys.executable, "-m", "tracker.transport.zenoh_secure", "--out", str(folder)],
                       env=dict(os.environ, PYTHONPATH=str(REPO)), capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "already holds a CA" in r.stderr
