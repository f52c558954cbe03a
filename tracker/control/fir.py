"""The paper's 20-tap FIR low-pass on the height stream, holding the previous value on a gap."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import signal

from .params import FirParams


def design_taps(taps: int = 20, cutoff_hz: float = 2.0, sample_rate_hz: float = 30.0) -> np.ndarray:
    """Linear-phase low-pass taps, shape (taps,), summing to 1 (unity DC gain).

    Hamming window (scipy.signal.firwin's default); group delay (taps - 1) / 2 samples.
    """
    h = signal.firwin(taps, cutoff_hz, fs=sample_rate_hz)
    return h / h.sum()


@dataclass
class FirState:
    """The filter's memory: the last `taps` inputs, newest last, and the last good height."""

    window_mm: np.ndarray
    last_mm: float | None = None


class HeightFir:
    """Filters one height per frame; a missing reading (None, NaN) repeats the previous input.

    The pure part is `update(state, height_mm) -> (state, filtered_mm)`; the object just keeps
    the state. Until the first good height there is no output (None). The window is primed with
    the first good height, so the output starts there instead of ramping up from zero.
    """

    def __init__(self, params: FirParams | None = None, taps: np.ndarray | None = None):
        if taps is None:
            p = params or FirParams(20, 30.0, 2.0)
            taps = design_taps(p.taps, p.cutoff_hz, p.sample_rate_hz)
        self.taps = np.asarray(taps, dtype=float)
        self.state = self.initial_state()
        # the rate the taps were designed for, Hz (the supervisor checks the stream against it)
        self.sample_rate_hz = float(params.sample_rate_hz) if params is not None else 30.0

    @property
    def group_delay_samples(self) -> float:
        return (len(self.taps) - 1) / 2.0

    def initial_state(self) -> FirState:
        return FirState(np.zeros(len(self.taps)), None)

    def reset(self) -> None:
        self.state = self.initial_state()

    def update(self, state: FirState, height_mm: float | None) -> tuple[FirState, float | None]:
        good = height_mm is not None and math.isfinite(height_mm)
        if not good:
            if state.last_mm is None:
                return state, None
            height_mm = state.last_mm  # the paper's Fig. 3: hold the previous reading
        if state.last_mm is None:
            window = np.full(len(self.taps), float(height_mm))
        else:
            window = np.roll(state.window_mm, -1)
            window[-1] = height_mm
        # taps are symmetric, so the convolution order does not matter
        return FirState(window, float(height_mm)), float(self.taps @ window)

    @property
    def output_mm(self) -> float | None:
        """The current filtered height, mm (None before the first good height)."""
        if self.state.last_mm is None:
            return None
        return float(self.taps @ self.state.window_mm)

    def step(self, height_mm: float | None) -> float | None:
        """Feed one frame's height (mm, or None/NaN when missing); the filtered height, mm."""
        self.state, out = self.update(self.state, height_mm)
        return out


class ResampledFir:
    """The FIR on its design rate's time grid, fed by readings at whatever rate they come.

    Each reading (capture time t_s, s) lands in the grid slot round((t_s - t0) * fs). Slots it
    skipped repeat the previous input (zero-order hold, as for a missing reading); a second
    reading in the same slot replaces the first. So the filter's cut-off and its lag, which
    the tuned law models, stay those of the design rate when the tracker runs slower or
    jitters. At the design rate every reading is one slot: the plain FIR, sample for sample.
    """

    def __init__(self, params: FirParams | None = None, taps: np.ndarray | None = None):
        self.fir = HeightFir(params, taps)
        self.sample_rate_hz = self.fir.sample_rate_hz
        self.taps = self.fir.taps
        self._t0: float | None = None
        self._slot: int | None = None
        self.restarts = 0   # streams whose capture times went back (`step_at`)

    @property
    def group_delay_samples(self) -> float:
        return self.fir.group_delay_samples

    @property
    def output_mm(self) -> float | None:
        return self.fir.output_mm

    def reset(self) -> None:
        self.fir.reset()
        self._t0 = self._slot = None

    def step_at(self, height_mm: float | None, t_s: float) -> float | None:
        """Feed the reading captured at t_s (mm, or None/NaN when missing); the filtered height."""
        if self._t0 is None:
            self._t0, self._slot = t_s, 0
            return self.fir.step(height_mm)
        slot = int(round((t_s - self._t0) * self.sample_rate_hz))
        if slot < self._slot - 1:
            # Capture times went back by more than a jitter: a new stream (a restarted
            # tracker counts a device's clock from near 0). The grid is taken up again at the
            # next slot, so the filter goes on from its window; on the old grid every reading
            # of the new stream only overwrote the last tap and the output froze while the
            # head moved.
            self.restarts += 1
            self._t0 = t_s - (self._slot + 1) / self.sample_rate_hz
            slot = self._slot + 1
        n = slot - self._slot
        if n <= 0:
            st = self.fir.state
            good = height_mm is not None and math.isfinite(height_mm)
            if good and st.last_mm is not None:   # the same slot again: the newer reading wins
                window = st.window_mm.copy()
                window[-1] = height_mm
                self.fir.state = FirState(window, float(height_mm))
            return self.fir.output_mm
        self._slot = slot
        for _ in range(min(n, len(self.taps)) - 1):
            self.fir.step(None)                  # hold over the skipped slots
        return self.fir.step(height_mm)
