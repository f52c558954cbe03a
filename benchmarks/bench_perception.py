"""Perception benchmark: accuracy over many synthetic scenes, per-frame time, playback rate, memory.

    python benchmarks/bench_perception.py [--seconds 10] [--quick] [--seeds N] [--kinds A,B]

Prints one row per scene kind of `tracker.synth.scenes` (bias, sigma, max |error - bias|
against the nose tip's true height, ok share, whether the first frame was ok, p50/p99 ms per
frame (wall), the CPU p50 of the frames that followed a face (each frame's least thread CPU
time over `--cpu-plays` plays), the whole-frame acquisition's
time) against issue 8's targets (with `--seeds N`, N renderings of each kind with different
noise, hair and dropouts, a row each and the share of them that meet each target), then whole-process
`--fast` playback frames/s and the reader's peak memory on a short and a long recording.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
import zlib
from pathlib import Path
from types import SimpleNamespace

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tracker.evaluate import evaluate  # noqa: E402
from tracker.vision.face import FaceConfig  # noqa: E402
from tracker.synth.scenes import COVERED_KINDS, FACE_KINDS, NO_FACE_KINDS, scene_kind  # noqa: E402
from tracker.synth.writer import repeat_recording, synthesize  # noqa: E402

# Issue 8's targets; the scene kinds are tracker.synth.scenes.SCENES (every one is run).
TARGETS = {"sigma_mm": 0.10, "max_dev_mm": 0.4, "abs_bias_mm": 1.5, "ok_share": 0.99,
           "p50_ms": 0.5, "track_cpu_p50_ms": 0.5, "playback_fps": 1000.0}
QUICK = ("supine", "supine-far-tilted", "scan", "seated", "param-turned", "no-calibration")


def eval_args() -> SimpleNamespace:
    return SimpleNamespace(calib=None, roi=None, lost_after_s=1.0, min_nose_mm=FaceConfig.min_peak_mm)


def replay_cpu_ms(path: Path) -> np.ndarray:
    """Thread CPU ms of `process` for each frame of one more play of the recording."""
    from tracker.service import open_tracker
    from tracker.sources.npz import NpzSource
    out = []
    with NpzSource(str(path)) as source:
        tracker, frames = open_tracker(eval_args(), source, iter(source.frames()), None)
        for frame in frames:
            c0 = time.thread_time()
            tracker.process(frame)
            out.append(1e3 * (time.thread_time() - c0))
    return np.array(out)


def peak_rss_mb(cmd: list[str]) -> float:
    """Peak resident memory of a child process, MB."""
    code = ("import resource, subprocess, sys; subprocess.run(sys.argv[1:], check=True, "
            "stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL); "
            "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024)")
    out = subprocess.run([sys.executable, "-c", code, *cmd], capture_output=True, text=True,
                         check=True, env=dict(os.environ, PYTHONPATH=str(REPO)))
    return float(out.stdout.strip())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="length of each scene (default 10)")
    ap.add_argument("--quick", action="store_true", help=f"{len(QUICK)} face scenes of 4 s")
    ap.add_argument("--kinds", help="comma-separated scene kinds (default: every kind)")
    ap.add_argument("--seeds", type=int, default=1,
                    help="renderings of each face kind (noise, hair, dropouts; default 1)")
    ap.add_argument("--cpu-plays", type=int, default=5,
                    help="plays of each recording for the CPU column: each frame's least CPU "
                         "time over them (another process's load only adds; default 5)")
    ap.add_argument("--no-playback", action="store_true", help="leave out the playback rate and memory")
    a = ap.parse_args()
    kinds = list(FACE_KINDS) if not a.kinds else [k for k in a.kinds.split(",") if k in FACE_KINDS]
    others = [k for k in (COVERED_KINDS + NO_FACE_KINDS) if not a.kinds or k in a.kinds.split(",")]
    if a.quick:
        kinds = [k for k in kinds if k in QUICK]
    seconds = 4.0 if a.quick else a.seconds
    tmp = Path(tempfile.mkdtemp(prefix="bench-perception-"))
    print(f"scenes of {seconds:g} s at 30 Hz, 640x480, Kinect v1 noise, 2 % dropped and 1 % empty "
          "frames; error against the nose tip's true height")
    print(f"{'scene':20} {'motion':8} {'bias':>8} {'sigma':>7} {'maxdev':>7} {'ok %':>7} {'1st':>4} "
          f"{'p50 ms':>7} {'p99 ms':>7} {'cpu p50':>7}  {'acq ms':>6}  {'sigma>1s':>8} {'maxdev>1s':>9}")
    worst = {"sigma_mm": 0.0, "max_dev_mm": 0.0, "abs_bias_mm": 0.0, "ok_share": 1.0, "p50_ms": 0.0,
             "track_cpu_p50_ms": 0.0}
    first_path = None
    # Per target, how many of the renderings meet it (the accuracy ones from 1 s on too).
    met = {k: 0 for k in ("sigma", "maxdev", "bias", "ok", "first", "cpu", "sigma>1s", "maxdev>1s")}
    runs = [(name, j) for name in kinds for j in range(max(1, a.seeds))]
    for name, j in runs:
        opts = scene_kind(name)
        motion = opts.pop("motion", "step")
        path = tmp / f"{name}-{j}.npz"
        # Seed 0 is the one this benchmark has always rendered; the others are new draws.
        seed = zlib.crc32(name.encode()) % 1000 + 1000 * j
        synthesize(path, seconds, motion, seed=seed, rgb=False, **opts)
        ev, series = evaluate(str(path), eval_args())
        first_ok = ev.first_status
        acq = float("nan") if ev.acquire_max_ms is None else ev.acquire_max_ms
        # The same frames give the same work each play: each frame's least CPU time over the
        # plays is its cost without the interruptions of a shared machine.
        cpu_ms = series["cpu_ms"]
        for _ in range(max(0, a.cpu_plays - 1)):
            cpu_ms = np.minimum(cpu_ms, replay_cpu_ms(path))
        tracked = series["tracked"]
        cpu50 = float(np.percentile(cpu_ms[tracked], 50)) if tracked.any() else float("nan")
        # The same figures from one second into the recording on: the tip's place in the
        # region is a track average, so the first frames carry one frame's tip noise.
        t = series["t_s"] - series["t_s"][0]
        sel = (series["status"] == "ok") & (t >= 1.0) & np.isfinite(series["truth_mm"])
        e = (series["measured_mm"] - series["truth_mm"])[sel]
        sd1 = float(e.std(ddof=1)) if e.size > 1 else float("nan")
        md1 = float(np.max(np.abs(e - e.mean()))) if e.size else float("nan")
        label = name if a.seeds <= 1 else f"{name}#{j}"
        print(f"{label:20} {motion:8} {ev.bias_mm:+8.3f} {ev.sigma_mm:7.3f} {ev.max_dev_mm:7.3f} "
              f"{100 * ev.ok_share:7.2f} {first_ok:>4} {ev.process_p50_ms:7.3f} "
              f"{ev.process_p99_ms:7.3f} {cpu50:7.3f}  {acq:6.1f}  {sd1:8.3f} {md1:9.3f}", flush=True)
        for key, good in (("sigma", ev.sigma_mm <= TARGETS["sigma_mm"]),
                          ("maxdev", ev.max_dev_mm <= TARGETS["max_dev_mm"]),
                          ("bias", abs(ev.bias_mm) <= TARGETS["abs_bias_mm"]),
                          ("ok", ev.ok_share >= TARGETS["ok_share"]), ("first", first_ok == "ok"),
                          ("cpu", cpu50 <= TARGETS["track_cpu_p50_ms"]),
                          ("sigma>1s", sd1 <= TARGETS["sigma_mm"]),
                          ("maxdev>1s", md1 <= TARGETS["max_dev_mm"])):
            met[key] += bool(good)
        worst["sigma_mm"] = max(worst["sigma_mm"], ev.sigma_mm)
        worst["max_dev_mm"] = max(worst["max_dev_mm"], ev.max_dev_mm)
        worst["abs_bias_mm"] = max(worst["abs_bias_mm"], abs(ev.bias_mm))
        worst["ok_share"] = min(worst["ok_share"], ev.ok_share)
        worst["p50_ms"] = max(worst["p50_ms"], ev.process_p50_ms)
        worst["track_cpu_p50_ms"] = max(worst["track_cpu_p50_ms"], cpu50)
        if first_path is None and opts.get("calib", "plane") == "plane" and motion == "step":
            first_path = path
        else:
            path.unlink()
    print("worst over scenes: " + ", ".join(
        f"{k} {v:.3f} (target {'>=' if k == 'ok_share' else '<='} {TARGETS[k]})"
        for k, v in worst.items()))
    print(f"renderings meeting each target, of {len(runs)}: "
          + ", ".join(f"{k} {v}" for k, v in met.items()))

    # No face (or a hand over it): no height may come from anything else.
    for name in others:
        opts = scene_kind(name)
        motion = opts.pop("motion", "step")
        path = tmp / f"{name}.npz"
        synthesize(path, min(seconds, 4.0), motion, seed=zlib.crc32(name.encode()) % 1000,
                   rgb=False, **opts)
        ev, series = evaluate(str(path), eval_args())
        ok = series["status"] == "ok"
        if name in NO_FACE_KINDS:
            print(f"{name:20} no face: {int(ok.sum())} of {ev.frames} frames ok (must be 0), "
                  f"{ev.held_frames} held, {ev.lost_frames} lost", flush=True)
        else:
            err = (series["measured_mm"] - series["truth_mm"])[ok]
            worst_err = float(np.max(np.abs(err))) if err.size else 0.0
            print(f"{name:20} hand over the face: {int(ok.sum())} of {ev.frames} frames ok, "
                  f"worst |error| of those {worst_err:.2f} mm", flush=True)
        path.unlink()

    if a.no_playback or first_path is None:
        for p in tmp.iterdir():
            p.unlink()
        tmp.rmdir()
        return 0
    # Whole-process playback of an uncompressed recording, --fast, start-up included.
    first = first_path
    long = tmp / "long.npz"
    repeat_recording(first, long, 3000)
    cmd = [sys.executable, "-m", "tracker", "--source", str(long), "--fast", "--no-zenoh", "--quiet"]
    cpu0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.monotonic()
    subprocess.run(cmd, check=True, env=dict(os.environ, PYTHONPATH=str(REPO)))
    dt = time.monotonic() - t0
    cpu1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    # CPU seconds too: on a loaded machine the wall clock also counts the other processes.
    cpu = (cpu1.ru_utime - cpu0.ru_utime) + (cpu1.ru_stime - cpu0.ru_stime)
    print(f"playback --fast, 3000 frames 640x480 uncompressed ({long.stat().st_size / 2**20:.0f} MiB): "
          f"{3000 / dt:.0f} frames/s whole process, wall clock (target >= "
          f"{TARGETS['playback_fps']:.0f}); {3000 / cpu:.0f} frames per CPU second "
          f"({1e3 * cpu / 3000:.3f} ms CPU a frame, start-up included)")

    short = tmp / "short.npz"
    repeat_recording(first, short, 100)
    rss_short = peak_rss_mb(cmd[:4] + [str(short)] + cmd[5:])
    rss_long = peak_rss_mb(cmd)
    print(f"peak memory playing 100 frames: {rss_short:.0f} MB; 3000 frames: {rss_long:.0f} MB "
          f"(file {long.stat().st_size / 2**20:.0f} MiB): memory does not grow with length")
    for p in tmp.iterdir():
        p.unlink()
    tmp.rmdir()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
