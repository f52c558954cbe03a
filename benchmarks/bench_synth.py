"""Speed of the synthetic Kinect: ms per rendered frame (p50/p99), and recording write rate."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from tracker.synth import HeadPose, KinectRig, synthesize
from tracker.synth.motion import mix, six
from tracker.synth.scenes import SCENES

# The faces and scenes measured by default (--all: every kind in tracker.synth.scenes).
KINDS = ["supine", "scan", "param-large-nose", "scan-blanket-hand", "seated", "seated-near-hand",
         "six-scan"]


def bench_render(width: int, height: int, n: int, motion=mix, **rig_options) -> tuple[np.ndarray, float]:
    """Wall time per frame (n,) ms, and CPU time per frame ms (all threads: open3d uses two)."""
    rig = KinectRig(width=width, height=height, seed=0, **rig_options)
    rig.render(HeadPose())  # warm-up: first calls allocate
    times_ms = []
    cpu0 = time.process_time()
    for i in range(n):
        pose = motion(i / 30.0, n / 30.0)
        t0 = time.perf_counter()
        rig.render(pose)
        times_ms.append((time.perf_counter() - t0) * 1e3)
    return np.array(times_ms), (time.process_time() - cpu0) * 1e3 / n


MEMORY_PROBE = """
import resource, sys
from tracker.synth import synthesize
synthesize(sys.argv[1], float(sys.argv[2]), "mix", width=320, height=240)
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
"""


def peak_rss_mb(seconds: float, out: Path) -> float:
    """Peak resident memory, MiB, of a process that synthesizes `seconds` of 320x240 to `out`."""
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    res = subprocess.run([sys.executable, "-c", MEMORY_PROBE, str(out), str(seconds)], env=env,
                         capture_output=True, text=True, check=True)
    return float(res.stdout.strip())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=200, help="frames per configuration (default 200)")
    ap.add_argument("--all", action="store_true", help="every scene kind, not only the usual few")
    ap.add_argument("--kinds-only", action="store_true", help="only the per-kind render speeds")
    ap.add_argument("--memory", action="store_true",
                    help="also measure peak memory of synthesize for 5 s and 40 s recordings")
    args = ap.parse_args()
    print(f"load average before: {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores "
          "(wall times grow with other work on the machine)")
    for name in (SCENES if args.all else KINDS):
        opts = dict(SCENES[name])
        motion = six if opts.pop("motion", None) == "six" else mix
        opts.pop("calib", None)
        for w, h in ((640, 480), (320, 240)):
            t0 = time.perf_counter()
            ms, cpu_ms = bench_render(w, h, args.frames, motion, **opts)
            print(f"render kind {name:18s} {w}x{h}: p50 {np.percentile(ms, 50):5.1f} ms, p99 "
                  f"{np.percentile(ms, 99):5.1f} ms wall per frame; CPU {cpu_ms:5.1f} ms "
                  f"({time.perf_counter() - t0:.1f} s with the rig's construction)", flush=True)
    if args.kinds_only:
        return
    t0 = time.perf_counter()
    KinectRig()
    print(f"rig construction (head mesh, static scene cast): {(time.perf_counter() - t0) * 1e3:.0f} ms")
    t0 = time.perf_counter()
    KinectRig(face="scan")
    print(f"rig construction, scanned head (load, weld, subdivide, cut, hair; cached after): "
          f"{(time.perf_counter() - t0) * 1e3:.0f} ms")
    for (w, h), opts in [((640, 480), {}), ((640, 480), {"camera_height_mm": 1000.0, "tilt_deg": 5.0,
                                                         "distractor": True}), ((320, 240), {})]:
        ms, cpu_ms = bench_render(w, h, args.frames, **opts)
        label = f"{w}x{h} {opts or 'default (710 mm, no tilt)'}"
        print(f"render {label}: p50 {np.percentile(ms, 50):.1f} ms, p99 {np.percentile(ms, 99):.1f} ms, "
              f"min {ms.min():.1f} ms wall per frame (depth + noise + rgb + truth); "
              f"CPU {cpu_ms:.1f} ms per frame")
    with tempfile.TemporaryDirectory() as tmp:
        for compress in (False, True):
            out = Path(tmp) / "b.npz"
            t0 = time.perf_counter()
            synthesize(out, 5.0, "mix", compress=compress, drop_rate=0.0, zero_rate=0.0)
            dt = time.perf_counter() - t0
            print(f"synthesize 640x480 with rgb, compress={compress}: {150 / dt:.1f} frames/s, "
                  f"{out.stat().st_size / 150 / 1024:.0f} KiB per frame")
        if args.memory:
            for seconds in (5.0, 40.0):
                mb = peak_rss_mb(seconds, Path(tmp) / "m.npz")
                size = (Path(tmp) / "m.npz").stat().st_size / 2 ** 20
                print(f"synthesize {seconds:.0f} s of 320x240 with rgb ({size:.0f} MiB file): "
                      f"peak RSS {mb:.0f} MiB")


if __name__ == "__main__":
    main()
