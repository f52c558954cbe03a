"""Playback frames/s of a fakenect dump and a RealSense .db3, the sources' own cost per frame, and what the SDK's filters do."""

from __future__ import annotations

import argparse
import csv
import os
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

# Each playback runs in its own process (fakenect's state is per process), pinned to one core.
PLAY = """
    import os, sys, time
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    from tracker.sources import open_source
    spec = sys.argv[1]
    filters = tuple(sys.argv[2:])
    src = open_source(spec, rs_filters=filters)
    n, t0, c0 = 0, time.perf_counter(), time.process_time()
    try:
        for fr in src.frames():
            n += 1
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    finally:
        src.close()
    print(n, wall, cpu)
"""


def run_py(code: str, *args: str, timeout: float = 300) -> str:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(code), *args], env=env,
                          capture_output=True, text=True, timeout=timeout)
    if proc.returncode != 0:
        raise SystemExit(f"bench_sources: {args[0]}: {proc.stderr.strip()}")
    return proc.stdout.split("\n")[-2]


def play(spec: str, *filters: str, repeats: int = 3) -> tuple[int, float, float]:
    """(frames, best wall s, its CPU s) of playing `spec` to the end."""
    best = None
    for _ in range(repeats):
        n, wall, cpu = run_py(PLAY, spec, *filters).split()
        row = (int(n), float(wall), float(cpu))
        if best is None or row[1] < best[1]:
            best = row
    return best


def layer_cost_ms(depth: np.ndarray, n: int = 200) -> dict[str, float]:
    """The sources' own per-frame work on one core, ms: the copy out of the library's buffer
    with raw -> mm (fakenect) or z16 -> mm (RealSense), assembly and queue, without the
    library's own reading."""
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    from tracker.sources import freenect_raw as raw
    from tracker.sources.assembly import FrameAssembler, FrameQueue, StampClock
    from tracker.sources.realsense import z16_to_mm
    disparity = raw.mm_to_raw(depth)
    out = {}
    for name, convert in (("fakenect raw->mm + assembly", raw.raw_to_mm),
                          ("realsense z16->mm + assembly", lambda z: z16_to_mm(z, 0.001))):
        src = disparity if name.startswith("fakenect") else depth
        a = FrameAssembler(depth.shape[1], depth.shape[0], StampClock(60e6, 1 / 30))
        q = FrameQueue(4, lossless=False)
        t0 = time.process_time()            # CPU time: the shared machine's load does not count
        for i in range(n):
            f = a.depth(convert(src), i * 2_000_000, 0.0)      # convert() copies out of the buffer
            q.post(f)
        out[name] = (time.process_time() - t0) / n * 1e3
    return out


def heights_vs_truth(spec: str, calib: Path, truth: np.ndarray, *filters: str) -> tuple[float, float]:
    """Median and 95th percentile |height - truth| mm of `tracker --source spec` with these filters."""
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "h.csv"
        args = [sys.executable, "-m", "tracker", "--source", spec, "--fast", "--no-zenoh",
                "--quiet", "--csv", str(out), "--calib", str(calib)]
        for f in filters:
            args += ["--rs-filter", f]
        proc = subprocess.run(args, env=dict(os.environ, PYTHONPATH=str(REPO)),
                              capture_output=True, text=True, timeout=300)
        if proc.returncode != 0:
            raise SystemExit(f"bench_sources: {spec} {filters}: {proc.stderr.strip()}")
        with open(out) as fh:
            rows = list(csv.DictReader(fh))
    h = np.array([float(r["height_mm"]) if r["height_mm"] else np.nan for r in rows])
    err = np.abs(h - truth[:len(h)])
    err = err[np.isfinite(err)]
    return float(np.median(err)), float(np.percentile(err, 95))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seconds", type=float, default=4.0, help="scene length, s (default 4)")
    args = parser.parse_args()
    from tracker.calibration import Calibration, save_calib
    from tracker.recording import RecordingReader
    from tracker.sources.realsense import write_recording
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        env = dict(os.environ, PYTHONPATH=str(REPO))
        proc = subprocess.run([sys.executable, "-m", "tracker", "synth", "--out", str(tmp / "s.npz"),
                               "--seconds", str(args.seconds), "--fakenect", str(tmp / "dump"),
                               "--quiet", "--no-rgb", "--motion", "sine"],
                              env=env, capture_output=True, text=True, timeout=600)
        if proc.returncode != 0:
            raise SystemExit(proc.stderr)
        with RecordingReader(tmp / "s.npz") as rec:
            hd = rec.header
            frames = [(f.t_s, f.depth_mm) for f in rec.frames()]
        truth = hd.truth_height_mm
        write_recording(tmp / "s.db3", frames, hd.intrinsics)
        save_calib(tmp / "rig.toml", Calibration(hd.table_plane, "rig", hd.intrinsics),
                   hd.intrinsics, "rig")
        n_frames = len(frames)
        print(f"scene: {n_frames} frames 640x480 ({args.seconds:g} s, sine lift), one core")
        print(f"{'playback':<34}{'frames':>7}{'frames/s':>10}{'ms/frame':>10}{'CPU ms/frame':>14}")
        ref_med, ref_p95 = heights_vs_truth(str(tmp / "s.npz"), tmp / "rig.toml", truth)
        for label, spec in (("npz (reference)", str(tmp / "s.npz")),
                            ("fakenect dump (DUMP/INDEX.txt)", str(tmp / "dump" / "INDEX.txt")),
                            ("RealSense .db3", str(tmp / "s.db3"))):
            n, wall, cpu = play(spec)
            assert n == n_frames, (label, n, n_frames)
            print(f"{label:<34}{n:>7}{n / wall:>10.0f}{wall / n * 1e3:>10.2f}{cpu / n * 1e3:>14.2f}")
        print("source layer alone (copy, conversion, assembly, queue), CPU ms/frame:")
        for name, ms in layer_cost_ms(frames[len(frames) // 2][1]).items():
            print(f"  {name:<32}{ms:>8.3f}")
        print("RealSense SDK filters on the .db3:")
        print(f"  {'filters':<28}{'CPU ms/frame':>13}{'|h - truth| median':>20}{'p95 mm':>9}")
        print(f"  {'(the .npz itself)':<28}{'':>13}{ref_med:>20.3f}{ref_p95:>9.3f}")
        for filters in ((), ("spatial",), ("temporal",), ("hole-filling",),
                        ("spatial", "temporal", "hole-filling")):
            n, _, cpu = play(str(tmp / "s.db3"), *filters, repeats=2)
            med, p95 = heights_vs_truth(str(tmp / "s.db3"), tmp / "rig.toml", truth, *filters)
            print(f"  {'+'.join(filters) or 'none':<28}{cpu / n * 1e3:>13.2f}{med:>20.3f}{p95:>9.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
