"""Soak: tracker (--source sim), twin and controller as three processes at 30 Hz on loopback; prints losses, CPU, RSS, latency and error.

    python benchmarks/soak.py --minutes 60 [--setpoint-mm 253.2] [--out DIR]
    python benchmarks/soak.py --faults [--kills 20] [--json faults.json]

A monitor session in this script (its own Zenoh peer, loopback only) listens to every height,
the valve commands, the twin's state and the controller's state. A plain soak prints:
  - readings lost (seq gaps at the monitor, rows missing from the tracker's CSV) and late
    (a capture interval over 1.5 frames; publish -> receive over one frame);
  - each process's CPU share and RSS at start and end, and the RSS slope in MB/h (least
    squares over the samples after the first minute);
  - publish -> receive p50/p99 of the heights (Zenoh's put timestamp to the monitor's arrival);
  - the twin's true height minus the set-point after settling, and the controller's faults.

`--faults` runs the loop with the controller on a UDP height input and injects, in turn:
SIGKILL of a random process at a random moment (`--kills` times, each restarted at once, as a
service manager would), the tracker SIGSTOPped for 2 s, 10,000 garbage and replayed UDP
datagrams at the controller's height port and at the twin's valve port, a second
controller, and a storm of 10,000 set-points. For each it prints how long after the last good
reading the valves were on hold, whether control came back, and the counts; then whether any
CSV lost a row that was published, and how often each fault was logged.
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
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import psutil

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tracker.control.valves import SentCommand, command_from_dict, encode_valve  # noqa: E402
from tracker.transport import zenoh_io  # noqa: E402
from tracker.transport.messages import decode_json, encode_udp  # noqa: E402

FRAME_S = 1.0 / 30.0


def free_port(kind=socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Monitor:
    """Counts and keeps what the processes publish (called on Zenoh threads)."""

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
        self.received: list[tuple[int, float, str]] = []   # (seq, pub wall s, status), fault runs
        self.keep_received = False
        self.recent: list = []                             # the last readings, for replays
        self.twin: list[tuple[float, float]] = []          # (monotonic s, true height mm)
        self.setpoint: list[tuple[float, float]] = []      # (monotonic s, controller set-point)
        self.faults: list[tuple[float, str | None]] = []   # controller fault changes
        self._fault: str | None = "unset"
        self.last_controller: dict | None = None
        self.controller_seqs: list[tuple[float, bool, int | None]] = []   # (t, hold, last seq), fault runs
        self.last_twin: dict | None = None
        self.commands: list[tuple[float, bool, int]] = []  # (sent wall s, hold, commander)
        self.recent_commands: list[SentCommand] = []

    def on_height(self, sample) -> None:
        now = time.time()
        try:
            r = decode_json(sample.payload.to_bytes())
        except Exception:  # noqa: BLE001 -- counted as a status
            r = None
        ts = sample.timestamp
        pub_s = ts.get_time().timestamp() if ts is not None else now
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
            lat = now - pub_s
            self.latency_s.append(lat)
            if lat > FRAME_S:
                self.late_delivery += 1
            if self.keep_received:
                self.received.append((r.seq, pub_s, r.status))
                self.recent.append(r)
                del self.recent[:-600]

    def on_command(self, sample) -> None:
        try:
            sent = command_from_dict(json.loads(sample.payload.to_bytes()))
        except Exception:  # noqa: BLE001 -- not ours to judge here
            return
        with self.lock:
            self.commands.append((sent.t_s, sent.command.hold, sent.commander))
            self.recent_commands.append(sent)
            del self.recent_commands[:-300]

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
            if self.keep_received:
                self.controller_seqs.append((float(d.get("t", 0.0)), bool(d.get("hold")), d.get("last_seq")))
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


class Rig:
    """The three processes on free loopback ports, each restartable; logs and CSVs in `out`."""

    def __init__(self, out: Path, setpoint_mm: float, udp_input: bool = False):
        self.out, self.setpoint_mm = out, setpoint_mm
        self.heights_ep = f"tcp/127.0.0.1:{free_port()}"
        self.twin_ep = f"tcp/127.0.0.1:{free_port()}"
        self.udp_port = free_port(socket.SOCK_DGRAM) if udp_input else None
        self.valve_port = free_port(socket.SOCK_DGRAM)
        self.env = {**os.environ, "PYTHONPATH": str(REPO)}
        self.procs: dict[str, subprocess.Popen] = {}
        self.runs: dict[str, int] = {"twin": 0, "tracker": 0, "controller": 0}
        self.csvs: list[Path] = []
        self.logs: list[Path] = []
        self._files = []

    def command(self, name: str, lift_mm: float = 0.0, second: bool = False) -> list[str]:
        py = [sys.executable, "-m", "tracker"]
        if name == "twin":
            return [*py, "twin", "--zenoh-listen", self.twin_ep, "--zenoh-endpoint", self.heights_ep,
                    "--valve-udp", f"127.0.0.1:{self.valve_port}", "--lift-mm", f"{lift_mm:.4f}"]
        if name == "tracker":
            csv = self.out / f"heights-{self.runs['tracker']}.csv"
            self.csvs.append(csv)
            cmd = [*py, "--source", f"sim:{self.twin_ep}", "--zenoh-endpoint", self.heights_ep,
                   "--csv", str(csv), "--quiet"]
            if self.udp_port:
                cmd += ["--udp", f"127.0.0.1:{self.udp_port}"]
            return cmd
        cmd = [*py, "controller", "--setpoint-mm", str(self.setpoint_mm), "--valve", "sim:zenoh",
               "--zenoh-endpoint", self.heights_ep, "--zenoh-connect", self.twin_ep]
        if self.udp_port and not second:
            cmd += ["--input", f"udp:127.0.0.1:{self.udp_port}"]
        return cmd

    def start(self, name: str, lift_mm: float = 0.0, as_name: str | None = None) -> subprocess.Popen:
        label = as_name or name
        log = self.out / f"{label}-{self.runs.get(label, 0)}.log"
        self.logs.append(log)
        f = open(log, "w")
        self._files.append(f)
        cmd = self.command(name, lift_mm, second=as_name is not None)
        p = subprocess.Popen(cmd, env=self.env, stdout=subprocess.DEVNULL, stderr=f)
        self.runs[label] = self.runs.get(label, 0) + 1
        if as_name is None:
            self.procs[name] = p
        return p

    def stop_all(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                try:
                    p.send_signal(signal.SIGCONT)
                except ProcessLookupError:
                    pass
                p.send_signal(signal.SIGTERM)
        for p in self.procs.values():
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
        for f in self._files:
            f.close()


def open_monitor(rig: Rig, mon: Monitor):
    session = zenoh_io.open_session(zenoh_io.make_config(None, connect=rig.heights_ep))
    session2 = zenoh_io.open_session(zenoh_io.make_config(None, connect=rig.twin_ep))
    subs = [session.declare_subscriber("rt/head/height", mon.on_height),
            session.declare_subscriber("rt/controller/state", mon.on_controller),
            session2.declare_subscriber("rt/twin/state", mon.on_twin),
            session2.declare_subscriber("rt/valve/command", mon.on_command)]
    return session, session2, subs


def wait_for(pred, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


# ------------------------------------------------------------------------------ plain soak

def soak(args, out: Path) -> int:
    rig = Rig(out, args.setpoint_mm)
    mon = Monitor()
    sessions = ()
    try:
        for name in ("twin", "tracker", "controller"):
            rig.start(name)
        t0 = time.monotonic()
        *sessions, subs = open_monitor(rig, mon)
        stats = [ProcStats(n, p) for n, p in rig.procs.items()]
        end = t0 + args.minutes * 60.0
        next_report = t0 + 300.0
        while time.monotonic() < end:
            for st in stats:
                st.sample()
            dead = [n for n, p in rig.procs.items() if p.poll() is not None]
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
        rig.stop_all()
        for s in sessions:
            s.close()

    rows = rig.csvs[0].read_text().splitlines()[1:]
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
        e = tw[tw[:, 0] - t0 >= args.settle_s, 1] - sp
        if e.size:
            print(f"twin true height - set-point from {args.settle_s:g} s: mean {e.mean():+.3f} mm, "
                  f"p1 {np.percentile(e, 1):+.3f}, p99 {np.percentile(e, 99):+.3f}, "
                  f"max |e| {np.abs(e).max():.3f} mm, within +-0.5 mm {np.mean(np.abs(e) <= 0.5) * 100:.2f} % "
                  f"(n={e.size})")
            print(f"  variation about its mean: max |e - mean| {np.abs(e - e.mean()).max():.3f} mm")
    c = mon.last_controller or {}
    print(f"controller faults (changes): {[(round(t - t0, 1), f) for t, f in mon.faults]}")
    print(f"controller counts {c.get('counts')}, drops {c.get('drops')}, rate {c.get('rate_hz')}")
    tc = (mon.last_twin or {}).get("counts") or {}
    print(f"twin counts {tc}")
    print(f"twin watchdog holds (no valve command for {(mon.last_twin or {}).get('command_timeout_s')} s): "
          f"{tc.get('watchdog')} (target 0: the controller writes every 40 ms)")
    return 0


# ------------------------------------------------------------------------------ faults

class FaultRun:
    def __init__(self, rig: Rig, mon: Monitor, rng: random.Random):
        self.rig, self.mon, self.rng = rig, mon, rng
        self.results: list[dict] = []

    def in_control(self) -> bool:
        c = self.mon.last_controller
        return bool(c and c.get("fault") is None and not c.get("hold"))

    def fresh(self, since_s: float = 0.0) -> bool:
        """In control, by the state of a live controller (sent within 0.5 s, and after since_s)."""
        return self.in_control() and self.mon.last_controller.get("t", 0) > max(time.time() - 0.5, since_s)

    def settle(self, timeout_s: float = 90.0, since_s: float = 0.0) -> bool:
        """Control came back (a live controller in control, by a state sent after since_s, Unix
        s); then a second before the next fault. (On a loaded machine a momentary stale hold
        may follow: that is not a failure to recover.)"""
        ok = wait_for(lambda: self.fresh(since_s), timeout_s)
        time.sleep(1.0)
        return ok

    def back_in_control(self, timeout_s: float = 20.0) -> bool:
        return wait_for(self.fresh, timeout_s)

    def last_good_pub_s(self, before_s: float) -> float | None:
        with self.mon.lock:
            for seq, pub_s, status in reversed(self.mon.received):
                if status == "ok" and pub_s <= before_s:
                    return pub_s
        return None

    def outage(self, kind: str, act) -> dict:
        """Stop the heights (act()); when the valves went to hold, how long after the last good
        reading (the first hold command after the last control command, against the last ok
        reading published before it)."""
        t_fault = time.time()
        act()
        time.sleep(0.8)
        with self.mon.lock:
            cmds = [c for c in self.mon.commands if c[0] >= t_fault - 2.0]
        switch_s = None
        for (t_a, hold_a, _), (t_b, hold_b, _) in zip(cmds, cmds[1:]):
            if not hold_a and hold_b and t_b >= t_fault:
                switch_s = t_b
                break
        last_good = None if switch_s is None else self.last_good_pub_s(switch_s)
        # The same against the last reading the controller itself took (its state at the hold
        # names it): a kill between the tracker's sends can leave the monitor one reading ahead.
        ctl_good = None
        if switch_s is not None:
            with self.mon.lock:
                seq = next((q for t, hold, q in self.mon.controller_seqs
                            if hold and t >= switch_s - 0.005), None)
                pub = {s: p for s, p, st in self.mon.received if st == "ok"}
            ctl_good = pub.get(seq)
        return {"fault": kind, "t": t_fault,
                "hold_after_last_good_ms": None if last_good is None
                else round((switch_s - last_good) * 1e3, 1),
                "hold_after_controllers_last_good_ms": None if ctl_good is None
                else round((switch_s - ctl_good) * 1e3, 1)}

    def kill(self, name: str) -> dict:
        rig = self.rig
        p = rig.procs[name]
        time.sleep(self.rng.uniform(0.0, 3.0))      # a random moment
        t_kill = time.time()
        lift = float((self.mon.last_twin or {}).get("lift_mm", 0.0))
        if name == "tracker":
            r = self.outage("SIGKILL tracker", lambda: p.send_signal(signal.SIGKILL))
        else:
            p.send_signal(signal.SIGKILL)
            r = {"fault": f"SIGKILL {name}", "t": t_kill}
        p.wait(10)
        if name == "controller":
            # the twin's watchdog, as a valve board's, holds when its commander goes quiet; its
            # state says when (watchdog_t) and when it took the last command (last_command_t)
            ok = wait_for(lambda: (self.mon.last_twin or {}).get("watchdog_hold") is True
                          and ((self.mon.last_twin or {}).get("watchdog_t") or 0) > t_kill - 1.0, 5.0)
            with self.mon.lock:
                last_cmd = max((c[0] for c in self.mon.commands), default=None)
                tw = dict(self.mon.last_twin or {})
            r["twin_watchdog_hold"] = ok
            r["last_command_to_kill_ms"] = None if last_cmd is None else round((t_kill - last_cmd) * 1e3, 1)
            if ok:
                r["hold_after_kill_ms"] = round((tw["watchdog_t"] - t_kill) * 1e3, 1)
                r["hold_after_last_command_ms"] = round((tw["watchdog_t"] - tw["last_command_t"]) * 1e3, 1)
        restarted_s = time.time()
        rig.start(name, lift_mm=lift)
        t0 = time.monotonic()
        # a killed controller's last state can still look fresh: wait for the new one's
        r["recovered"] = self.settle(since_s=restarted_s if name == "controller" else 0.0)
        r["recovery_s"] = round(time.monotonic() - t0, 2)
        return r

    def sigstop(self) -> dict:
        p = self.rig.procs["tracker"]

        def act():
            p.send_signal(signal.SIGSTOP)
        r = self.outage("SIGSTOP tracker 2 s", act)
        time.sleep(max(0.0, 2.0 - (time.time() - r["t"])))
        p.send_signal(signal.SIGCONT)
        t0 = time.monotonic()
        r["recovered"] = self.settle()
        r["recovery_s"] = round(time.monotonic() - t0, 2)
        return r

    def garbage(self, n: int = 10_000) -> dict:
        rng = self.rng
        with self.mon.lock:
            recent = list(self.mon.recent)
            cmds = list(self.mon.recent_commands)
        replays = [encode_udp(r) for r in recent]
        before = dict((self.mon.last_controller or {}).get("drops") or {})
        twin_before = dict((self.mon.last_twin or {}).get("counts") or {})
        t0 = time.monotonic()
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            for i in range(n):
                kind = i % 4
                if kind == 0:
                    d = rng.randbytes(rng.randrange(0, 64))
                elif kind == 1:
                    d = bytearray(rng.choice(replays))
                    d[rng.randrange(4, 24)] ^= 0xFF      # bit-flipped: CRC fails
                    d = bytes(d)
                elif kind == 2:
                    d = replays[(i // 4) % len(replays)]  # the old stream, in order
                else:
                    d = rng.choice(replays)
                tx.sendto(d, ("127.0.0.1", self.rig.udp_port))
                # and at the valve port: garbage and replayed commands of the live commander
                if kind in (0, 1):
                    v = rng.randbytes(rng.choice((0, 36, 44, 60)))
                else:
                    v = encode_valve(rng.choice(cmds))
                tx.sendto(v, ("127.0.0.1", self.rig.valve_port))
                if i % 200 == 199:
                    time.sleep(0.005)   # bounded in time too: ~0.5 s; do not just overrun buffers
        sent_s = time.monotonic() - t0
        time.sleep(1.5)
        after = (self.mon.last_controller or {}).get("drops") or {}
        twin_after = (self.mon.last_twin or {}).get("counts") or {}
        return {"fault": f"{n} garbage + replayed UDP datagrams to the controller and the valve port",
                "sent_in_s": round(sent_s, 2), "in_control_after": self.back_in_control(),
                "controller_drops": {k: after.get(k, 0) - before.get(k, 0) for k in after},
                "twin_counts": {k: twin_after.get(k, 0) - twin_before.get(k, 0) for k in twin_after}}

    def second_controller(self) -> dict:
        p = self.rig.start("controller", as_name="controller-second")
        try:
            code = p.wait(30)
        except subprocess.TimeoutExpired:
            p.kill()
            code = None
        log = self.rig.logs[-1].read_text()
        return {"fault": "a second controller on the same keys", "exit_status": code,
                "its_line": log.strip().splitlines()[-1] if log.strip() else "",
                "in_control_after": self.back_in_control(),
                "commanders_seen_by_valves": len({c[2] for c in self.mon.commands[-50:]})}

    def setpoint_storm(self, n: int = 10_000) -> dict:
        session = zenoh_io.open_session(zenoh_io.make_config(None, connect=self.rig.heights_ep))
        before = dict((self.mon.last_controller or {}).get("counts") or {})
        try:
            pub = zenoh_io.JsonPublisher(session, "rt/head/setpoint")
            time.sleep(1.0)   # discovery
            sp = self.rig.setpoint_mm
            t0 = time.monotonic()
            for i in range(n):
                k = i % 4
                value = ({"setpoint_mm": sp + self.rng.uniform(-0.05, 0.05)} if k == 0 else
                         {"setpoint_mm": 400.0} if k == 1 else "garbage" if k == 2 else sp)
                pub.put(value)
            sent_s = time.monotonic() - t0
            time.sleep(0.3)
            pub.put({"setpoint_mm": sp})     # after the storm: the set-point it should end on
            time.sleep(1.5)
            pub.close()
        finally:
            session.close()
        after = (self.mon.last_controller or {}).get("counts") or {}
        return {"fault": f"storm of {n} set-points", "sent_in_s": round(sent_s, 2),
                "in_control_after": self.back_in_control(),
                "setpoint_after": (self.mon.last_controller or {}).get("setpoint_mm"),
                "refused": after.get("setpoint_refused", 0) - before.get("setpoint_refused", 0),
                "taken": after.get("setpoints", 0) - before.get("setpoints", 0)}


def faults(args, out: Path) -> int:
    rng = random.Random(args.seed)
    rig = Rig(out, args.setpoint_mm, udp_input=True)
    mon = Monitor()
    mon.keep_received = True
    run = FaultRun(rig, mon, rng)
    sessions = ()
    try:
        for name in ("twin", "tracker", "controller"):
            rig.start(name)
        *sessions, subs = open_monitor(rig, mon)
        if not run.settle(120):
            print("faults: the loop never came under control", flush=True)
            return 1
        plan = [rng.choice(("tracker", "controller", "twin")) for _ in range(args.kills)]
        for name in ("tracker", "controller", "twin"):   # each at least once
            if name not in plan:
                plan[rng.randrange(len(plan))] = name
        for name in plan:
            run.results.append(run.kill(name))
            print(f"faults: {run.results[-1]}", flush=True)
        for step in (run.sigstop, run.garbage, run.second_controller, run.setpoint_storm):
            run.results.append(step())
            print(f"faults: {run.results[-1]}", flush=True)
            run.settle()
        for s in subs:
            s.undeclare()
    finally:
        rig.stop_all()
        for s in sessions:
            s.close()

    # CSVs: every reading that was published is in its run's CSV, every row whole.
    published = {}
    run_i = -1
    last = None
    for seq, _, _ in mon.received:
        if last is None or seq <= last:
            run_i += 1
        published.setdefault(run_i, set()).add(seq)
        last = seq
    csv_report = []
    missing_total = 0
    for i, path in enumerate(rig.csvs):
        lines = path.read_text().splitlines()
        rows = lines[1:]
        ncol = len(lines[0].split(","))
        broken = sum(1 for r in rows if len(r.split(",")) != ncol)
        seqs = {int(r.split(",", 1)[0]) for r in rows if len(r.split(",")) == ncol}
        csv_report.append((path.name, len(rows), broken))
    # match monitor runs to CSVs by seq sets (a restart the monitor saw starts a new run)
    csv_sets = [{int(r.split(",", 1)[0]) for r in p.read_text().splitlines()[1:] if r.count(",")}
                for p in rig.csvs]
    for seqs in published.values():
        best = max(csv_sets, key=lambda s: len(seqs & s))
        missing_total += len(seqs - best)
    logs = {p.name: p.read_text() for p in rig.logs}
    ctl_logs = "".join(v for k, v in logs.items() if k.startswith("controller-") and "second" not in k)
    stale_lines = ctl_logs.count("fault stale")
    # Logged once per fault: a second "fault stale" before "readings are back" is a repeat.
    # (A starved machine may add real, separate outages: those are not repeats.)
    repeats = 0
    for k, v in logs.items():
        if k.startswith("controller-") and "second" not in k:
            active = False
            for line in v.splitlines():
                if "fault stale" in line:
                    repeats += active
                    active = True
                elif "readings are back" in line or "fault rate" in line:
                    active = False
    outages = sum(1 for r in run.results if r["fault"] in ("SIGKILL tracker", "SIGSTOP tracker 2 s"))
    holds = [r["hold_after_last_good_ms"] for r in run.results if r.get("hold_after_last_good_ms") is not None]
    print("\nfault                                   hold after last good reading   recovered")
    for r in run.results:
        h = r.get("hold_after_last_good_ms")
        extra = {k: v for k, v in r.items() if k not in ("fault", "t", "hold_after_last_good_ms", "recovered")}
        print(f"  {r['fault']:<38} {'' if h is None else f'{h:7.1f} ms':>12}   {r.get('recovered', r.get('in_control_after'))}  {extra}")
    if holds:
        print(f"hold after the last good reading over {len(holds)} outages: max {max(holds):.1f} ms, "
              f"median {float(np.median(holds)):.1f} ms (target <= 200 ms)")
    own = [r["hold_after_controllers_last_good_ms"] for r in run.results
           if r.get("hold_after_controllers_last_good_ms") is not None]
    if own:
        print(f"  ... after the last good reading the controller itself took: max {max(own):.1f} ms, "
              f"median {float(np.median(own)):.1f} ms ({len(own)} outages)")
    ctl_holds = [(r["hold_after_kill_ms"], r["hold_after_last_command_ms"]) for r in run.results
                 if r.get("hold_after_kill_ms") is not None]
    if ctl_holds:
        a = np.array(ctl_holds)
        print(f"controller kills: the twin's watchdog held {len(a)} times, after the SIGKILL p50 "
              f"{np.median(a[:, 0]):.1f} / max {a[:, 0].max():.1f} ms, after its last command p50 "
              f"{np.median(a[:, 1]):.1f} / max {a[:, 1].max():.1f} ms (target <= 200 ms)")
    print(f"CSVs: {len(rig.csvs)} files {csv_report}; published readings missing from their CSV: {missing_total}")
    print(f"controller 'fault stale' log lines {stale_lines} for {outages} height outages "
          f"(controller kills excluded: a fresh process logs its own no-reading); "
          f"repeated while the fault stood: {repeats}")
    summary = {"results": run.results, "csvs": csv_report, "missing_from_csv": missing_total,
               "stale_log_lines": stale_lines, "outages": outages, "stale_log_repeats": repeats,
               "max_hold_ms": max(holds) if holds else None,
               "controller_kill_holds_ms": ctl_holds,
               "twin_refusal_lines": sum(v.count("refused valve commands from") for k, v in logs.items()
                                         if k.startswith("twin-")),
               "tracebacks": [k for k, v in logs.items() if "Traceback" in v]}
    print(f"twin logs: refusal lines {summary['twin_refusal_lines']}; logs with a traceback: {summary['tracebacks']}")
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=1))
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=2.0)
    ap.add_argument("--setpoint-mm", type=float, default=253.2)
    ap.add_argument("--settle-s", type=float, default=45.0,
                    help="judge the twin's error from this long after the start (default 45 s)")
    ap.add_argument("--sample-s", type=float, default=10.0, help="CPU/RSS sampling period")
    ap.add_argument("--out", default=None, help="folder for the logs and the CSV (default: a temp folder)")
    ap.add_argument("--faults", action="store_true", help="inject the faults instead of a plain soak")
    ap.add_argument("--kills", type=int, default=20, help="--faults: how many SIGKILLs (default 20)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--json", default=None, help="--faults: also write the results here")
    args = ap.parse_args()
    out = Path(args.out or tempfile.mkdtemp(prefix="soak-"))
    out.mkdir(parents=True, exist_ok=True)
    return faults(args, out) if args.faults else soak(args, out)


if __name__ == "__main__":
    raise SystemExit(main())
