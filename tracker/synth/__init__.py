"""A synthetic Kinect v1: ray-cast heads (mannequin, scanned, parametric), supine or seated, with truth."""

from .motion import MOTIONS, get_motion
from .rig import REST_NOSE_HEIGHT_MM, HeadPose, KinectRig, make_face
from .scenes import COVERED_KINDS, FACE_KINDS, NO_FACE_KINDS, SCENES, scene_kind
from .writer import synthesize

__all__ = ["COVERED_KINDS", "FACE_KINDS", "HeadPose", "KinectRig", "MOTIONS", "NO_FACE_KINDS", "REST_NOSE_HEIGHT_MM",
           "SCENES", "get_motion", "make_face", "scene_kind", "synthesize"]
