"""The plant, valve, FIR, controller and safety parameters of a models/*.toml file, validated."""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

from ..errors import InputError

DEFAULT_MODEL_PATH = Path(__file__).resolve().parents[2] / "models" / "paper.toml"


@dataclass(frozen=True)
class PlantParams:
    """G(s) = Kp (1 + s Tz) / ((1 + s Tp1)(1 + s Tp2)) e^(-s Td); times in s, Kp in mm per unit u."""

    Kp: float
    Tz: float
    Tp1: float
    Tp2: float
    Td: float
    rest_mm: float

    @property
    def modal_gains(self) -> tuple[float, float]:
        """(A, B) with G0(s) = A / (1 + s Tp1) + B / (1 + s Tp2): the twin's output weights."""
        a = self.Kp * (self.Tp1 - self.Tz) / (self.Tp1 - self.Tp2)
        return a, self.Kp - a


@dataclass(frozen=True)
class ValveLimits:
    """The valve command range, model units (u > 0 inflates, u < 0 deflates)."""

    u_min: float
    u_max: float

    def clip(self, u: float) -> float:
        return min(self.u_max, max(self.u_min, u))


@dataclass(frozen=True)
class FirParams:
    taps: int
    sample_rate_hz: float
    cutoff_hz: float


@dataclass(frozen=True)
class SafetyParams:
    setpoint_min_mm: float
    setpoint_max_mm: float
    stale_s: float
    beam_hold_tolerance_mm: float        # height from set-point, and each pose translation
    beam_hold_tolerance_deg: float = 2.0  # each pose rotation

    def check_setpoint(self, setpoint_mm: float) -> None:
        """Raise InputError for a set-point outside the safe range (or not a finite number)."""
        if not (isinstance(setpoint_mm, (int, float)) and math.isfinite(setpoint_mm)):
            raise InputError(f"set-point {setpoint_mm!r} is not a finite number of mm")
        if not self.setpoint_min_mm <= setpoint_mm <= self.setpoint_max_mm:
            raise InputError(
                f"set-point {setpoint_mm:g} mm is outside the safe range "
                f"{self.setpoint_min_mm:g}..{self.setpoint_max_mm:g} mm ([safety] of the model file)")


@dataclass(frozen=True)
class ModelFile:
    """Everything the control side reads from one models/*.toml file."""

    path: Path
    plant: PlantParams
    valve: ValveLimits
    fir: FirParams
    dt_s: float
    controllers: dict
    safety: SafetyParams


def _table(doc: dict, name: str, path: Path) -> dict:
    node = doc
    for part in name.split("."):
        node = node.get(part) if isinstance(node, dict) else None
        if not isinstance(node, dict):
            raise InputError(f"{path}: missing table [{name}]")
    return node


def _num(table: dict, key: str, where: str, positive: bool = False) -> float:
    v = table.get(key)
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
        raise InputError(f"{where}: {key} must be a finite number, got {v!r}")
    if positive and v <= 0:
        raise InputError(f"{where}: {key} must be > 0, got {v!r}")
    return float(v)


def load_model(path: str | Path | None = None) -> ModelFile:
    """Read and validate a model file (default models/paper.toml); InputError on any defect."""
    p = Path(path) if path is not None else DEFAULT_MODEL_PATH
    try:
        with open(p, "rb") as f:
            doc = tomllib.load(f)
    except FileNotFoundError:
        raise InputError(f"model file {p} not found") from None
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise InputError(f"model file {p}: {exc}") from None
    m = _table(doc, "model", p)
    w = f"{p} [model]"
    plant = PlantParams(
        Kp=_num(m, "Kp", w), Tz=_num(m, "Tz", w), Tp1=_num(m, "Tp1", w, True),
        Tp2=_num(m, "Tp2", w, True), Td=_num(m, "Td", w),
        rest_mm=_num(_table(doc, "rest", p), "height_mm", f"{p} [rest]"))
    if plant.Kp == 0 or plant.Td < 0 or abs(plant.Tp1 - plant.Tp2) < 1e-9:
        raise InputError(f"{w}: need Kp != 0, Td >= 0 and Tp1 != Tp2")
    v = _table(doc, "valve", p)
    valve = ValveLimits(_num(v, "u_min", f"{p} [valve]"), _num(v, "u_max", f"{p} [valve]"))
    if not valve.u_min < 0 < valve.u_max:
        raise InputError(f"{p} [valve]: need u_min < 0 < u_max")
    fr = _table(doc, "fir", p)
    taps = fr.get("taps")
    if not isinstance(taps, int) or isinstance(taps, bool) or taps < 1:
        raise InputError(f"{p} [fir]: taps must be a positive integer, got {taps!r}")
    fir = FirParams(taps, _num(fr, "sample_rate_hz", f"{p} [fir]", True),
                    _num(fr, "cutoff_hz", f"{p} [fir]", True))
    if fir.cutoff_hz >= fir.sample_rate_hz / 2:
        raise InputError(f"{p} [fir]: cutoff_hz must be below half of sample_rate_hz")
    c = _table(doc, "controller", p)
    dt_s = _num(c, "dt_s", f"{p} [controller]", True)
    controllers = {k: dict(t) for k, t in c.items() if isinstance(t, dict)}
    s = _table(doc, "safety", p)
    w = f"{p} [safety]"
    safety = SafetyParams(_num(s, "setpoint_min_mm", w), _num(s, "setpoint_max_mm", w),
                          _num(s, "stale_s", w, True), _num(s, "beam_hold_tolerance_mm", w, True),
                          _num(s, "beam_hold_tolerance_deg", w, True) if "beam_hold_tolerance_deg" in s
                          else SafetyParams.beam_hold_tolerance_deg)
    if safety.setpoint_min_mm > safety.setpoint_max_mm:
        raise InputError(f"{w}: setpoint_min_mm > setpoint_max_mm")
    return ModelFile(p, plant, valve, fir, dt_s, controllers, safety)


def controller_number(model: ModelFile, name: str, key: str, positive: bool = False) -> float:
    """One number of [controller.NAME]; InputError if the table or the key is missing."""
    table = model.controllers.get(name)
    if table is None:
        raise InputError(f"{model.path}: missing table [controller.{name}]")
    return _num(table, key, f"{model.path} [controller.{name}]", positive)
