"""`--source kinect`: the first Kinect v1 through OpenNI2, or else through libfreenect; says which."""

from __future__ import annotations

from typing import Any

from ..errors import DeviceError
from .base import Source


def open_kinect(**options: Any) -> Source:
    """OpenNI2's first device if there is one, else libfreenect's device 0; DeviceError naming both reasons."""
    from . import openni
    try:
        src = openni.open_first_device(**options)
    except DeviceError as exc:
        openni_reason = str(exc)
    else:
        src.description = f"kinect opened through OpenNI2: {src.description}"
        return src
    from . import freenect
    try:
        src = freenect.FreenectSource("", label="kinect (freenect:0)", **freenect._options(options))
    except DeviceError as exc:
        raise DeviceError(f"no Kinect: OpenNI2: {openni_reason}; libfreenect: {exc}") from None
    src.description = (f"kinect opened through libfreenect (OpenNI2 had none: "
                       f"{openni_reason.split(':')[0]}): {src.description}")
    return src
