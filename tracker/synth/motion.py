"""Head motions over time: the paper's step, sines, flexion, sliding, still, a mix, and 6-DoF."""

from __future__ import annotations

import math
from typing import Callable

from ..errors import InputError
from .rig import REST_NOSE_HEIGHT_MM, HeadPose

STEP_HEIGHT_MM = 253.2                          # the paper's target after the step
STEP_LIFT_MM = STEP_HEIGHT_MM - REST_NOSE_HEIGHT_MM  # 8.1 mm
FLEXION_AMPLITUDE_DEG = 4.0
SLIDE_AMPLITUDE_MM = 12.0

Motion = Callable[[float, float], HeadPose]  # (t_s, duration_s) -> pose


def _smoothstep(x: float) -> float:
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


def still(t_s: float, duration_s: float) -> HeadPose:
    """The head at rest for the whole recording."""
    return HeadPose()


def step(t_s: float, duration_s: float) -> HeadPose:
    """Rest (245.1 mm), then at 30 % of the recording a 0.5 s rise of 8.1 mm to 253.2 mm."""
    t0 = 0.3 * duration_s
    return HeadPose(lift_mm=STEP_LIFT_MM * _smoothstep((t_s - t0) / 0.5))


def sine(t_s: float, duration_s: float) -> HeadPose:
    """Lift 0..8.1 mm as a sine of period 8 s, starting at rest."""
    return HeadPose(lift_mm=STEP_LIFT_MM * 0.5 * (1.0 - math.cos(2.0 * math.pi * t_s / 8.0)))


def flexion(t_s: float, duration_s: float) -> HeadPose:
    """Flexion/extension about the neck axis, +-4 deg, period 10 s."""
    return HeadPose(flexion_deg=FLEXION_AMPLITUDE_DEG * math.sin(2.0 * math.pi * t_s / 10.0))


def slide(t_s: float, duration_s: float) -> HeadPose:
    """Sliding along the pillow, +-12 mm, period 10 s."""
    return HeadPose(slide_mm=SLIDE_AMPLITUDE_MM * math.sin(2.0 * math.pi * t_s / 10.0))


def mix(t_s: float, duration_s: float) -> HeadPose:
    """The step, with flexion (+-3 deg, 13 s) and sliding (+-8 mm, 7 s) on top."""
    return HeadPose(lift_mm=step(t_s, duration_s).lift_mm,
                    flexion_deg=3.0 * math.sin(2.0 * math.pi * t_s / 13.0),
                    slide_mm=8.0 * math.sin(2.0 * math.pi * t_s / 7.0 + 1.0))


SIX_TRANSLATION_MM = 12.0
SIX_ROTATION_DEG = 5.0
# Periods, s, with no small common multiple, so the six axes never move in lock-step and a
# recording visits many combinations of signs.
SIX_PERIODS_S = {"tx_mm": 7.7, "slide_mm": 10.3, "lift_mm": 6.1,
                 "roll_deg": 5.3, "pitch_deg": 16.1, "yaw_deg": 4.3}


def six(t_s: float, duration_s: float) -> HeadPose:
    """All six degrees of freedom at once: +-12 mm on x, y (slide) and z (lift), +-5 deg of
    roll, pitch and yaw about the rest nose tip; sines of incommensurate periods 4.3-16.1 s,
    at rest at t = 0."""
    amp = {k: SIX_TRANSLATION_MM if k.endswith("_mm") else SIX_ROTATION_DEG for k in SIX_PERIODS_S}
    return HeadPose(**{k: amp[k] * math.sin(2.0 * math.pi * t_s / p) for k, p in SIX_PERIODS_S.items()})


SNAP_DEG = 30.0
AWAY_MM = 700.0   # far enough sideways to leave the view of any of the rig's cameras
BACK_SLIDE_MM = 30.0


def snap(t_s: float, duration_s: float) -> HeadPose:
    """At rest, then at half-time the head turns 30 deg about the body axis (the spec's pitch:
    the face turns to a side) from one frame to the next, and stays there."""
    return HeadPose(pitch_deg=SNAP_DEG if t_s >= 0.5 * duration_s else 0.0)


def away(t_s: float, duration_s: float) -> HeadPose:
    """At rest; from 30 % to 60 % of the recording the head is out of view (700 mm sideways);
    then it is back, 30 mm crown-ward of where it was and 5 mm higher."""
    if t_s < 0.3 * duration_s:
        return HeadPose()
    if t_s < 0.6 * duration_s:
        return HeadPose(tx_mm=AWAY_MM)
    return HeadPose(slide_mm=BACK_SLIDE_MM, lift_mm=5.0)


MOTIONS: dict[str, Motion] = {"step": step, "sine": sine, "flexion": flexion, "slide": slide,
                              "still": still, "mix": mix, "six": six, "snap": snap, "away": away}
PAPER_MOTIONS = ("step", "sine", "flexion", "slide", "still", "mix")  # within the paper's ranges


def get_motion(name: str) -> Motion:
    """The motion called `name`, or InputError naming the known ones."""
    try:
        return MOTIONS[name]
    except KeyError:
        raise InputError(f"unknown motion {name!r}: expected one of {', '.join(MOTIONS)}") from None
