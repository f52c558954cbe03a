"""Soak: tracker (--source sim), twin and controller as three processes at 30 Hz on loopback; prints losses, CPU, RSS, latency and error.

    python benchmarks/soak.py --minutes 60 [--setpoint-mm 253.2] [--out DIR]

A monitor session in this script (its own Zenoh peer, loopback only) listens to every height,
the twin's state and the controller's state. At the end it prints:
  - readings lost (seq gaps at the monitor, rows missing from the tracker's CSV) and late
    (a capture interval over 1.5 frames; publish -> receive over one frame);
  - each process's CPU share and RSS at start and end, and the RSS slope in MB/h (least
    squares over the samples after the first minute);
  - publish -> receive p50/p99 of the heights (Zenoh's put timestamp to the monitor's arrival);
  - the twin's true height minus the set-point after settling, and the controller's faults.
Everything goes to stdout; the processes' logs and the tracker's CSV stay in --out.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import psutil

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tracker.transport import zenoh_io  # noqa: E402
from tracker.transport.messages import decode_json  # noqa: E402

FRAME_S = 1.0 / 30.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Monitor:
    """Counts and keeps what the three processes publish (called on Zenoh threads)."""

    def __init__(self):
        self.lock = threading.Lock()
        self.last_seq: int | None = None
        self.heights = 0
        self.gaps = 0            # readings missing between two received seqs
        self.restarts = 0        # seq went back (a restarted tracker)
        self.late_capture = 0    # capture interval > 1.5 frames
        self.late_delivery = 0   # publish -> receive > one frame
        self.last_t: float | None = None
        self.latency_s: list[float] = []
        self.status: dict[str, int] = {}
        self.twin: list[tuple[float, float]] = []          # (monotonic s, true height mm)
        self.setpoint: list[tuple[float, float]] = []      # (monotonic s, controller set-point)
        self.faults: list[tuple[float, str | None]] = []   # controller fault changes
        self._fault: str | None = "unset"
        self.last_controller: dict | None = None
        self.last_twin: dict | None = None

    def on_height(self, sample) -> None:
        now = time.time()
        try:
            r = decode_json(sample.payload.to_bytes())
        except Exception:  # noqa: BLE001 -- counted below as a status
            r = None
        ts = sample.timestamp
        with self.lock:
            if r is None:
                self.status["undecodable"] = self.status.get("undecodable", 0) + 1
                return
            self.heights += 1
            self.status[r.status] = self.status.get(r.status, 0) + 1
            if self.last_seq is not None:
                if r.seq > self.last_seq + 1:
                    self.gaps += r.seq - self.last_seq - 1
                elif r.seq <= self.last_seq:
                    self.restarts += 1
            self.last_seq = r.seq
            if self.last_t is not None and r.t_s - self.last_t > 1.5 * FRAME_S:
                self.late_capture += 1
            self.last_t = r.t_s
            if ts is not None:
                lat = now - ts.get_time().timestamp()
                self.latency_s.append(lat)
                if lat > FRAME_S:
                    self.late_delivery += 1

    def on_twin(self, sample) -> None:
        try:
            d = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        with self.lock:
            self.twin.append((time.monotonic(), float(d["height_mm"])))
            self.last_twin = d

    def on_controller(self, sample) -> None:
        try:
            d = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        with self.lock:
            self.last_controller = d
            if not self.setpoint or self.setpoint[-1][1] != d["setpoint_mm"]:
                self.setpoint.append((time.monotonic(), float(d["setpoint_mm"])))
            if d.get("fault") != self._fault:
                self._fault = d.get("fault")
                self.faults.append((time.monotonic(), self._fault))


class ProcStats:
    """CPU share and RSS of one process, sampled."""

    def __init__(self, name: str, popen: subprocess.Popen):
        self.name, self.popen = name, popen
        self.proc = psutil.Process(popen.pid)
        self.samples: list[tuple[float, float, float]] = []   # (monotonic s, cpu s, rss MB)

    def sample(self) -> None:
        try:
            t = self.proc.cpu_times()
            rss = self.proc.memory_info().rss / 2**20
        except psutil.Error:
            return
        self.samples.append((time.monotonic(), t.user + t.system, rss))

    def summary(self, t0: float) -> str:
        s = np.array(self.samples)
        if len(s) < 2:
            return f"{self.name:<10} (too few samples)"
        cpu = (s[-1, 1] - s[0, 1]) / (s[-1, 0] - s[0, 0]) * 100
        late = s[s[:, 0] - t0 >= 60.0]
        slope = float("nan")
        if len(late) >= 3:
            slope = float(np.polyfit((late[:, 0] - late[0, 0]) / 3600.0, late[:, 2], 1)[0])
        start_rss = late[0, 2] if len(late) else s[0, 2]
        return (f"{self.name:<10} CPU {cpu:5.1f} % of one core; RSS {start_rss:6.1f} MB at 1 min, "
                f"{s[-1, 2]:6.1f} MB at end; slope {slope:+.2f} MB/h")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=2.0)
    ap.add_argument("--setpoint-mm", type=float, default=253.2)
    ap.add_argument("--settle-s", type=float, default=45.0,
                    help="judge the twin's error from this long after the start (default 45 s)")
    ap.add_argument("--sample-s", type=float, default=10.0, help="CPU/RSS sampling period")
    ap.add_argument("--out", default=None, help="folder for the logs and the CSV (default: a temp folder)")
    args = ap.parse_args()
    out = Path(args.out or tempfile.mkdtemp(prefix="soak-"))
    out.mkdir(parents=True, exist_ok=True)
    heights_ep = f"tcp/127.0.0.1:{free_port()}"
    twin_ep = f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    py = [sys.executable, "-m", "tracker"]
    commands = {
        "twin": [*py, "twin", "--zenoh-listen", twin_ep, "--zenoh-endpoint", heights_ep],
        "tracker": [*py, "--source", f"sim:{twin_ep}", "--zenoh-endpoint", heights_ep,
                    "--csv", str(out / "heights.csv"), "--quiet"],
        "controller": [*py, "controller", "--setpoint-mm", str(args.setpoint_mm), "--valve", "sim:zenoh",
                       "--zenoh-endpoint", heights_ep, "--zenoh-connect", twin_ep],
    }
    procs: dict[str, subprocess.Popen] = {}
    logs = []
    mon = Monitor()
    session = session2 = None
    try:
        for name, cmd in commands.items():
            log = open(out / f"{name}.log", "w")
            logs.append(log)
            procs[name] = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=log)
        t0 = time.monotonic()
        session = zenoh_io.open_session(zenoh_io.make_config(None, connect=heights_ep))
        session2 = zenoh_io.open_session(zenoh_io.make_config(None, connect=twin_ep))
        subs = [session.declare_subscriber("rt/head/height", mon.on_height),
                session.declare_subscriber("rt/controller/state", mon.on_controller),
                session2.declare_subscriber("rt/twin/state", mon.on_twin)]
        stats = [ProcStats(n, p) for n, p in procs.items()]
        end = t0 + args.minutes * 60.0
        next_report = t0 + 300.0
        while time.monotonic() < end:
            for st in stats:
                st.sample()
            dead = [n for n, p in procs.items() if p.poll() is not None]
            if dead:
                print(f"soak: {', '.join(dead)} exited early", flush=True)
                break
            if time.monotonic() >= next_report:
                next_report += 300.0
                with mon.lock:
                    tw = mon.twin[-1][1] if mon.twin else float("nan")
                print(f"soak: {(time.monotonic() - t0) / 60:.0f} min: {mon.heights} heights, "
                      f"{mon.gaps} lost, twin {tw:.2f} mm", flush=True)
            time.sleep(min(args.sample_s, max(0.0, end - time.monotonic())))
        for st in stats:
            st.sample()
        wall_s = time.monotonic() - t0
        for s in subs:
            s.undeclare()
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs.values():
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
        for log in logs:
            log.close()
        for s in (session, session2):
            if s is not None:
                s.close()

    # ---- report
    rows = (out / "heights.csv").read_text().splitlines()[1:]
    seqs = [int(r.split(",", 1)[0]) for r in rows if r]
    csv_gaps = sum(1 for a, b in zip(seqs, seqs[1:]) if b != a + 1)
    lat = np.array(mon.latency_s) * 1e3
    print(f"soak: {wall_s / 60:.1f} min, set-point {args.setpoint_mm} mm, logs in {out}")
    print(f"readings: {mon.heights} received ({mon.heights / wall_s:.2f}/s), {len(seqs)} in the CSV "
          f"(CSV seq breaks {csv_gaps}); lost (seq gaps at the monitor) {mon.gaps}; "
          f"tracker restarts seen {mon.restarts}; statuses {mon.status}")
    print(f"late: capture interval > 1.5 frames: {mon.late_capture}; publish -> receive > 33 ms: "
          f"{mon.late_delivery}")
    if lat.size:
        print(f"publish -> receive (Zenoh put timestamp to monitor): p50 {np.percentile(lat, 50):.3f} ms, "
              f"p99 {np.percentile(lat, 99):.3f} ms, max {lat.max():.1f} ms (n={lat.size})")
    for st in stats:
        print(st.summary(t0))
    tw = np.array(mon.twin)
    sp = mon.setpoint[-1][1] if mon.setpoint else args.setpoint_mm
    if tw.size:
        sel = tw[:, 0] - t0 >= args.settle_s
        e = tw[sel, 1] - sp
        if e.size:
            print(f"twin true height - set-point from {args.settle_s:g} s: mean {e.mean():+.3f} mm, "
                  f"p1 {np.percentile(e, 1):+.3f}, p99 {np.percentile(e, 99):+.3f}, "
                  f"max |e| {np.abs(e).max():.3f} mm, within +-0.5 mm {np.mean(np.abs(e) <= 0.5) * 100:.2f} % "
                  f"(n={e.size})")
            print(f"  variation about its mean: max |e - mean| {np.abs(e - e.mean()).max():.3f} mm")
    c = mon.last_controller or {}
    print(f"controller faults (changes): {[(round(t - t0, 1), f) for t, f in mon.faults]}")
    print(f"controller counts {c.get('counts')}, drops {c.get('drops')}, rate {c.get('rate_hz')}")
    tws = mon.last_twin or {}
    print(f"twin counts {tws.get('counts')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
