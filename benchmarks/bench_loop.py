"""The closed loop two ways, side by side: `tracker loop` (virtual clock, one process) and the three real-time processes.

    python benchmarks/bench_loop.py [--seconds 60] [--seeds 2] [--size 320x240] [--no-processes]

Both take the paper's step from rest (245.1 mm) to 253.2 mm with the tuned controller, through
the synthetic Kinect and the real tracker; the set-point is the nose tip's height in both.
Prints rise (10-90 %), 2 % settling (to the set-point, and to the run's own final value: the
dynamics apart from a measurement bias), overshoot, steady deviation (mean over the last 10 s) and
the worst |error| from 15 s after the step, of the twin's TRUE height; for `tracker loop`
over several noise seeds and for the paper's law, and for `tracker --source sim` + `tracker
twin` + `tracker controller` on loopback (the step starts when the controller takes control).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

from tracker.control.camera import KinectMeasure  # noqa: E402
from tracker.control.laws import load_controller  # noqa: E402
from tracker.control.loop import simulate_loop  # noqa: E402
from tracker.control.metrics import step_response_metrics  # noqa: E402
from tracker.control.params import load_model  # noqa: E402
from tracker.control.plant import PlantTwin  # noqa: E402

START_MM, TARGET_MM, STEP_S = 245.1, 253.2, 5.0
HEADER = (f"{'run':34} {'rise s':>7} {'settle s':>8} {'to final':>8} {'over mm':>8} {'steady mm':>9} "
          f"{'|e|>15s':>8} {'x realtime':>10}")


def row(name: str, m: dict, speed: float) -> str:
    return (f"{name:34} {m['rise_s']:7.2f} {m['settling_s']:8.2f} {m['settling_to_final_s']:8.2f} "
            f"{m['overshoot_mm']:8.3f} "
            f"{m['steady_deviation_mm']:+9.3f} {m['max_dev_after_mm']:8.3f} {speed:10.1f}")


def virtual(name: str, seed: int, seconds: float, size: tuple[int, int]) -> tuple[dict, float]:
    model = load_model(None)
    measure = KinectMeasure(model.plant.rest_mm, seed=seed, width=size[0], height=size[1])
    t0 = time.monotonic()
    rows = list(simulate_loop(load_controller(name, model), PlantTwin.from_model(model),
                              measure, seconds + STEP_S, [(0.0, START_MM), (STEP_S, TARGET_MM)]))
    wall = time.monotonic() - t0
    m = step_response_metrics(np.array([r.t for r in rows]), np.array([r.true_height_mm for r in rows]),
                              STEP_S, START_MM, TARGET_MM)
    return m, (seconds + STEP_S) / wall


def processes(seconds: float) -> tuple[dict, float]:
    """The three processes for `seconds` after the controller takes control; metrics of the twin."""
    from soak import Monitor, Rig, open_monitor, wait_for
    out = Path(tempfile.mkdtemp(prefix="bench-loop-"))
    rig = Rig(out, TARGET_MM)
    mon = Monitor()
    sessions = ()
    try:
        for name in ("twin", "tracker", "controller"):
            rig.start(name)
        *sessions, subs = open_monitor(rig, mon)
        if not wait_for(lambda: mon.faults and any(f is None for _, f in mon.faults), 120):
            raise SystemExit(f"the controller never took control; logs in {out}")
        t_step = next(t for t, f in mon.faults if f is None)
        wait_for(lambda: False, max(0.0, t_step + seconds - time.monotonic()))
        for s in subs:
            s.undeclare()
    finally:
        rig.stop_all()
        for s in sessions:
            s.close()
    tw = np.array(mon.twin)
    m = step_response_metrics(tw[:, 0], tw[:, 1], t_step, START_MM, TARGET_MM)
    return m, 1.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="seconds after the step (default 60)")
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--size", default="320x240", help="tracker loop's image size (the sim source's: 320x240)")
    ap.add_argument("--no-processes", action="store_true", help="only tracker loop")
    a = ap.parse_args()
    size = tuple(int(v) for v in a.size.split("x"))
    print(f"step {START_MM} -> {TARGET_MM} mm, {a.seconds:g} s after the step; twin's true tip height")
    print(HEADER)
    for seed in range(a.seeds):
        m, speed = virtual("tuned", seed, a.seconds, size)
        print(row(f"tracker loop tuned {a.size} seed {seed}", m, speed), flush=True)
    if not a.no_processes:
        m, speed = processes(a.seconds)
        print(row("3 processes tuned (sim 320x240)", m, speed), flush=True)
    m, speed = virtual("paper", 0, a.seconds, size)
    print(row(f"tracker loop paper {a.size} seed 0", m, speed), flush=True)
    print("targets (tuned): |e| from 15 s after the step <= 0.5 mm, overshoot <= 0.4 mm")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
