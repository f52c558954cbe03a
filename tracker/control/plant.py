"""The soft-robot twin of the paper's Table I: the identified G(s) with a true dead time, RK2."""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from .command import ValveCommand
from .params import ModelFile, PlantParams, ValveLimits, load_model

# Times within this of each other count as the same instant (float sums of dt_s drift).
_EPS_S = 1e-9


def plant_derivative(x: np.ndarray, u: float, p: PlantParams, frozen: bool) -> np.ndarray:
    """x' of the modal form of G0: x = (slow, fast) lags of u, both in u's units."""
    if frozen:
        return np.zeros(2)
    return np.array([(u - x[0]) / p.Tp1, (u - x[1]) / p.Tp2])


def plant_output_mm(x: np.ndarray, p: PlantParams) -> float:
    """Lift above rest, mm: y = A x_slow + B x_fast (A + B = Kp; A Tp2 + B Tp1 = Kp Tz)."""
    a, b = p.modal_gains
    return float(a * x[0] + b * x[1])


@dataclass
class PlantTwin:
    """G(s) = Kp (1 + s Tz) / ((1 + s Tp1)(1 + s Tp2)) e^(-s Td) acting on deviations from rest.

    The dead time is a buffer of past commands (no Pade). The valve limit clips u. A command
    with `hold` freezes the bladder at once (no air in or out) and, as it comes out of the delay
    buffer Td later, again: air that starts to flow after a hold reaches the head Td late, like
    any other command. Input is held constant over each step (zero-order hold) and each of
    the two modes is stepped exactly, x <- u + (x - u) exp(-dt / T): the twin is the plant,
    not an integrator's approximation of it (the controllers keep the paper's RK2).
    """

    params: PlantParams
    valve: ValveLimits
    t_s: float = 0.0
    x: np.ndarray = field(default_factory=lambda: np.zeros(2))
    # (time applied, u, hold), oldest first; the head of the queue is the input now in force
    _history: deque = field(default_factory=deque)
    _initial_u: float = 0.0

    @classmethod
    def from_model(cls, model: ModelFile | str | Path | None = None, lift_mm: float = 0.0) -> "PlantTwin":
        m = model if isinstance(model, ModelFile) else load_model(model)
        twin = cls(m.plant, m.valve)
        twin.reset(lift_mm)
        return twin

    def reset(self, lift_mm: float = 0.0, t_s: float = 0.0) -> None:
        """Start at steady state with the head `lift_mm` above rest (the command that holds it)."""
        u = lift_mm / self.params.Kp
        self.x = np.array([u, u])
        self.t_s = t_s
        self._history.clear()
        self._initial_u = u

    @property
    def lift_mm(self) -> float:
        return plant_output_mm(self.x, self.params)

    @property
    def height_mm(self) -> float:
        return self.params.rest_mm + self.lift_mm

    def delayed_input(self) -> tuple[float, bool]:
        """(u, hold) reaching the bladder now: the command applied Td ago."""
        due = self.t_s - self.params.Td + _EPS_S
        h = self._history
        while len(h) > 1 and h[1][0] <= due:
            h.popleft()
        if h and h[0][0] <= due:
            return h[0][1], h[0][2]
        return self._initial_u, False

    def step(self, cmd: ValveCommand | None, dt_s: float) -> float:
        """Apply `cmd` (None: keep the last command) for dt_s seconds; the new height, mm."""
        if cmd is not None:
            u = self.valve.clip(cmd.u)
            self._history.append((self.t_s, u, bool(cmd.hold)))
        now_hold = bool(self._history[-1][2]) if self._history else False
        u_d, hold_d = self.delayed_input()
        if not (now_hold or hold_d) and dt_s > 0:
            decay = np.exp(-dt_s / np.array([self.params.Tp1, self.params.Tp2]))
            self.x = u_d + (self.x - u_d) * decay
        self.t_s += dt_s
        return self.height_mm

    def state_dict(self) -> dict:
        """The head state for the twin's publisher (mm, s)."""
        u_d, hold_d = self.delayed_input()
        last = self._history[-1] if self._history else (self.t_s, self._initial_u, False)
        return {"t": self.t_s, "lift_mm": self.lift_mm, "height_mm": self.height_mm,
                "u": last[1], "hold": bool(last[2]), "u_delayed": u_d, "rest_mm": self.params.rest_mm}


class RealTimePlant:
    """A PlantTwin advanced on a clock (monotonic s): `advance()` catches it up to now, `apply(cmd)`
    records a command at this instant. Shared by the in-process valve and the twin process."""

    max_step_s = 0.02  # integration step while catching up, s

    def __init__(self, twin: PlantTwin, clock: Callable[[], float] = time.monotonic):
        self.twin, self.clock = twin, clock
        self.t_s = clock()

    def advance(self) -> None:
        now = self.clock()
        while now - self.t_s > _EPS_S:
            dt = min(self.max_step_s, now - self.t_s)
            self.twin.step(None, dt)
            self.t_s += dt

    def apply(self, cmd: ValveCommand) -> None:
        self.advance()
        self.twin.step(cmd, 0.0)  # time moves only in advance()
