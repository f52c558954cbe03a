"""The tip height filter's lag and noise: the paper's step, a sudden jump, a still head (`tracker.vision.smoothing`).

    python benchmarks/bench_smoothing.py [--noise-mm 0.1] [--runs 200]

Feeds the filter, frame by frame at 30 Hz, the region's displacement D of an 8.1 mm
smoothstep rise in 0.5 s, and of a sudden 5 mm jump, with white Kinect-like noise and
without, and prints: the lag (ms) at which the filtered rise crosses 10/50/90 % after the
true one, the largest |filtered - true| during and after the step, the frames until a jump
is followed within 0.1 mm, and the still head's sigma with the filter and without.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tracker.vision.smoothing import DisplacementFilter, SmoothingConfig  # noqa: E402

FPS = 30.0
STEP_MM, STEP_S = 8.1, 0.5


def smoothstep(t_s: np.ndarray) -> np.ndarray:
    x = np.clip(t_s / STEP_S, 0.0, 1.0)
    return STEP_MM * x * x * (3.0 - 2.0 * x)


def run(truth_mm: np.ndarray, noise_mm: float, rng, cfg: SmoothingConfig) -> np.ndarray:
    f = DisplacementFilter(cfg)
    meas = truth_mm + rng.normal(0.0, noise_mm, truth_mm.size) if noise_mm else truth_mm
    return np.array([f.update(float(m), 0.0)[0] for m in meas])


def crossing_s(t_s: np.ndarray, y: np.ndarray, level: float) -> float:
    i = int(np.argmax(y >= level))
    return float(np.interp(level, [y[i - 1], y[i]], [t_s[i - 1], t_s[i]]))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--noise-mm", type=float, default=0.1, help="white noise of D per frame")
    ap.add_argument("--runs", type=int, default=200)
    a = ap.parse_args()
    cfg = SmoothingConfig()
    rng = np.random.default_rng(1)
    t = np.arange(int(6 * FPS)) / FPS
    t0 = 3.0
    step = smoothstep(t - t0)
    print(f"{a.runs} runs of 6 s at {FPS:g} Hz, white noise {a.noise_mm} mm per frame; "
          f"order {cfg.order}, tracking index {cfg.tracking_index}, still model {cfg.still_index} "
          f"(stays {cfg.stay_probability})")
    for noise in (0.0, a.noise_mm):
        runs = 1 if noise == 0.0 else a.runs
        lags = {p: [] for p in (10, 50, 90)}
        during, after = [], []
        for _ in range(runs):
            y = run(step, noise, rng, cfg)
            for p in lags:
                lags[p].append(1e3 * (crossing_s(t, y, STEP_MM * p / 100) - crossing_s(t, step, STEP_MM * p / 100)))
            e = y - step
            sel = (t >= t0) & (t <= t0 + STEP_S + 0.5)
            during.append(np.abs(e[sel]).max())
            after.append(np.abs(e[t > t0 + STEP_S + 0.5]).max())
        print(f"step 8.1 mm in 0.5 s, noise {noise:.2f} mm: lag at 10/50/90 % "
              + "/".join(f"{np.mean(v):+.0f}" for v in lags.values())
              + f" ms; max |filtered - true| during the step (+0.5 s) {np.mean(during):.3f} mm "
              f"(worst run {np.max(during):.3f}), after it {np.mean(after):.3f} mm")
    jump = np.where(t >= t0, 5.0, 0.0)
    for noise in (0.0, a.noise_mm):
        runs = 1 if noise == 0.0 else a.runs
        frames, first = [], []
        for _ in range(runs):
            y = run(jump, noise, rng, cfg)
            e = np.abs(y - jump)[t >= t0]
            tol = 0.1 + 3 * noise
            first.append(e[0])
            frames.append(int(np.argmax(e <= tol)) if (e <= tol).any() else -1)
        print(f"jump 5 mm, noise {noise:.2f} mm: first frame's |filtered - true| {np.mean(first):.3f} "
              f"mm; frames until within {0.1 + 3 * noise:.2f} mm: {np.mean(frames):.2f} (lag "
              f"{1e3 * np.mean(frames) / FPS:.0f} ms)")
    alone = dataclasses.replace(cfg, still_index=0.0)
    still = np.zeros(int(10 * FPS))
    for label, c in (("", cfg), (" (the moving model alone)", alone)):
        sig_f = np.mean([run(still, a.noise_mm, rng, c)[int(FPS):].std() for _ in range(a.runs // 4)])
        print(f"still head, noise {a.noise_mm:.2f} mm: sigma after the first second {sig_f:.3f} mm "
              f"filtered{label} (x{sig_f / a.noise_mm:.2f})")
    # A head that never stops: the six-degree-of-freedom scenes' lift, 12 mm in a sine of 6.1 s.
    t10 = np.arange(int(10 * FPS)) / FPS
    sine = 12.0 * np.sin(2.0 * np.pi * t10 / 6.1)
    for label, c in (("", cfg), (" (the moving model alone)", alone)):
        rms = np.mean([np.sqrt(np.mean((run(sine, a.noise_mm, rng, c) - sine)[int(FPS):] ** 2))
                       for _ in range(a.runs // 4)])
        print(f"sine 12 mm, 6.1 s, noise {a.noise_mm:.2f} mm: rms error after the first second "
              f"{rms:.3f} mm{label}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
