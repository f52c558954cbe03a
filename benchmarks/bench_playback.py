"""Playback benchmark: whole-process `--fast` frames/s, start-up, where a frame's time goes, acquisition.

    python benchmarks/bench_playback.py [--frames 3000] [--runs 5] [--compare REPO]
                                        [--parts playback,startup,stages,acquisition] [--kinds all]

On a 640x480 uncompressed recording of FRAMES frames (a 4 s supine scene repeated), prints:

- the whole process `tracker --source FILE --fast --no-zenoh --quiet --csv OUT`, start-up
  included: frames/s on the wall clock and per CPU second (user + system, every thread),
  median and best of RUNS (issue 8's target: >= 1000 frames/s). With `--compare REPO` the
  same runs of another checkout (e.g. `git worktree add /tmp/main main`) interleave with
  these, and the two CSVs must be byte for byte the same;
- start-up to the first frame processed (`--max-frames 1`), wall and CPU, as this
  environment runs Python and with cached bytecode (what an installed package has), beside
  `python -c "import numpy"`;
- in one process (OpenBLAS on one thread, as the service runs): CPU and wall ms a frame of
  reading (CRC included), tracking and the reading -> CSV path, and the tracking's p50 / p99
  (target p50 <= 0.5 ms);
- the whole-frame acquisition (the face search, `detect_faces`) on the first frames of
  several scene kinds: CPU and wall ms, median and max (target <= 20 ms).

The machine's load is printed too: on a shared machine the wall clock counts other work.
"""

from __future__ import annotations

import argparse
import filecmp
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import zlib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
# The in-process stages run as `tracker --source` runs them (tracker/cli.py): OpenBLAS on one
# thread, set before numpy loads. The processes timed get the caller's own environment.
_CALLER_OPENBLAS = os.environ.get("OPENBLAS_NUM_THREADS")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

TARGET_FPS = 1000.0
TARGET_ACQ_MS = 20.0
TARGET_P50_MS = 0.5
ACQ_KINDS = ("supine", "supine-far-tilted", "scan", "scan-blanket-hand", "seated",
             "shoulders-alone", "flexion", "param-turned")


def make_recording(path: Path, n_frames: int, kind: str = "supine") -> None:
    """`n_frames` of a 4 s scene, repeated (rendering thousands of frames is slow)."""
    from tracker.synth.scenes import scene_kind
    from tracker.synth.writer import repeat_recording, synthesize

    opts = scene_kind(kind)
    motion = opts.pop("motion", "step")
    short = path.with_name(f"{kind}-4s.npz")
    synthesize(short, 4.0, motion, seed=zlib.crc32(kind.encode()) % 1000, rgb=False, **opts)
    repeat_recording(short, path, n_frames)
    short.unlink()


def child_env(repo: Path, bytecode: bool = False) -> dict:
    env = dict(os.environ, PYTHONPATH=str(repo))
    if _CALLER_OPENBLAS is None:
        env.pop("OPENBLAS_NUM_THREADS", None)   # each checkout's own choice
    if bytecode:
        env.pop("PYTHONDONTWRITEBYTECODE", None)
    return env


def timed(cmd: list[str], env: dict) -> tuple[float, float]:
    """(wall s, CPU s of the child: user + system, all its threads)."""
    c0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.monotonic()
    subprocess.run(cmd, check=True, env=env, stdout=subprocess.DEVNULL)
    wall = time.monotonic() - t0
    c1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (c1.ru_utime - c0.ru_utime) + (c1.ru_stime - c0.ru_stime)


def playback(repos: list[Path], rec: Path, n_frames: int, runs: int, tmp: Path,
             bytecode: bool) -> dict[Path, list[tuple[float, float]]]:
    out: dict[Path, list[tuple[float, float]]] = {r: [] for r in repos}
    for i in range(runs):
        for j, repo in enumerate(repos):
            csv = tmp / f"heights-{j}.csv"
            cmd = [sys.executable, "-m", "tracker", "--source", str(rec), "--fast", "--no-zenoh",
                   "--quiet", "--csv", str(csv)]
            out[repo].append(timed(cmd, child_env(repo, bytecode)))
    return out


def fps_line(name: str, n: int, times: list[tuple[float, float]]) -> str:
    walls = [w for w, _ in times]
    cpus = [c for _, c in times]
    return (f"{name}: {n / statistics.median(walls):6.0f} frames/s wall (best {n / min(walls):.0f}), "
            f"{n / statistics.median(cpus):6.0f} frames per CPU second (best {n / min(cpus):.0f}); "
            f"median {statistics.median(walls):.2f} s wall, {statistics.median(cpus):.2f} s CPU")


def startup(repo: Path, rec: Path, runs: int) -> None:
    first = [sys.executable, "-m", "tracker", "--source", str(rec), "--fast", "--no-zenoh",
             "--quiet", "--max-frames", "1"]
    numpy_only = [sys.executable, "-c", "import numpy"]
    subprocess.run(first, check=True, env=child_env(repo, True))   # writes the bytecode cache
    for label, cmd, env in (("python -c 'import numpy'", numpy_only, child_env(repo)),
                            ("first frame, as run here", first, child_env(repo)),
                            ("first frame, cached bytecode", first, child_env(repo, True))):
        t = [timed(cmd, env) for _ in range(runs)]
        print(f"  start-up {label:30}: {1e3 * statistics.median(w for w, _ in t):5.0f} ms wall, "
              f"{1e3 * statistics.median(c for _, c in t):5.0f} ms CPU (median of {runs})")


def stages(rec: Path, csv: Path) -> None:
    """CPU and wall per frame of each stage of the service's frame loop, in this process."""
    from contextlib import ExitStack

    import numpy as np

    from tracker import service
    from tracker.cli import ArgumentParser
    from tracker.recording import RecordingReader
    from tracker.sources import open_source

    n = 0
    c0, t0 = time.process_time(), time.perf_counter()
    with RecordingReader(rec) as r:
        for _ in r.frames():
            n += 1
    read_cpu, read_wall = time.process_time() - c0, time.perf_counter() - t0

    p = ArgumentParser()
    service.add_arguments(p)
    args = p.parse_args(["--source", str(rec), "--fast", "--no-zenoh", "--quiet", "--csv", str(csv)])
    track_ms, sink_ms = [], []
    track_cpu = sink_cpu = 0.0
    with ExitStack() as stack:
        source = stack.enter_context(open_source(args.source))
        tracker, frames = service.open_tracker(args, source, iter(source.frames()))
        sinks = service.open_sinks(args, stack, False)
        for frame in frames:
            c0, t0 = time.process_time(), time.perf_counter()
            m = tracker.process(frame)
            c1, t1 = time.process_time(), time.perf_counter()
            reading = service.to_reading(m)
            for sink in sinks:
                sink.publish(reading)
            c2, t2 = time.process_time(), time.perf_counter()
            track_ms.append(1e3 * (t1 - t0))
            sink_ms.append(1e3 * (t2 - t1))
            track_cpu += c1 - c0
            sink_cpu += c2 - c1
    track = np.array(track_ms)
    print(f"  reading (CRC included)       : {1e3 * read_cpu / n:.3f} ms CPU, {1e3 * read_wall / n:.3f} "
          "ms wall a frame")
    print(f"  tracking                     : {1e3 * track_cpu / n:.3f} ms CPU, {track.mean():.3f} ms "
          f"wall a frame; p50 {np.percentile(track, 50):.3f} ms, p99 {np.percentile(track, 99):.3f} "
          f"ms wall (target p50 <= {TARGET_P50_MS})")
    print(f"  reading -> CSV row           : {1e3 * sink_cpu / n:.4f} ms CPU, {np.mean(sink_ms):.4f} "
          "ms wall a frame")


def acquisition(tmp: Path, kinds: list[str], frames: int = 5, reps: int = 3) -> None:
    from tracker import service
    from tracker.cli import ArgumentParser
    from tracker.sources import open_source
    from tracker.synth.scenes import scene_kind
    from tracker.synth.writer import synthesize
    from tracker.vision.face import detect_faces

    worst_cpu = worst_wall = 0.0
    for kind in kinds:
        opts = scene_kind(kind)
        motion = opts.pop("motion", "step")
        path = tmp / f"acq-{kind}.npz"
        synthesize(path, frames / 30.0 + 0.05, motion, seed=zlib.crc32(kind.encode()) % 1000,
                   rgb=False, **opts)
        p = ArgumentParser()
        service.add_arguments(p)
        args = p.parse_args(["--source", str(path), "--fast", "--no-zenoh", "--quiet"])
        with open_source(str(path)) as src:
            tracker, it = service.open_tracker(args, src, iter(src.frames()))
            depths = [f.depth_mm for _, f in zip(range(frames), it)]
        cpu, wall, cands = [], [], 0
        for _ in range(reps):
            for d in depths:
                c0, t0 = time.process_time(), time.perf_counter()
                got = detect_faces(d, tracker.k, tracker.cfg.face, None)
                cpu.append(1e3 * (time.process_time() - c0))
                wall.append(1e3 * (time.perf_counter() - t0))
                cands = max(cands, len(got))
        worst_cpu, worst_wall = max(worst_cpu, max(cpu)), max(worst_wall, max(wall))
        print(f"  {kind:20} up to {cands} candidates: CPU median {statistics.median(cpu):5.1f} max "
              f"{max(cpu):5.1f} ms; wall median {statistics.median(wall):5.1f} max {max(wall):5.1f} ms",
              flush=True)
        path.unlink()
    print(f"  slowest acquisition {worst_cpu:.1f} ms CPU, {worst_wall:.1f} ms wall "
          f"(target <= {TARGET_ACQ_MS:.0f} ms)")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=3000)
    ap.add_argument("--runs", type=int, default=5, help="whole-process runs (default 5)")
    ap.add_argument("--compare", type=Path, metavar="REPO",
                    help="another checkout: its runs interleave, its CSV must be the same bytes")
    ap.add_argument("--recording", type=Path, help="play this recording instead of making one")
    ap.add_argument("--kinds", default=",".join(ACQ_KINDS),
                    help="scene kinds for the acquisition, or 'all' (default: %(default)s)")
    ap.add_argument("--parts", default="playback,startup,stages,acquisition",
                    help="which parts to run (default: %(default)s)")
    a = ap.parse_args()
    parts = set(filter(None, a.parts.split(",")))
    if a.kinds == "all":
        from tracker.synth.scenes import SCENES
        a.kinds = ",".join(SCENES)
    tmp = Path(tempfile.mkdtemp(prefix="bench-playback-"))
    try:
        rec = a.recording
        if parts & {"playback", "startup", "stages"} and rec is None:
            rec = tmp / "long.npz"
            make_recording(rec, a.frames)
        n = a.frames
        if parts & {"playback", "startup", "stages"} and a.recording is not None:
            from tracker.recording import RecordingReader
            with RecordingReader(rec) as r:
                n = r.header.n_frames
        print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
        repos = [REPO] + ([a.compare.resolve()] if a.compare else [])
        if parts & {"playback", "startup", "stages"}:
            print(f"{n} frames 640x480 uncompressed ({rec.stat().st_size / 2**20:.0f} MiB)")
        for bytecode in ((False, True) if "playback" in parts else ()):
            times = playback(repos, rec, n, a.runs, tmp, bytecode)
            how = "cached bytecode" if bytecode else "as run here"
            for repo in repos:
                name = "this checkout" if repo == REPO else str(repo)
                print(fps_line(f"--fast playback, whole process, {how}, {name}", n, times[repo]),
                      flush=True)
            if a.compare:
                same = filecmp.cmp(tmp / "heights-0.csv", tmp / "heights-1.csv", shallow=False)
                print(f"  CSV of this checkout and of {a.compare}: "
                      + ("byte for byte the same" if same else "DIFFERENT"))
                if not same:
                    return 1
        if "playback" in parts:
            print(f"  (target >= {TARGET_FPS:.0f} frames/s, wall clock, start-up included; load "
                  f"average now {os.getloadavg()[0]:.1f})")
        if "startup" in parts:
            startup(REPO, rec, a.runs)
        if "stages" in parts:
            stages(rec, tmp / "stages.csv")
        if "acquisition" in parts:
            acquisition(tmp, [k for k in a.kinds.split(",") if k])
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
