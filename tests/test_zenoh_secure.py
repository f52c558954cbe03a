"""The locked-down network: mutual TLS with certificates made here (openssl), access control by certificate name."""

from __future__ import annotations

import json
import os
import shutil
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
from .util import REPO, run_cli, stop_processes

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


def _operator_and_intruder(cfg, sessions: list):
    """An operator's and an intruder's sessions (appended to `sessions`), and the controller's
    and the twin's states as the operator hears them: (operator, intruder, lock, ctl, twin)."""
    lock = threading.Lock()
    ctl_state: list[dict] = []
    twin_state: list[dict] = []
    operator = zenoh.open(zenoh.Config.from_file(str(cfg["operator"])))
    sessions.append(operator)
    intruder = zenoh.open(zenoh.Config.from_file(str(cfg["intruder"])))
    sessions.append(intruder)

    def keep(store):
        def on(sample):
            with lock:
                store.append(json.loads(sample.payload.to_bytes()))
        return on
    operator.declare_subscriber("rt/controller/state", keep(ctl_state))
    operator.declare_subscriber("rt/twin/state", keep(twin_state))
    return operator, intruder, lock, ctl_state, twin_state


def _stop_all(procs, sessions=()):
    for s in sessions:
        s.close()
    stop_processes(procs)


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_only_authorised_identities_move_the_setpoint_and_the_valves(secure, tmp_path):
    folder, cfg = secure
    log = open(tmp_path / "procs.log", "w")
    procs, sessions = [], []
    try:
        procs.append(start("--source", str(REPO / "recordings" / "step-320x240.npz"), "--quiet",
                           "--zenoh-config", str(cfg["tracker"]), log=log))
        procs.append(start("twin", "--zenoh-config", str(cfg["twin"]), log=log))
        procs.append(start("controller", "--setpoint-mm", "250", "--valve", "sim:zenoh",
                           "--zenoh-config", str(cfg["controller"]), log=log))
        operator, intruder, lock, ctl_state, twin_state = _operator_and_intruder(cfg, sessions)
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
        _stop_all(procs, sessions)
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
    # --source sim with a configuration that names no twin to connect to
    lonely = json.loads("".join(Path(cfg["tracker"]).read_text().splitlines()[1:]))
    lonely["connect"]["endpoints"] = []
    (tmp_path / "lonely.json5").write_text(json.dumps(lonely))
    r = run_cli("--source", "sim", "--zenoh-config", str(tmp_path / "lonely.json5"), "--max-frames", "2",
                cwd=tmp_path, timeout=60)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "connects to no endpoint" in r.stderr, r.stderr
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


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_tracker_source_sim_closes_the_loop_with_the_twin_on_the_locked_down_network(secure, tmp_path):
    """The documented deployment, all on TLS with the ACL: twin, `tracker --source sim
    --zenoh-config tracker.json5`, controller. The twin's head rises toward the set-point, and
    the tracker's heights follow it (its sim source reached the twin through TLS)."""
    folder, cfg = secure
    log = open(tmp_path / "procs.log", "w")
    procs, sessions = [], []
    try:
        procs.append(start("twin", "--zenoh-config", str(cfg["twin"]), log=log))
        procs.append(start("--source", "sim", "--zenoh-config", str(cfg["tracker"]), "--quiet",
                           "--csv", str(tmp_path / "heights.csv"), log=log))
        procs.append(start("controller", "--setpoint-mm", "250", "--valve", "sim:zenoh",
                           "--zenoh-config", str(cfg["controller"]), log=log))
        operator, intruder, lock, ctl_state, twin_state = _operator_and_intruder(cfg, sessions)

        def procs_log() -> str:
            return (tmp_path / "procs.log").read_text()
        wait_for(lambda: ctl_state and ctl_state[-1]["fault"] is None, 120,
                 f"the controller never in control: {ctl_state[-1:]} {procs_log()}")
        # an unauthorised peer pushes the set-point up meanwhile: it must have no effect
        for _ in range(20):
            intruder.put("rt/head/setpoint", json.dumps({"setpoint_mm": 260.0}))
            intruder.put("rt/twin/state", json.dumps({"v": 1, "lift_mm": 15.0, "height_mm": 260.1}))
        wait_for(lambda: twin_state and twin_state[-1]["height_mm"] > 248.0, 90,
                 f"the twin's head never rose toward 250 mm: {twin_state[-1:]} {procs_log()}")
        # the tracker saw it rise: its heights (through the controller) left the rest height
        wait_for(lambda: ctl_state[-1]["height_mm"] is not None and ctl_state[-1]["height_mm"] > 247.0,
                 30, f"the tracker's heights did not follow the twin: {ctl_state[-1:]}")
        with lock:
            true_mm = twin_state[-1]["height_mm"]
            seen = ctl_state[-1]["height_mm"]
            setpoints = {s["setpoint_mm"] for s in ctl_state}
            peak_mm = max(s["height_mm"] for s in twin_state)
        assert abs(seen - true_mm) < 1.5, (seen, true_mm)   # follows the twin, not a fake state
        assert setpoints == {250.0} and peak_mm < 251.5, (setpoints, peak_mm)
        assert all(p.poll() is None for p in procs), procs_log()
    finally:
        _stop_all(procs, sessions)
        log.close()
    assert "no twin state" not in (tmp_path / "procs.log").read_text()


def _config_for(folder: Path, role: str, identity: str, tracker_port: int, twin_port: int,
                listen: list[str] | None = None) -> Path:
    """`role`'s configuration on these ports, with `identity`'s certificate (tests only)."""
    from tracker.transport.zenoh_secure import role_config
    cfg = role_config(role, folder, tracker_port=tracker_port, twin_port=twin_port)
    tls = cfg["transport"]["link"]["tls"]
    for side in ("listen", "connect"):
        tls[f"{side}_private_key"] = str((folder / f"{identity}.key").resolve())
        tls[f"{side}_certificate"] = str((folder / f"{identity}.pem").resolve())
    if listen is not None:
        cfg["listen"]["endpoints"] = listen
    path = folder.parent / f"{folder.name}-{role}-as-{identity}-{twin_port}.json5"
    path.write_text(json.dumps(cfg))
    return path


@pytest.mark.slow
@pytest.mark.timeout(180)
@pytest.mark.parametrize("identity", ["twin", "intruder"])
def test_source_sim_renders_only_the_authorised_twins_state(secure, tmp_path, identity):
    """A peer at the twin's endpoint publishes a lifted head (15 mm). With the twin's certificate
    the tracker renders it (~260 mm); with another name from the same CA (an intruder) the
    access control drops every state and the head stays at rest (~245 mm)."""
    folder, _ = secure
    tracker_port, twin_port = free_port(), free_port()
    twin_ep = f"tls/127.0.0.1:{twin_port}"
    tracker_cfg = _config_for(folder, "tracker", "tracker", tracker_port, twin_port)
    peer_cfg = _config_for(folder, "operator", identity, tracker_port, twin_port, listen=[twin_ep])
    peer = zenoh.open(zenoh.Config.from_file(str(peer_cfg)))
    log = open(tmp_path / "tracker.log", "w")
    proc = None
    try:
        pub = peer.declare_publisher("rt/twin/state")
        proc = start("--source", "sim", "--zenoh-config", str(tracker_cfg), "--quiet", "--csv",
                     str(tmp_path / "h.csv"), log=log)
        # both tracker sessions (publishing, and its sim source's) connected over mutual TLS: the
        # links are up (the tracker's access control then hides its subscription from an intruder)
        wait_for(lambda: len(list(peer.info.peers_zid())) >= 2 or proc.poll() is not None, 90,
                 f"the tracker never connected: {(tmp_path / 'tracker.log').read_text()}")
        state = json.dumps({"v": 1, "lift_mm": 15.0, "flexion_deg": 0.0, "slide_mm": 0.0})

        def rows() -> list[float]:
            p = tmp_path / "h.csv"
            lines = p.read_text().splitlines()[1:] if p.exists() else []
            return [float(r.split(",")[2]) for r in lines if r.count(",") >= 5 and r.split(",")[2]]
        deadline = time.monotonic() + 60
        while len(rows()) < 90 and time.monotonic() < deadline and proc.poll() is None:
            pub.put(state)
            time.sleep(1 / 30)
        heights = rows()
        matching = pub.matching_status.matching
        assert len(heights) >= 90, (tmp_path / "tracker.log").read_text()
        tail = heights[-30:]
    finally:
        if proc is not None:
            _stop_all([proc])
        peer.close()
        log.close()
    if identity == "twin":
        assert min(tail) > 255.0, tail                  # followed: the head lifted 15 mm
    else:
        assert max(heights) < 247.0, max(heights)       # refused: the head stayed at rest
        assert not matching, "the tracker declared its subscription to an unknown identity"
        assert "no twin state" in (tmp_path / "tracker.log").read_text()
