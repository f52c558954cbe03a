"""The closed loop's camera on a virtual clock: the twin's head rendered by the synthetic Kinect, measured by the real tracker."""

from __future__ import annotations

from ..recording import Frame


class KinectMeasure:
    """The loop's measurement through the real perception path, on a virtual clock.

    Each call renders the twin's head with the synthetic Kinect and runs the tracker on
    the frame. The tracker measures the nose region, which lies a few mm behind the tip
    (about -10 mm on our mannequin); like a clinical reference capture, the first
    `reference_s` of the run (the head at rest) fix that offset, so set-points are in the
    twin's true height. The offset is reported in `offset_mm`.
    """

    def __init__(self, rest_mm: float, *, seed: int = 0, camera_height_mm: float = 710.0,
                 width: int = 640, height: int = 480, reference_s: float = 1.0):
        from ..calibration import Calibration
        from ..synth import HeadPose, KinectRig
        from ..vision.pipeline import HeightTracker

        self._HeadPose = HeadPose
        self.rig = KinectRig(camera_height_mm=camera_height_mm, seed=seed, width=width,
                             height=height)
        self.tracker = HeightTracker(self.rig.intrinsics,
                                     Calibration(self.rig.table_plane, "the synthetic rig"))
        self.rest_mm = rest_mm
        self.reference_s = reference_s
        self.offset_mm: float | None = None
        self._reference: list[float] = []
        self._seq = 0

    def __call__(self, true_height_mm: float, t_s: float):
        from ..transport.messages import Reading
        depth, _, _ = self.rig.render(self._HeadPose(lift_mm=true_height_mm - self.rest_mm))
        r = self.tracker.process(Frame(self._seq, t_s, depth))
        self._seq += 1
        if self.offset_mm is None:
            if r.status == "ok":
                self._reference.append(self.rest_mm - r.height_mm)
            if t_s >= self.reference_s and self._reference:
                self.offset_mm = float(sum(self._reference) / len(self._reference))
            # During the reference capture the controller sees the rest height it holds.
            return Reading(r.seq, t_s, self.rest_mm if r.status == "ok" else None,
                           r.status, r.z_mm)
        h = None if r.height_mm is None else r.height_mm + self.offset_mm
        return Reading(r.seq, t_s, h, r.status, r.z_mm)
