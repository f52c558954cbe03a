"""The closed loop's camera on a virtual clock: the twin's head rendered by the synthetic Kinect, measured by the real tracker."""

from __future__ import annotations

from ..recording import Frame
from ..transport.messages import Reading


class KinectMeasure:
    """The loop's measurement through the real perception path, on a virtual clock.

    Each call renders the twin's head (its true tip height, mm) with the synthetic Kinect and
    runs the tracker on the depth frame. The tracker's `height_mm` is the nose tip's height,
    the twin's own quantity, so the set-point means the same height here as on the deployed
    `tracker --source sim` + `tracker controller` (no reference capture, no offset).
    """

    def __init__(self, rest_mm: float, *, seed: int = 0, camera_height_mm: float = 710.0,
                 width: int = 640, height: int = 480):
        from ..calibration import Calibration
        from ..synth import HeadPose, KinectRig
        from ..vision.pipeline import HeightTracker

        self._HeadPose = HeadPose
        self.rig = KinectRig(camera_height_mm=camera_height_mm, seed=seed, width=width,
                             height=height)
        self.tracker = HeightTracker(self.rig.intrinsics,
                                     Calibration(self.rig.table_plane, "the synthetic rig"))
        self.rest_mm = rest_mm
        self._seq = 0

    def __call__(self, true_height_mm: float, t_s: float) -> Reading:
        depth, _, _ = self.rig.render(self._HeadPose(lift_mm=true_height_mm - self.rest_mm),
                                      colour=False)
        m = self.tracker.process(Frame(self._seq, t_s, depth))
        self._seq += 1
        return Reading(m.seq, t_s, m.height_mm, m.status, m.z_mm, m.region_height_mm)
