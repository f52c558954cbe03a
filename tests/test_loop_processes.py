"""The loop as separate processes over real Zenoh, in real time: tracker (sim), twin, controller.

Killing the tracker mid-run makes the controller hold the valves and publish a fault; a restarted
tracker brings control back.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time

import pytest

from tracker.transport import zenoh_io

from .test_publish import free_port
from .util import REPO

ENV = {"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin", "CI": "true"}


def start(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "tracker", *args], env=ENV,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def wait_for(predicate, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.05)
    return predicate()


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_killed_tracker_fails_safe_and_a_restarted_one_resumes_control():
    heights = f"tcp/127.0.0.1:{free_port()}"   # the tracker listens here
    twin_ep = f"tcp/127.0.0.1:{free_port()}"   # the twin listens here
    procs: list[subprocess.Popen] = []
    lock = threading.Lock()
    faults: list[dict] = []
    twin_states: list[dict] = []
    readings: list = []
    session = session2 = subs = None
    try:
        procs.append(start("twin", "--zenoh-listen", twin_ep, "--zenoh-endpoint", heights))
        tracker = start("--source", f"sim:{twin_ep}", "--zenoh-endpoint", heights, "--quiet")
        procs.append(tracker)
        procs.append(start("controller", "--setpoint-mm", "250", "--valve", "sim:zenoh",
                           "--zenoh-endpoint", heights, "--zenoh-connect", twin_ep))
        session = zenoh_io.open_session(zenoh_io.make_config(None, connect=twin_ep))

        def keep(store):
            def on(value):
                with lock:
                    store.append(value)
            return on
        subs = [zenoh_io.JsonSubscriber(session, "rt/head/fault", keep(faults)),
                zenoh_io.JsonSubscriber(session, "rt/twin/state", keep(twin_states))]
        session2 = zenoh_io.open_session(zenoh_io.make_config(None, connect=heights))
        subs.append(zenoh_io.ZenohSubscriber(session2, "rt/head/height", keep(readings)))

        # Control runs: heights flow, no fault, and the twin's head rises toward 250 mm.
        assert wait_for(lambda: len(readings) > 10, 60), "no heights from the tracker"
        assert wait_for(lambda: any(f.get("active") is False for f in faults), 30), faults[-3:]
        assert wait_for(lambda: twin_states and twin_states[-1]["height_mm"] > 245.6, 40), \
            twin_states[-1:] if twin_states else "no twin state"

        tracker.send_signal(signal.SIGKILL)
        tracker.wait(10)
        with lock:
            n_faults = len(faults)
        # Fails safe: a fault, and the valves on hold (no air in or out).
        assert wait_for(lambda: any(f.get("active") for f in faults[n_faults:]), 10), faults[-3:]
        assert wait_for(lambda: twin_states[-1]["hold"] is True, 5), twin_states[-1]
        held_at = twin_states[-1]["height_mm"]
        time.sleep(1.0)
        assert abs(twin_states[-1]["height_mm"] - held_at) < 0.05   # the bladder holds still

        procs.append(start("--source", f"sim:{twin_ep}", "--zenoh-endpoint", heights, "--quiet"))
        with lock:
            n_faults = len(faults)
        assert wait_for(lambda: any(f.get("active") is False for f in faults[n_faults:]), 60), \
            faults[-3:]
        assert wait_for(lambda: twin_states[-1]["hold"] is False, 10)
    finally:
        for s in subs or []:
            s.close()
        for p in procs:
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
        for sess in (session, session2):
            if sess is not None:
                sess.close()
