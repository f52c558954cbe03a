"""Named scene kinds for `tracker synth --kind NAME`, benchmarks and tests: synthesize() keyword sets."""

from __future__ import annotations

from ..errors import InputError

# Each kind is a set of keyword arguments of tracker.synth.synthesize (and so of KinectRig).
# Anything not named takes synthesize's default: supine, mannequin, 710 mm, pillow, the step.
SCENES: dict[str, dict] = {
    # Today's scenes, with the procedural mannequin.
    "supine": {},
    # The camera as near as a Kinect v1 reads the nose through the whole step (the tip 415 mm
    # from it at rest, 407 mm after the 8.1 mm step; at 650 mm the raised tip, 397 mm away,
    # is inside the Kinect's 400 mm dead zone), and 600 mm from the nose (a camera 600 mm
    # above the table would put the nose in the dead zone).
    "supine-near": {"camera_height_mm": 660.0},
    "supine-600-from-nose": {"camera_distance_mm": 600.0},
    "supine-far-tilted": {"camera_height_mm": 1000.0, "tilt_deg": 5.0, "tilt_axis_deg": 30.0},
    "flexion": {"motion": "flexion", "camera_height_mm": 800.0},
    "slide": {"motion": "slide", "camera_height_mm": 900.0, "tilt_deg": 3.0},
    "no-pillow": {"pillow": False},
    "hand-on-chest": {"distractor": True, "camera_height_mm": 750.0},
    "no-calibration": {"calib": "none", "camera_height_mm": 850.0, "tilt_deg": 4.0},
    # A real head: the scan, supine.
    "scan": {"face": "scan", "camera_height_mm": 750.0},
    "scan-far-tilted": {"face": "scan", "camera_height_mm": 1000.0, "tilt_deg": 5.0},
    "scan-turned": {"face": "scan", "head_yaw_deg": 25.0, "head_pitch_deg": -10.0},
    "scan-blanket-hand": {"face": "scan", "blanket": True, "hand_near_face": True},
    "scan-small-far": {"face": "scan", "face_width_mm": 135.0, "camera_height_mm": 950.0},
    # The anthropometric parametric face: small and large noses, narrow and wide faces, turned.
    "param-small-nose": {"face": "param", "nose_mm": 12.0, "face_width_mm": 130.0},
    "param-large-nose": {"face": "param", "nose_mm": 30.0, "face_width_mm": 160.0,
                         "camera_height_mm": 900.0},
    "param-turned": {"face": "param", "nose_mm": 18.0, "face_width_mm": 140.0,
                     "head_pitch_deg": 30.0, "head_yaw_deg": -30.0, "head_roll_deg": 15.0},
    # A seated person facing a camera 0.8-0.9 m away, background beyond 1.1 m removed.
    "seated": {"scene": "seated", "face": "scan", "camera_distance_mm": 850.0, "clip_mm": 1100.0},
    "seated-near-hand": {"scene": "seated", "face": "scan", "camera_distance_mm": 800.0,
                         "clip_mm": 1100.0, "hand_near_face": True},
    "seated-pitched-up": {"scene": "seated", "face": "scan", "camera_distance_mm": 880.0,
                          "clip_mm": 1100.0, "head_pitch_deg": 20.0},
    "seated-large-head": {"scene": "seated", "face": "scan", "face_width_mm": 165.0,
                          "camera_distance_mm": 820.0, "clip_mm": 1100.0},
    "seated-tilted": {"scene": "seated", "face": "scan", "camera_distance_mm": 870.0,
                      "clip_mm": 1100.0, "tilt_deg": 5.0},
    "seated-param": {"scene": "seated", "face": "param", "nose_mm": 16.0, "face_width_mm": 145.0,
                     "camera_distance_mm": 900.0, "clip_mm": 1150.0, "head_yaw_deg": 15.0},
    # Six degrees of freedom (+-12 mm, +-5 deg on every axis), for the head-pose registration.
    "six-scan": {"motion": "six", "face": "scan", "camera_height_mm": 800.0},
    "six-param": {"motion": "six", "face": "param", "nose_mm": 20.0, "camera_height_mm": 1000.0,
                  "tilt_deg": 4.0},
    "six-seated": {"motion": "six", "scene": "seated", "face": "scan", "camera_distance_mm": 850.0,
                   "clip_mm": 1100.0},
    # No face to see: a tracker must give no height (held, then lost). No truth is written
    # without a face; a covered face keeps its truth.
    "empty-couch": {"face": "none", "pillow": False, "body": False, "motion": "still"},
    "bare-pillow": {"face": "none", "body": False, "motion": "still"},
    "hand-alone": {"face": "none", "body": False, "hand_near_face": True, "motion": "still"},
    "nose-size-ball": {"face": "none", "ball_mm": 35.0, "motion": "still"},
    "fist": {"face": "none", "fist": True, "motion": "still"},
    "hand-over-face": {"face": "scan", "hand_over_face": True, "motion": "still"},
    "seated-hand-over-face": {"scene": "seated", "face": "scan", "camera_distance_mm": 850.0,
                              "clip_mm": 1100.0, "hand_over_face": True, "motion": "still"},
    "shoulders-alone": {"scene": "seated", "face": "none", "camera_distance_mm": 850.0,
                        "clip_mm": 1100.0, "motion": "still"},
}
# The face is there (and its truth written) but covered: no height may come from the hand.
COVERED_KINDS = tuple(name for name, kw in SCENES.items() if kw.get("hand_over_face"))
NO_FACE_KINDS = tuple(name for name, kw in SCENES.items() if kw.get("face") == "none")
FACE_KINDS = tuple(name for name in SCENES if name not in NO_FACE_KINDS + COVERED_KINDS)


def scene_kind(name: str) -> dict:
    """A copy of the keyword set of kind `name`, or InputError naming the known ones."""
    try:
        return dict(SCENES[name])
    except KeyError:
        raise InputError(f"unknown scene kind {name!r}: expected one of {', '.join(SCENES)}") from None
