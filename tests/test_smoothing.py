"""The tip height's filter (`tracker.vision.smoothing`): quieter on a still head, a step followed, a jump passed at once."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from tracker.vision.smoothing import DisplacementFilter, KalmanChannel, SmoothingConfig

from .util import run_cli, write_kind_recording, write_rig_recording

FPS = 30.0


def _smoothstep_mm(t_s: np.ndarray, t0_s: float = 2.0) -> np.ndarray:
    """The paper's step: 8.1 mm in 0.5 s (a smoothstep), from t0_s."""
    x = np.clip((t_s - t0_s) / 0.5, 0.0, 1.0)
    return 8.1 * x * x * (3.0 - 2.0 * x)


def _filtered(values, cfg: SmoothingConfig | None = None) -> np.ndarray:
    f = DisplacementFilter(cfg)
    return np.array([f.update(float(v), 0.0)[0] for v in values])


def test_white_noise_on_a_still_head_is_reduced():
    rng = np.random.default_rng(4)
    raw = rng.normal(0.0, 0.15, 600)
    out = _filtered(raw)
    # From the second second: the filter's own start (wide, nearly unfiltered) left out.
    assert out[30:].std() < 0.75 * raw[30:].std(), (out[30:].std(), raw[30:].std())


def test_a_still_head_is_averaged_long_and_a_moving_one_is_not_held_back():
    """The still model beside the moving one: white noise on a still head falls to under 0.4
    of itself (the moving model alone: 0.70), while on the six-degree-of-freedom scenes'
    lift (12 mm, a sine of 6.1 s) the error is within 10 % of the moving model's alone."""
    rng = np.random.default_rng(8)
    raw = rng.normal(0.0, 0.15, 600)
    assert _filtered(raw)[30:].std() < 0.4 * raw[30:].std()
    alone = SmoothingConfig(still_index=0.0)
    assert _filtered(raw, alone)[30:].std() > 0.6 * raw[30:].std()   # what the still model adds
    t = np.arange(600) / FPS
    truth = 12.0 * np.sin(2.0 * np.pi * t / 6.1)
    meas = truth + rng.normal(0.0, 0.15, t.size)
    rms = [float(np.sqrt(np.mean((_filtered(meas, cfg) - truth)[30:] ** 2)))
           for cfg in (SmoothingConfig(), alone)]
    assert rms[0] <= 1.1 * rms[1], rms


def test_the_step_is_followed_within_a_frame():
    """Noise-free, the filtered step crosses half-way within 10 ms of the step itself (less
    than a third of a frame) and stays within 0.1 mm of it; with 0.1 mm of noise per frame its
    largest deviation during the step is no larger than the noise's own."""
    t = np.arange(int(4 * FPS)) / FPS
    truth = _smoothstep_mm(t)
    out = _filtered(truth)
    half = 8.1 / 2
    t_truth = np.interp(half, truth[55:75], t[55:75])
    t_out = np.interp(half, out[55:75], t[55:75])
    assert abs(t_out - t_truth) < 0.010, (t_out, t_truth)
    assert np.abs(out - truth).max() < 0.1, np.abs(out - truth).max()
    rng = np.random.default_rng(5)
    worst_f, worst_raw = [], []
    for _ in range(40):
        noise = rng.normal(0.0, 0.1, t.size)
        e = _filtered(truth + noise) - truth
        during = (t >= 2.0) & (t <= 3.0)
        worst_f.append(np.abs(e[during]).max())
        worst_raw.append(np.abs(noise[during]).max())
    assert np.mean(worst_f) <= np.mean(worst_raw), (np.mean(worst_f), np.mean(worst_raw))


@pytest.mark.parametrize("jump_mm", [5.0, -5.0, 30.0])
def test_a_jump_is_passed_at_once(jump_mm):
    rng = np.random.default_rng(6)
    raw = rng.normal(0.0, 0.1, 120)
    raw[60:] += jump_mm
    f = DisplacementFilter()
    out = np.array([f.update(float(v), 2.0 * float(v))[0] for v in raw])
    # The first frame after the jump is this frame's own value, not a blend with the past.
    assert out[60] == raw[60]
    assert f.h.jumps == 1
    assert abs(f.z.x[0] - 2.0 * raw[-1]) < 1.0   # the depth channel restarted with it


def _heights(path, smooth: bool) -> np.ndarray:
    from tracker.sources.npz import NpzSource
    from tracker.calibration import resolve
    from tracker.vision.nose import TipHeightConfig
    from tracker.vision.pipeline import HeightTracker, TrackerConfig
    with NpzSource(str(path)) as src:
        calib = resolve(None, src.table_plane, src.camera_height_mm)
        tr = HeightTracker(src.intrinsics, calib,
                           TrackerConfig(tip=TipHeightConfig(smooth=smooth)))
        out = [tr.process(f) for f in src.frames()]
    return np.array([np.nan if m.status != "ok" else m.height_mm for m in out])


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_still_seated_head_reads_quieter_than_with_the_filter_off(tmp_path):
    """Real rendered Kinect frames (the scanned head, seated, 0.85 m): the same frames with
    the filter and without; from the second second on (the tip's place is learnt over the
    first)."""
    path = write_kind_recording(tmp_path / "still.npz", "seated", seconds=4.0, width=640,
                                height=480, motion="still", rgb=False, drop_rate=0.0,
                                zero_rate=0.0)
    on, off = _heights(path, True), _heights(path, False)
    assert np.isfinite(on).all() and np.isfinite(off).all()
    assert on[:1] == pytest.approx(off[:1])   # the first frame is the same
    s_on, s_off = np.std(on[30:]), np.std(off[30:])
    assert s_on < 0.85 * s_off, (s_on, s_off)


@pytest.mark.timeout(120)
def test_a_sudden_5_mm_lift_is_published_at_once_from_the_cli(tmp_path):
    """From the CLI: the head rises 5 mm from one frame to the next; the first frame after
    reads the new height (within the noise), not a filtered blend."""
    rec = write_rig_recording(tmp_path / "jump.npz", 60, lift_mm=lambda i: 5.0 if i >= 30 else 0.0,
                              rgb=False, seed=2)
    proc = run_cli("--source", str(rec), "--fast", "--no-zenoh", "--quiet", "--csv", "h.csv",
                   cwd=tmp_path, timeout=100)
    assert proc.returncode == 0, proc.stderr
    with open(tmp_path / "h.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert all(r["status"] == "ok" for r in rows), [r["status"] for r in rows]
    h = np.array([float(r["height_mm"]) for r in rows])
    before, after = np.median(h[15:30]), np.median(h[40:])
    assert after - before == pytest.approx(5.0, abs=0.5)
    assert abs(h[30] - after) < 0.5, (h[28:34], before, after)
