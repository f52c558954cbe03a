"""The deployed loop (three real-time processes) settles where `tracker loop` does: one set-point, one height."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from tracker.transport import zenoh_io

from .test_publish import free_port
from .util import REPO, run_cli, stop_processes

SETPOINT_MM = 253.2
RUN_S = 60.0          # after the controller takes control
TAIL_S = 15.0         # judged over the last 15 s


def start(*args: str, log) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "tracker", *args],
                            env=dict(os.environ, PYTHONPATH=str(REPO)),
                            stdout=subprocess.DEVNULL, stderr=log)


@pytest.mark.slow
@pytest.mark.timeout(420)
def test_three_processes_settle_where_tracker_loop_does(tmp_path):
    # tracker loop: virtual clock, the same 320x240 synthetic Kinect as --source sim
    r = run_cli("loop", "--seconds", str(RUN_S + 5), "--setpoint-mm", str(SETPOINT_MM), "--size",
                "320x240", "--csv", "loop.csv", "--quiet", cwd=tmp_path, timeout=300)
    assert r.returncode == 0, r.stderr
    with open(tmp_path / "loop.csv") as f:
        rows = list(csv.DictReader(f))
    t = np.array([float(x["t"]) for x in rows])
    y = np.array([float(x["true_height_mm"]) for x in rows])
    loop_tail = y[t >= t[-1] - TAIL_S]

    # the same in real time: tracker --source sim, twin, controller on loopback
    heights, twin_ep = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    log = open(tmp_path / "procs.log", "w")
    procs = []
    lock = threading.Lock()
    twin: list[tuple[float, float]] = []
    state: list[dict] = []
    session = session2 = None
    try:
        procs.append(start("twin", "--zenoh-listen", twin_ep, "--zenoh-endpoint", heights, log=log))
        procs.append(start("--source", f"sim:{twin_ep}", "--zenoh-endpoint", heights, "--quiet", log=log))
        procs.append(start("controller", "--setpoint-mm", str(SETPOINT_MM), "--valve", "sim:zenoh",
                           "--zenoh-endpoint", heights, "--zenoh-connect", twin_ep, log=log))
        session = zenoh_io.open_session(zenoh_io.make_config(None, connect=twin_ep))
        session2 = zenoh_io.open_session(zenoh_io.make_config(None, connect=heights))

        def on_twin(v):
            with lock:
                twin.append((time.monotonic(), float(v["height_mm"])))

        def on_state(v):
            with lock:
                state.append(v)
        subs = [zenoh_io.JsonSubscriber(session, "rt/twin/state", on_twin),
                zenoh_io.JsonSubscriber(session2, "rt/controller/state", on_state)]
        deadline = time.monotonic() + 120
        while not any(s.get("fault") is None for s in state):
            assert time.monotonic() < deadline, f"never in control: {state[-1:]}"
            assert all(p.poll() is None for p in procs), (tmp_path / "procs.log").read_text()
            time.sleep(0.1)
        t_control = time.monotonic()
        while time.monotonic() < t_control + RUN_S:
            assert all(p.poll() is None for p in procs), (tmp_path / "procs.log").read_text()
            time.sleep(0.2)
        for s in subs:
            s.close()
    finally:
        stop_processes(procs)
        log.close()
        for s in (session, session2):
            if s is not None:
                s.close()
    tw = np.array(twin)
    tail = tw[tw[:, 0] >= t_control + RUN_S - TAIL_S, 1]
    faults = {s.get("fault") for s in state if s.get("t", 0) and s.get("fault")}
    report = {"loop_tail_mean": float(loop_tail.mean()), "procs_tail_mean": float(tail.mean()),
              "procs_tail_span": float(tail.max() - tail.min()), "faults": sorted(faults)}
    print(json.dumps(report))
    # One set-point means one height: the deployed loop settles where the virtual loop does ...
    assert abs(tail.mean() - loop_tail.mean()) <= 0.25, report
    assert np.all(np.abs(tail - loop_tail.mean()) <= 0.5), report
    # ... and both at the set-point, to within the tracker's tip bias (about 0.5 mm today:
    # the perception side's figure; the old region-mean height sat 10-14 mm low).
    assert abs(loop_tail.mean() - SETPOINT_MM) <= 1.0, report
    assert np.all(np.abs(tail - SETPOINT_MM) <= 1.0), report
