"""How soon the valves hold after the controller is SIGKILLed: twin + controller on loopback, repeated kills.

    python benchmarks/bench_watchdog.py [--kills 20] [--seed 1] [--timeout-s 0.2]

A height stream from this script (30 Hz on Zenoh, below the set-point, so the controller keeps
inflating), `tracker twin` and `tracker controller --valve sim:zenoh`. Each round waits until
the twin follows the controller with its valves open, runs 1-3 s (a random moment), SIGKILLs
the controller and reads, from the twin's state, when its watchdog held (`watchdog_t`, the
twin's clock) against the kill and against the last command it took (`last_command_t`); then
restarts the controller (a service manager would) and goes on. Prints p50 / p90 / max of both,
the commands per control step (keepalives), and the watchdog holds that were not kills
(spurious: the target is none) over the time in control.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tracker.transport import zenoh_io  # noqa: E402
from tracker.transport.messages import Reading  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Watch:
    """The twin's newest state, and counts of commands and controller steps (Zenoh threads)."""

    def __init__(self):
        self.lock = threading.Lock()
        self.twin: dict | None = None
        self.commands = 0
        self.steps = 0

    def on_twin(self, sample) -> None:
        d = json.loads(sample.payload.to_bytes())
        with self.lock:
            self.twin = d

    def on_command(self, sample) -> None:
        with self.lock:
            self.commands += 1

    def on_step(self, sample) -> None:
        with self.lock:
            self.steps += 1

    def wait(self, pred, timeout_s: float) -> dict | None:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            with self.lock:
                d = self.twin
            if d is not None and pred(d):
                return d
            time.sleep(0.005)
        return None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kills", type=int, default=20)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--timeout-s", type=float, default=None,
                    help="the twin's --command-timeout-s (default: the twin's own, 0.2 s)")
    args = ap.parse_args()
    rng = random.Random(args.seed)
    hub_ep, twin_ep = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    py = [sys.executable, "-m", "tracker"]
    session = zenoh_io.open_session(zenoh_io.make_config(None, listen=hub_ep))
    watch = Watch()
    subs = [session.declare_subscriber("rt/twin/state", watch.on_twin),
            session.declare_subscriber("rt/valve/command", watch.on_command),
            session.declare_subscriber("rt/controller/state", watch.on_step)]
    pub = zenoh_io.ZenohPublisher(session)
    stop = threading.Event()

    def heights() -> None:
        seq = 0
        while not stop.wait(1 / 30):
            pub.publish(Reading(seq, time.time(), 250.0, "ok", 460.0))
            seq += 1
    threading.Thread(target=heights, daemon=True).start()
    twin_cmd = [*py, "twin", "--zenoh-listen", twin_ep, "--zenoh-endpoint", hub_ep]
    if args.timeout_s is not None:
        twin_cmd += ["--command-timeout-s", str(args.timeout_s)]
    ctl_cmd = [*py, "controller", "--setpoint-mm", "252", "--valve", "sim:zenoh",
               "--zenoh-endpoint", hub_ep, "--zenoh-connect", twin_ep]
    twin = subprocess.Popen(twin_cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ctl = None
    after_kill_ms, after_last_ms, per_step = [], [], []
    in_control_s = 0.0
    failures = 0
    try:
        for i in range(args.kills):
            ctl = subprocess.Popen(ctl_cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            # the twin follows this controller (a new commander) with its valves open
            prev = (watch.twin or {}).get("commander")
            m = watch.wait(lambda d: d.get("commander") not in (None, prev) and not d["hold"]
                           and not d["watchdog_hold"], 60)
            if m is None:
                print(f"kill {i}: the twin never followed the restarted controller", flush=True)
                failures += 1
                ctl.kill()
                ctl.wait()
                continue
            t_on = time.monotonic()
            with watch.lock:
                c0, s0 = watch.commands, watch.steps
            time.sleep(rng.uniform(1.0, 3.0))
            with watch.lock:
                per_step.append((watch.commands - c0) / max(1, watch.steps - s0))
            t_kill = time.time()
            in_control_s += time.monotonic() - t_on
            ctl.send_signal(signal.SIGKILL)
            ctl.wait(10)
            held = watch.wait(lambda d: d["watchdog_hold"] and (d["watchdog_t"] or 0) > t_kill - 1.0, 5)
            if held is None:
                print(f"kill {i}: no watchdog hold within 5 s", flush=True)
                failures += 1
                continue
            after_kill_ms.append((held["watchdog_t"] - t_kill) * 1e3)
            after_last_ms.append((held["watchdog_t"] - held["last_command_t"]) * 1e3)
            print(f"kill {i}: hold {after_kill_ms[-1]:6.1f} ms after the kill, "
                  f"{after_last_ms[-1]:6.1f} ms after the last command", flush=True)
        final = watch.wait(lambda d: True, 5) or {}
    finally:
        stop.set()
        for p in (ctl, twin):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(15)
                except subprocess.TimeoutExpired:
                    p.kill()
        for s in subs:
            s.undeclare()
        session.close()
    watchdogs = (final.get("counts") or {}).get("watchdog", 0)
    print(f"\ntwin --command-timeout-s {final.get('command_timeout_s')}, {len(after_kill_ms)} kills "
          f"measured, {failures} failed")
    for name, v in (("hold after the SIGKILL", after_kill_ms),
                    ("hold after the last command taken", after_last_ms)):
        if v:
            a = np.array(v)
            print(f"{name:34}: p50 {np.percentile(a, 50):6.1f} ms, p90 {np.percentile(a, 90):6.1f} ms, "
                  f"min {a.min():6.1f}, max {a.max():6.1f} ms (target <= 200 ms)")
    if per_step:
        print(f"commands per control step (0.1 s, keepalives included): median {np.median(per_step):.2f}")
    print(f"watchdog holds {watchdogs} for {len(after_kill_ms)} kills: {watchdogs - len(after_kill_ms)} "
          f"spurious over {in_control_s:.0f} s in control")
    return 0 if failures == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
