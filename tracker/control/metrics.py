"""Step-response figures of a height trace: rise, 2 % settling, overshoot, steady error (one implementation for the loop, the benchmarks and the design report)."""

from __future__ import annotations

import math

import numpy as np


def step_response_metrics(t_s: np.ndarray, y_mm: np.ndarray, t_step_s: float, start_mm: float,
                          target_mm: float, band_mm: float = 0.5, after_s: float = 15.0) -> dict:
    """Figures of y (mm) over t (s) for a step from start_mm to target_mm at t_step_s.

    Times from the step, s: `rise_s` (10-90 %), `settling_s` (the last time outside 2 % of the
    step, nan if never settled); `overshoot_mm` and `overshoot_percent` of the step;
    `settling_to_final_s` (the same 2 % band about the trace's own final value, the mean of its
    last 10 s); `steady_deviation_mm` (mean of y - target over the last 10 s); `final_error_percent`
    ((target - y_end) / step); `max_dev_after_mm` (worst |y - target| from after_s past the
    step) and `in_band_after` (whether that stays within band_mm).
    """
    t = np.asarray(t_s, dtype=float)
    y = np.asarray(y_mm, dtype=float)
    sel = t >= t_step_s
    t, y = t[sel] - t_step_s, y[sel]
    span = target_mm - start_mm
    if t.size == 0 or span == 0:
        raise ValueError("no samples after the step, or a step of zero")
    frac = (y - start_mm) / span

    def first(cond: np.ndarray) -> float:
        idx = np.flatnonzero(cond)
        return float(t[idx[0]]) if idx.size else math.nan

    outside = np.flatnonzero(np.abs(y - target_mm) > 0.02 * abs(span))
    settle = float(t[outside[-1] + 1]) if outside.size and outside[-1] + 1 < t.size else (
        0.0 if not outside.size else math.nan)
    overshoot = float(max(0.0, np.max((y - target_mm) * np.sign(span))))
    late = t >= after_s
    tail = t >= max(t[-1] - 10.0, 0.0)
    # the same 2 % band about where the trace ends up (its last 10 s): the dynamics alone,
    # apart from a steady offset (a measurement bias)
    final = float(np.mean(y[tail]))
    away = np.flatnonzero(np.abs(y - final) > 0.02 * abs(span))
    settle_final = float(t[away[-1] + 1]) if away.size and away[-1] + 1 < t.size else (
        0.0 if not away.size else math.nan)
    return {"rise_s": first(frac >= 0.9) - first(frac >= 0.1), "settling_s": settle,
            "settling_to_final_s": settle_final,
            "overshoot_mm": overshoot, "overshoot_percent": overshoot / abs(span) * 100,
            "steady_deviation_mm": float(np.mean(y[tail] - target_mm)),
            "final_error_percent": float((target_mm - y[-1]) / span * 100),
            "max_dev_after_mm": float(np.max(np.abs(y[late] - target_mm))) if late.any() else math.nan,
            "in_band_after": bool(late.any() and np.all(np.abs(y[late] - target_mm) <= band_mm))}
