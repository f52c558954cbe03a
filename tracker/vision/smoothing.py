"""A causal filter on the tip height's region displacement: quieter on a still head, a move
followed within a frame or two, a jump passed at once."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class SmoothingConfig:
    """A Kalman filter per frame (not per second: the tracker sees no timestamps) on the
    region's displacement `D`, mm, with a motion model of polynomial `order` (2: constant
    velocity, 3: constant acceleration) driven by white noise in its highest derivative.

    The measurement noise is learnt from the frames themselves (their second differences,
    which a steady motion does not move), so that a noisier scene (a far camera, a smaller
    face) is smoothed as much, relative to its noise, as a quiet one."""

    order: int = 3
    # The highest derivative's noise relative to the measurement's, per frame (the filter's
    # tracking index): smaller is quieter and slower.
    tracking_index: float = 0.05
    # A step this many sigmas of the predicted innovation off the prediction is a manoeuvre
    # (the paper's 8.1 mm step in 0.5 s): the prediction's uncertainty is widened by
    # `manoeuvre_index` (relative to the noise) for this frame, so the filter follows within
    # a frame or two.
    manoeuvre_sigmas: float = 2.5
    manoeuvre_index: float = 3.0
    # ... and beyond this many sigmas (and at least `jump_min_mm`) it is a jump: passed on
    # unfiltered at once, the filter started again there.
    jump_sigmas: float = 8.0
    jump_min_mm: float = 1.0
    noise_prior_mm: float = 0.15      # the measurement noise before the frames have said
    noise_prior_frames: int = 5       # ... weighted as this many frames
    noise_frames: int = 30            # the noise is learnt over about this many frames
    # A second model, of a still head, beside the moving one (an interacting multiple-model
    # filter, `StillOrMovingChannel`): a head that lies still is averaged over many frames
    # (its position's noise relative to the measurement's, per frame: smaller is quieter),
    # and a move hands over to the moving model within a frame or two. A still head is what
    # a patient mostly is, and the moving model alone, whose acceleration must stay free to
    # follow the paper's step, averages over few frames and is thrown off by its own
    # manoeuvre alarms (white noise: sigma x0.70; with the still model x0.24). 0: the moving
    # model alone.
    still_index: float = 0.005
    # The chance, per frame, that the head stays in the model it is in (still or moving).
    stay_probability: float = 0.98
    # The chance that the head is still when the filter starts.
    still_at_start: float = 0.1


class KalmanChannel:
    """One displacement channel (mm) through the polynomial Kalman filter of `SmoothingConfig`."""

    def __init__(self, cfg: SmoothingConfig):
        self.cfg = cfg
        n = cfg.order
        f = [[1.0 if i == j else 0.0 for j in range(n)] for i in range(n)]
        for i in range(n):
            for j in range(i + 1, n):
                f[i][j] = 1.0 / math.factorial(j - i)
        self._f = tuple(tuple(row) for row in f)
        g = [1.0 / math.factorial(n - 1 - i) for i in range(n)]
        # process noise shape: white noise in the highest derivative
        self._gg = tuple(tuple(a * b for b in g) for a in g)
        self.reset()

    def reset(self) -> None:
        # (Plain floats, not numpy: at 3 x 3 numpy's per-call cost is most of the time. The
        # products and sums are numpy's, term by term left to right: the same values.)
        self.x: list[float] | None = None   # state: value (mm), its per-frame derivatives
        self.p: list[list[float]] | None = None   # its covariance (n x n rows)
        self._last: list[float] = []        # the last two raw values, for the noise
        self._var = self.cfg.noise_prior_mm ** 2
        self._n_var = self.cfg.noise_prior_frames
        self.jumps = 0
        self.manoeuvres = 0

    def _start(self, value: float) -> float:
        n = self.cfg.order
        self.x = [float(value)] + [0.0] * (n - 1)
        # The derivatives are unknown: wide, so that the first frames pass almost unfiltered.
        d = [self._var] + [(self.cfg.jump_min_mm) ** 2] * (n - 1)
        self.p = [[d[i] if i == j else 0.0 for j in range(n)] for i in range(n)]
        return value

    def _learn_noise(self, value: float) -> None:
        c = self.cfg
        last = self._last
        if len(last) == 2:
            # A second difference of white noise has 6 times its variance; a smooth motion
            # adds its (small) acceleration, a step or jump far more: clipped.
            d2 = value - 2.0 * last[1] + last[0]
            s = min(d2 * d2 / 6.0, 9.0 * self._var)
            self._n_var = min(self._n_var + 1, c.noise_frames)
            self._var += (s - self._var) / self._n_var
        last.append(value)
        if len(last) > 2:
            last.pop(0)

    def update(self, value: float) -> float:
        """The filtered value for this frame's raw `value`, mm."""
        self._learn_noise(value)
        if self.x is None:
            return self._start(value)
        return self._step(value, self._var)

    def _step(self, value: float, r_var: float) -> float:
        """One frame's prediction and correction (the filter started, the noise learnt)."""
        c = self.cfg
        gg = self._gg
        q = c.tracking_index ** 2 * r_var
        if len(self.x) == 3:
            x, p = _predict3(self._f, self.x, self.p, gg, q)
        else:
            f = self._f
            x = _matvec(f, self.x)
            # F P F^T + G G^T q: (F P) F^T, row by row.
            p = [[a + g * q for a, g in zip(_matvec(f, row), gr)]
                 for row, gr in zip(_matmul(f, self.p), gg)]
        if self._correct(x, p, value, r_var) is None:
            return self._start(value)
        return self.x[0]

    def _correct(self, x, p, value: float, r_var: float) -> tuple[float, float] | None:
        """The predicted state `x` and covariance `p` corrected by this frame's `value` into
        `self.x`, `self.p`; the innovation and its variance. None for a jump (nothing set:
        the caller starts again there)."""
        c = self.cfg
        innov = value - x[0]
        s = p[0][0] + r_var
        if abs(innov) > max(c.jump_min_mm, c.jump_sigmas * math.sqrt(s)):
            self.jumps += 1
            return None
        if innov * innov > c.manoeuvre_sigmas ** 2 * s:
            self.manoeuvres += 1
            q = c.manoeuvre_index ** 2 * r_var
            p = [[a + g * q for a, g in zip(row, gr)] for row, gr in zip(p, self._gg)]
            s = p[0][0] + r_var
        k = [row[0] / s for row in p]
        self.x = [a + b * innov for a, b in zip(x, k)]
        if len(k) == 3:
            b0, b1, b2 = p[0]
            self.p = [[a0 - ki * b0, a1 - ki * b1, a2 - ki * b2]
                      for (a0, a1, a2), ki in zip(p, k)]
        else:
            p0 = p[0]
            self.p = [[a - ki * b for a, b in zip(row, p0)] for row, ki in zip(p, k)]
        return innov, s


def _predict3(f, x, p, gg, q):
    """F x and (F P) F^T + gg q at 3 x 3, unrolled (every term, left to right, as `_dot`)."""
    (f00, f01, f02), (f10, f11, f12), (f20, f21, f22) = f
    x0, x1, x2 = x
    fx = [f00 * x0 + f01 * x1 + f02 * x2, f10 * x0 + f11 * x1 + f12 * x2,
          f20 * x0 + f21 * x1 + f22 * x2]
    (p00, p01, p02), (p10, p11, p12), (p20, p21, p22) = p
    fp = ((f00 * p00 + f01 * p10 + f02 * p20, f00 * p01 + f01 * p11 + f02 * p21,
           f00 * p02 + f01 * p12 + f02 * p22),
          (f10 * p00 + f11 * p10 + f12 * p20, f10 * p01 + f11 * p11 + f12 * p21,
           f10 * p02 + f11 * p12 + f12 * p22),
          (f20 * p00 + f21 * p10 + f22 * p20, f20 * p01 + f21 * p11 + f22 * p21,
           f20 * p02 + f21 * p12 + f22 * p22))
    out = []
    for (a0, a1, a2), (g0, g1, g2) in zip(fp, gg):
        out.append([(a0 * f00 + a1 * f01 + a2 * f02) + g0 * q,
                    (a0 * f10 + a1 * f11 + a2 * f12) + g1 * q,
                    (a0 * f20 + a1 * f21 + a2 * f22) + g2 * q])
    return fx, out


def _dot(a, b) -> float:
    """sum a_i b_i, left to right (as numpy's matmul sums at this size)."""
    s = a[0] * b[0]
    for i in range(1, len(a)):
        s += a[i] * b[i]
    return s


def _matvec(m, x) -> list[float]:
    return [_dot(row, x) for row in m]


def _matmul(a, b) -> list[list[float]]:
    cols = list(zip(*b))
    return [[_dot(row, col) for col in cols] for row in a]


class StillOrMovingChannel(KalmanChannel):
    """One displacement channel (mm) through two models mixed by their evidence (an
    interacting multiple-model filter: Blom and Bar-Shalom, 1988): the moving head of
    `KalmanChannel` (its state `x`, covariance `p` and manoeuvre widening) and a still head,
    a constant with a little process noise (`still_index`). Each frame the two are mixed by
    the chance that the head changed model (`stay_probability`), each is updated, their
    chances follow how well each predicted the frame, and the output is their weighted mean.
    The noise is learnt, and a jump passed on, as in `KalmanChannel` (the jump judged on the
    moving model's prediction)."""

    def __init__(self, cfg: SmoothingConfig):
        if cfg.order != 3:
            raise ValueError("the still model is mixed with the constant-acceleration model "
                             f"(order 3), not order {cfg.order}")
        super().__init__(cfg)

    def reset(self) -> None:
        super().reset()
        self.xs = 0.0          # the still model's value (mm) and its variance
        self.ps = 0.0
        self.mu_s = self.cfg.still_at_start   # the chance that the head is still

    def _start(self, value: float) -> float:
        super()._start(value)
        self.xs, self.ps, self.mu_s = float(value), self._var, self.cfg.still_at_start
        return value

    def _step(self, value: float, r_var: float) -> float:
        c = self.cfg
        stay = c.stay_probability
        # Mixing: each model starts this frame from the two models' states, weighted by the
        # chance that the head came from each (the still one has no velocity or acceleration).
        mu_s = self.mu_s
        mu_m = 1.0 - mu_s
        c_s = stay * mu_s + (1.0 - stay) * mu_m
        c_m = 1.0 - c_s
        xs, ps = self.xs, self.ps
        (x0, x1, x2), p = self.x, self.p
        e0 = x0 - xs
        # Into the still model: its value, the models' values weighted by where the head came
        # from (w from the still one), and its variance with their spread.
        w = stay * mu_s / c_s
        xs0 = xs + (1.0 - w) * e0
        ps0 = w * ps + (1.0 - w) * p[0][0] + w * (1.0 - w) * e0 * e0
        # Into the moving model, the still one taken as having no velocity or acceleration:
        # v P + v w e e^T (+ w ps at the value), e the moving state less the still one.
        w = (1.0 - stay) * mu_s / c_m
        v = 1.0 - w
        vw = v * w
        (p00, p01, p02), (p10, p11, p12), (p20, p21, p22) = p
        a0, a1, a2 = vw * e0, vw * x1, vw * x2
        pm = [[v * p00 + a0 * e0 + w * ps, v * p01 + a0 * x1, v * p02 + a0 * x2],
              [v * p10 + a1 * e0, v * p11 + a1 * x1, v * p12 + a1 * x2],
              [v * p20 + a2 * e0, v * p21 + a2 * x1, v * p22 + a2 * x2]]
        m0, m1, m2 = x0 - w * e0, v * x1, v * x2
        # The still model: a constant (and a little process noise).
        ps1 = ps0 + c.still_index ** 2 * r_var
        innov_s = value - xs0
        s_s = ps1 + r_var
        # The moving model, as KalmanChannel's.
        x, p = _predict3(self._f, [m0, m1, m2], pm, self._gg, c.tracking_index ** 2 * r_var)
        got = self._correct(x, p, value, r_var)
        if got is None:
            return self._start(value)
        innov, s = got
        k_s = ps1 / s_s
        self.xs = xs0 + k_s * innov_s
        self.ps = ps1 * (1.0 - k_s)
        # The models' chances, by how likely each made this frame's value.
        l_s = c_s * math.exp(-0.5 * innov_s * innov_s / s_s) / math.sqrt(s_s)
        l_m = c_m * math.exp(-0.5 * innov * innov / s) / math.sqrt(s)
        total = l_s + l_m
        mu_s = l_s / total if total > 0.0 else 0.5
        # (Never quite certain: either model can take over again.)
        self.mu_s = min(max(mu_s, 1e-6), 1.0 - 1e-6)
        return self.mu_s * self.xs + (1.0 - self.mu_s) * self.x[0]


class DisplacementFilter:
    """The region's displacement at the tip (height and depth, mm) through two channels;
    a jump in the height restarts both."""

    def __init__(self, cfg: SmoothingConfig | None = None):
        self.cfg = cfg or SmoothingConfig()
        channel = StillOrMovingChannel if self.cfg.still_index > 0 else KalmanChannel
        self.h = channel(self.cfg)
        self.z = channel(self.cfg)

    def reset(self) -> None:
        self.h.reset()
        self.z.reset()

    def update(self, d_h_mm: float, d_z_mm: float) -> tuple[float, float]:
        jumps = self.h.jumps
        h = self.h.update(d_h_mm)
        z = self.z.update(d_z_mm)
        if self.h.jumps != jumps:
            z = self.z._start(d_z_mm)
        return h, z
