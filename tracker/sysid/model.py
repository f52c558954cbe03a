"""The paper's process model Kp (1 + s Tz) / ((1 + s Tp1)(1 + s Tp2)) e^(-s Td): files, discretisation, simulation."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import scipy.linalg
import scipy.signal

from ..errors import InputError

MODEL_KEYS = ("Kp", "Tz", "Tp1", "Tp2", "Td")


@dataclass(frozen=True)
class ProcessModel:
    """G(s) = Kp (1 + s Tz) / ((1 + s Tp1)(1 + s Tp2)) e^(-s Td).

    Kp: mm of height per unit of valve command; Tz, Tp1, Tp2, Td: seconds (Tz < 0 is a
    right-half-plane zero; Td >= 0 is the dead time).
    """

    Kp: float
    Tz: float
    Tp1: float
    Tp2: float
    Td: float

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise InputError(f"model parameter {f.name} must be a finite number, got {value!r}")
        if self.Tp1 <= 0 or self.Tp2 <= 0:
            raise InputError(f"model time constants must be > 0 s (Tp1={self.Tp1}, Tp2={self.Tp2})")
        if self.Td < 0:
            raise InputError(f"model dead time Td must be >= 0 s, got {self.Td}")

    @property
    def effective_delay_s(self) -> float:
        """Td - Tz: the delay the data see at low frequency ((1 + s Tz) ~ e^(s Tz) for small s Tz)."""
        return self.Td - self.Tz

    def as_dict(self) -> dict[str, float]:
        return {k: float(getattr(self, k)) for k in MODEL_KEYS}

    def rational_tf(self) -> tuple[np.ndarray, np.ndarray]:
        """(num, den) of the delay-free part in s, highest power first."""
        num = np.array([self.Kp * self.Tz, self.Kp])
        den = np.array([self.Tp1 * self.Tp2, self.Tp1 + self.Tp2, 1.0])
        return num, den

    def frequency_response(self, omega_rad_s: np.ndarray) -> np.ndarray:
        """Complex G(j omega), delay included exactly; omega (n,) rad/s -> (n,) complex."""
        s = 1j * np.asarray(omega_rad_s, dtype=float)
        num, den = self.rational_tf()
        return np.polyval(num, s) / np.polyval(den, s) * np.exp(-s * self.Td)


def load_process_model(path: str | Path | None = None) -> ProcessModel:
    """The [model] table of a model file (control.params.load_model, the one reader, partial)."""
    from ..control.params import load_model
    plant = load_model(path, partial=True).plant
    return ProcessModel(**{k: getattr(plant, k) for k in MODEL_KEYS})


# --- discretisation with a fractional dead time -------------------------------------------


def canonical_ss(Tp1: float, Tp2: float) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) of 1 / ((1 + s Tp1)(1 + s Tp2)) with state x = (p, dp/dt).

    y = Kp p + Kp Tz dp/dt, so the numerator is linear in (Kp, Kp Tz): identification uses
    that to solve for them by linear least squares.
    """
    a2 = Tp1 * Tp2
    A = np.array([[0.0, 1.0], [-1.0 / a2, -(Tp1 + Tp2) / a2]])
    B = np.array([0.0, 1.0 / a2])
    return A, B


def _phi_gamma(A: np.ndarray, B: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """exp(A h) and int_0^h exp(A s) ds B for a 2x2 A with real eigenvalues.

    Closed form exp(A h) = c0 I + c1 A with c1 the divided difference of exp over the two
    eigenvalues, written with sinh so that equal time constants are no special case (and 30x
    faster than scipy.linalg.expm, which dominates the PEM's cost otherwise).
    """
    tr = A[0, 0] + A[1, 1]
    det = A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]
    m = 0.5 * tr
    disc = m * m - det
    if disc < 0:
        # Complex eigenvalues are not produced by two real lags; the general route covers them.
        n = A.shape[0]
        M = np.zeros((n + 1, n + 1))
        M[:n, :n] = A * h
        M[:n, n] = B * h
        E = scipy.linalg.expm(M)
        return E[:n, :n], E[:n, n]
    delta = math.sqrt(disc)
    x = delta * h
    sinhc = math.sinh(x) / x if x > 1e-8 else 1.0 + x * x / 6.0
    emh = math.exp(m * h)
    c1 = h * emh * sinhc
    c0 = emh * math.cosh(x) - m * c1
    Phi = c0 * np.eye(2) + c1 * A
    # Gamma = A^-1 (Phi - I) B; A is invertible for finite positive time constants.
    Gamma = np.linalg.solve(A, (Phi - np.eye(2)) @ B)
    return Phi, Gamma


@dataclass(frozen=True)
class DiscreteDelayed:
    """x[k+1] = Phi x[k] + G0 u[k-d] + G1 u[k-d-1]: exact for a zero-order-held input.

    Td = d dt + tau with 0 <= tau < dt; the input seen in step k switches from u[k-d-1] to
    u[k-d] at tau into the step.
    """

    Phi: np.ndarray
    G0: np.ndarray
    G1: np.ndarray
    d: int


def discretise(Tp1: float, Tp2: float, Td: float, dt_s: float) -> DiscreteDelayed:
    """The delayed lag 1 / ((1 + s Tp1)(1 + s Tp2)) e^(-s Td) at step dt_s (all in s), exact for ZOH."""
    A, B = canonical_ss(Tp1, Tp2)
    d = int(math.floor(Td / dt_s + 1e-9))
    tau = max(Td - d * dt_s, 0.0)
    if tau < 1e-9 * dt_s:
        tau = 0.0
    Phi, _ = _phi_gamma(A, B, dt_s)
    Phi_rest, G_rest = _phi_gamma(A, B, dt_s - tau)
    if tau > 0:
        _, G_tau = _phi_gamma(A, B, tau)
        G1 = Phi_rest @ G_tau
    else:
        G1 = np.zeros(2)
    return DiscreteDelayed(Phi=Phi, G0=G_rest, G1=G1, d=d)


def delayed_input(u: np.ndarray, d: int) -> np.ndarray:
    """u[k - d], holding u[0] before the record starts (the input before t=0 is unknown)."""
    if d <= 0:
        return u.copy()
    out = np.empty_like(u)
    out[:d] = u[0]
    out[d:] = u[: len(u) - d]
    return out


def state_responses(Tp1: float, Tp2: float, Td: float, dt_s: float, u: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Forced state trajectories and the free-response basis of the delayed 2nd-order lag.

    u: (N,) input samples at dt_s, held between samples. Returns X (N, 2): the states
    (p, dp/dt) driven by u from a zero state; and P (N, 2): p[k] of the free motion from the
    initial states e1 and e2 (any free output of the model is a combination of these two).
    """
    sysd = discretise(Tp1, Tp2, Td, dt_s)
    n = len(u)
    ud0 = delayed_input(u, sysd.d)
    ud1 = delayed_input(u, sysd.d + 1)
    den = np.poly(sysd.Phi).real
    X = np.zeros((n, 2))
    for i in range(2):
        num0 = _ss_num(sysd.Phi, sysd.G0, i)
        num1 = _ss_num(sysd.Phi, sysd.G1, i)
        X[:, i] = scipy.signal.lfilter(num0, den, ud0) + scipy.signal.lfilter(num1, den, ud1)
    impulse = np.zeros(n)
    impulse[0] = 1.0
    P = np.empty((n, 2))
    for j in range(2):
        # p[k] = e1' Phi^k e_j obeys the characteristic recursion: seed it with p[0], p[1].
        s0, s1 = float(j == 0), float(sysd.Phi[0, j])
        P[:, j] = scipy.signal.lfilter([s0, s1 + den[1] * s0], den, impulse)
    return X, P


def _ss_num(Phi: np.ndarray, G: np.ndarray, i: int) -> np.ndarray:
    """Numerator in z^-1 (over det(I - Phi z^-1)) from v to state i of x[k+1] = Phi x[k] + G v[k]."""
    # adj(zI - Phi) = z I + [[-p22, p12], [p21, -p11]] for a 2x2 Phi.
    adj0 = np.array([[-Phi[1, 1], Phi[0, 1]], [Phi[1, 0], -Phi[0, 0]]])
    return np.array([0.0, float(G[i]), float(adj0[i] @ G)])


def simulate(model: ProcessModel, u: np.ndarray, dt_s: float,
             free: np.ndarray | None = None, offset: float = 0.0) -> np.ndarray:
    """Model output y (N,) for input u (N,) held at dt_s, plus an offset and a free motion.

    `free` (2,): weights of the free-response basis of `state_responses` (the initial state,
    in output terms). The input before t=0 is taken as u[0] (for the first Td seconds).
    """
    u = np.asarray(u, dtype=float)
    X, P = state_responses(model.Tp1, model.Tp2, model.Td, dt_s, u)
    y = X @ np.array([model.Kp, model.Kp * model.Tz]) + offset
    if free is not None:
        y = y + P @ np.asarray(free, dtype=float)
    return y
