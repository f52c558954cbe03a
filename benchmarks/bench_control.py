"""Control figures: the tuned and the paper's law in the twin loop, python-control analysis, latencies.

Run: python benchmarks/bench_control.py [--seeds N] [--no-latency | --latency-only]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import control as ct
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tracker.control.laws import load_controller  # noqa: E402
from tracker.control.loop import noisy_measure, simulate_loop, step_metrics  # noqa: E402
from tracker.control.params import ValveLimits, load_model  # noqa: E402
from tracker.control.plant import PlantTwin  # noqa: E402

START_MM, TARGET_MM, STEP_AT_S = 245.1, 253.2, 5.0


def loop_metrics(name, model, seconds, seed, sigma=0.2, quantum=0.1):
    ctl = load_controller(name, model)
    rows = list(simulate_loop(ctl, PlantTwin.from_model(model), noisy_measure(sigma, quantum, seed),
                              seconds, [(0.0, START_MM), (STEP_AT_S, TARGET_MM)]))
    return step_metrics(rows, STEP_AT_S, START_MM, TARGET_MM)


def fmt(m):
    return (f"rise {m['rise_s']:6.2f} s  settling(2%) {m['settling_2pct_s']:7.2f} s  overshoot "
            f"{m['overshoot_mm']:.3f} mm  steady dev {m['steady_deviation_mm']:+.3f} mm  "
            f"max|dev| from 15 s {m['max_dev_after_mm']:.3f} mm  u {m['u_min']:.0f}..{m['u_max']:.0f}")


def analysis(model):
    p, g = model.plant, model.controllers["paper"]
    g0 = ct.tf([p.Kp * p.Tz, p.Kp], np.polymul([p.Tp1, 1.0], [p.Tp2, 1.0]))
    kp, ki = g["pi_kp"] + g["pid_kp"], g["pi_ki"] + g["pid_ki"]
    c = ct.tf([kp], [1]) + ct.tf([ki], [1, 0]) + ct.tf([g["pid_kd"], 0], [g["derivative_filter_s"], 1])
    fir_s = (model.fir.taps - 1) / 2 / model.fir.sample_rate_hz
    out = {}
    for label, delay in (("Td", p.Td), ("Td+FIR", p.Td + fir_s)):
        num, den = ct.pade(delay, 2)
        loop = c * g0 * ct.tf(num, den)
        gm, pm, wcg, wcp = ct.margin(loop)
        info = ct.step_info(ct.feedback(loop, 1), T=np.linspace(0, 600, 60001))
        out[label] = dict(gm=gm, pm=pm, wcg=wcg, wcp=wcp, rise=info["RiseTime"],
                          settle=info["SettlingTime"], overshoot=info["Overshoot"])
    # how much more loop gain would the paper's rise time need (same model, same structure)?
    num, den = ct.pade(p.Td + fir_s, 2)
    for k in np.arange(1.0, 5.0, 0.05):
        cl = ct.feedback(k * c * g0 * ct.tf(num, den), 1)
        if np.any(cl.poles().real >= 0):
            break
        info = ct.step_info(cl, T=np.linspace(0, 600, 60001))
        if info["RiseTime"] <= 6.29:
            out["gain_for_paper_rise"] = dict(k=k, settle=info["SettlingTime"], overshoot=info["Overshoot"],
                                              pm=ct.margin(k * c * g0 * ct.tf(num, den))[1])
            break
    return out


# ------------------------------------------------------------------- latency over real Zenoh/UDP

def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def latency(samples=60):
    from tracker.transport.messages import Reading, encode_json
    from tracker.transport.zenoh_io import JsonPublisher, JsonSubscriber, make_config, open_session
    from tracker.control.valves import decode_valve
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = open_session(make_config(listen=endpoint))
    board = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    board.bind(("127.0.0.1", 0))
    board.settimeout(0.5)
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, "-m", "tracker", "controller", "--setpoint-mm", "250",
                             "--controller", "paper", "--valve", f"udp:127.0.0.1:{board.getsockname()[1]}",
                             "--zenoh-endpoint", endpoint], cwd=REPO, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    beam_events = []
    cond = threading.Condition()

    def on_beam(m):
        with cond:
            beam_events.append((time.perf_counter(), m))
            cond.notify_all()
    sub = JsonSubscriber(session, "rt/head/beam_hold", on_beam)
    pub = JsonPublisher(session, "rt/head/height")
    seq = 0
    sent_at = {}

    def send(h):
        nonlocal seq
        sent_at[seq] = time.perf_counter()
        pub.put_bytes(encode_json(Reading(seq, time.time(), h, "ok", 700.0)))
        seq += 1
    # warm up: readings at the set-point until control runs
    for _ in range(60):
        send(250.0)
        time.sleep(1 / 30)
    beam_lat, valve_lat, pose_lat = [], [], []
    rng = np.random.default_rng(0)
    try:
        for i in range(samples):
            h = 253.0 if i % 2 == 0 else 250.0   # beyond / within the 2 mm tolerance
            with cond:
                n0 = len(beam_events)
            # drain the board socket so the next datagram is one sent after this frame
            board.setblocking(False)
            try:
                while True:
                    board.recv(100)
            except BlockingIOError:
                pass
            board.settimeout(0.5)
            # a random phase against the controller's 0.1 s tick, as a camera frame would have
            time.sleep(rng.uniform(0.0, 0.1))
            s = seq
            send(h)
            with cond:
                cond.wait_for(lambda: len(beam_events) > n0, timeout=2.0)
                if len(beam_events) > n0 and beam_events[n0][1].get("seq") == s:
                    beam_lat.append(beam_events[n0][0] - sent_at[s])
            # frame -> valve command: the first datagram after this frame (next 0.1 s tick)
            try:
                decode_valve(board.recv(100))
                valve_lat.append(time.perf_counter() - sent_at[s])
            except (TimeoutError, socket.timeout):
                pass
            for _ in range(6):
                send(h)
                time.sleep(1 / 30)
        # pose frame -> beam-hold: heights at the set-point, poses in and out of tolerance
        from tracker.transport.messages import Pose, encode_pose_json
        pose_pub = JsonPublisher(session, "rt/head/pose")
        for i in range(samples):
            out = i % 2 == 0
            for _ in range(3):
                send(250.0)
                time.sleep(1 / 30)
            time.sleep(rng.uniform(0.0, 0.1))
            with cond:
                n0 = len(beam_events)
            t_sent = time.perf_counter()
            pose_pub.put_bytes(encode_pose_json(Pose(i, time.time(), "ok", 2.5 if out else 0.0,
                                                     0.0, 0.0, 0.0, 0.0, 0.0, 0.1)))
            with cond:
                cond.wait_for(lambda: any(m.get("beam_hold") == out for _, m in beam_events[n0:]),
                              timeout=2.0)
                hit = [t for t, m in beam_events[n0:] if m.get("beam_hold") == out]
            if hit:
                pose_lat.append(hit[0] - t_sent)
        pose_pub.close()
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(15)
        sub.close()
        pub.close()
        session.close()
        board.close()
    return np.array(beam_lat) * 1e3, np.array(valve_lat) * 1e3, np.array(pose_lat) * 1e3


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--no-latency", action="store_true")
    ap.add_argument("--latency-only", action="store_true", help="only the Zenoh latency figures")
    a = ap.parse_args()
    if a.latency_only:
        _latency(a)
        return
    model = load_model()
    print(f"valve limit u {model.valve.u_min:g}..{model.valve.u_max:g}; step {START_MM} -> {TARGET_MM} mm at "
          f"t = {STEP_AT_S} s; Kinect stand-in: Gaussian sigma 0.2 mm, 0.1 mm quantisation, 30 Hz")
    print("\n== tuned (2-DOF: time-optimal feedforward on the model + Smith predictor PI) ==")
    worst_dev, worst_os = 0.0, 0.0
    t0 = time.perf_counter()
    for seed in range(a.seeds):
        m = loop_metrics("tuned", model, 90.0, seed)
        worst_dev, worst_os = max(worst_dev, m["max_dev_after_mm"]), max(worst_os, m["overshoot_mm"])
        if seed == 0:
            print("seed 0:", fmt(m))
    wall = time.perf_counter() - t0
    print(f"over {a.seeds} seeds: worst |h - set-point| from 15 s after the step {worst_dev:.3f} mm "
          f"(target <= 0.5), worst overshoot {worst_os:.3f} mm (target <= 0.4)  "
          f"[{'MET' if worst_dev <= 0.5 and worst_os <= 0.4 else 'NOT MET'}]")
    print(f"loop speed: {a.seeds * 90 / wall:.0f} virtual s per wall s")

    print("\n== the paper's PI + PID, same loop, same valve limit ==")
    m = loop_metrics("paper", model, 400.0, 0)
    print("with noise:   ", fmt(m))
    m0 = loop_metrics("paper", model, 400.0, 0, sigma=0.0, quantum=0.0)
    print("noise-free:   ", fmt(m0))
    free = dataclasses.replace(model, valve=ValveLimits(-1e7, 1e7))
    mu = loop_metrics("paper", free, 400.0, 0, sigma=0.0, quantum=0.0)
    print("no valve limit, noise-free:", fmt(mu))

    print("\n== python-control analysis of the paper's loop (linear, no valve limit; Pade 2 for the delay) ==")
    an = analysis(model)
    for label in ("Td", "Td+FIR"):
        r = an[label]
        print(f"delay {label:7s}: GM {r['gm']:.2f} ({20 * np.log10(r['gm']):.1f} dB) at {r['wcg']:.3f} rad/s, "
              f"PM {r['pm']:.1f} deg at {r['wcp']:.3f} rad/s; step: rise {r['rise']:.2f} s, "
              f"settling(2%) {r['settle']:.1f} s, overshoot {r['overshoot']:.1f} %")
    k = an.get("gain_for_paper_rise")
    if k:
        print(f"the paper's rise time 6.29 s would need {k['k']:.2f}x the loop gain: then settling "
              f"{k['settle']:.1f} s, overshoot {k['overshoot']:.1f} %, PM {k['pm']:.1f} deg")
    print("paper reports: rise 6.29 s, settling ~14 s -> NOT reproduced on the Table I model (see report)")

    print("\n== robustness: the twin's parameters off by the factor shown, the controllers' model unchanged ==")
    for change in ({"Kp": 0.8}, {"Kp": 1.2}, {"Tp1": 0.8}, {"Tp1": 1.2}, {"Tp2": 1.3}, {"Td": 1.25}):
        plant = dataclasses.replace(model.plant, **{k: getattr(model.plant, k) * v for k, v in change.items()})
        line = []
        for name in ("tuned", "paper"):
            twin = PlantTwin(plant, model.valve)
            twin.reset()
            rows = list(simulate_loop(load_controller(name, model), twin, noisy_measure(0.2, 0.1, 0), 150.0,
                                      [(0.0, START_MM), (STEP_AT_S, TARGET_MM)]))
            m = step_metrics(rows, STEP_AT_S, START_MM, TARGET_MM)
            line.append(f"{name}: overshoot {m['overshoot_mm']:.2f} mm, max|dev| from 15 s "
                        f"{m['max_dev_after_mm']:.2f} mm, settling(2%) {m['settling_2pct_s']:.0f} s")
        print(f"{str(change):14s} " + " | ".join(line))

    _latency(a)


def _latency(a) -> None:
    if not a.no_latency:
        print("\n== latency over real Zenoh on loopback (controller subprocess, UDP valve board socket) ==")
        beam, valve, pose = latency()
        if pose.size:
            print(f"pose frame -> beam-hold message received: p50 {np.percentile(pose, 50):.2f} ms, "
                  f"p99 {np.percentile(pose, 99):.2f} ms, max {pose.max():.2f} ms (n={pose.size}; limit 50 ms)")
        if beam.size:
            print(f"height frame -> beam-hold message received: p50 {np.percentile(beam, 50):.2f} ms, "
                  f"p99 {np.percentile(beam, 99):.2f} ms, max {beam.max():.2f} ms (n={beam.size}; limit 50 ms)")
        if valve.size:
            print(f"height frame -> next valve datagram received: p50 {np.percentile(valve, 50):.1f} ms, "
                  f"p99 {np.percentile(valve, 99):.1f} ms (n={valve.size}; the control step is 100 ms)")


if __name__ == "__main__":
    main()
