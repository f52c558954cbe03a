"""Render a synthetic Kinect v1 recording of a head (supine or seated), with its true height and pose."""

from __future__ import annotations

import argparse
import math
import sys
import time

from ..cli import install_sigterm, seed_arg
from ..errors import InputError
from .motion import MOTIONS
from .rig import FACES, SCENE_KINDS
from .scenes import SCENES, scene_kind
from .writer import CALIB_MODES, synthesize


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(p) for p in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size {text!r} must be WIDTHxHEIGHT, e.g. 640x480") from None
    return w, h


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="the .npz recording to write")
    parser.add_argument("--seconds", type=float, default=10.0, help="length, s (default 10)")
    parser.add_argument("--motion", default=None, choices=list(MOTIONS),
                        help="head motion: step 245.1->253.2 mm at 30%% of the recording, sine "
                             "lift, flexion +-4 deg, slide +-12 mm, still, mix, six (+-12 mm and "
                             "+-5 deg on every axis), snap (a 30 deg turn in one frame at half-time), "
                             "away (out of view from 30%% to 60%%, then back 30 mm crown-ward) "
                             "(default step)")
    parser.add_argument("--camera-height-mm", type=float, default=None,
                        help="optical centre above the table (seated: in front of the reference "
                             "plane), mm (default 710)")
    parser.add_argument("--tilt-deg", type=float, default=None, help="camera tilt, deg (default 0)")
    parser.add_argument("--tilt-axis-deg", type=float, default=None,
                        help="direction of the tilt axis in the image plane, deg from +X (default 0)")
    parser.add_argument("--no-pillow", action="store_true", help="no pillow under the head")
    parser.add_argument("--distractor", action="store_true",
                        help="a hand resting on the chest, nearer the camera than the nose")
    parser.add_argument("--no-hair", action="store_true", help="a bald mannequin (hair returns no depth)")
    parser.add_argument("--calib", default=None, choices=CALIB_MODES,
                        help="what calibration the file carries: plane (table_plane and "
                             "camera_height_mm), height (camera_height_mm), none (default plane)")
    parser.add_argument("--fps", type=float, default=30.0, help="frame rate, Hz (default 30)")
    parser.add_argument("--jitter-ms", type=float, default=2.0, help="timestamp jitter sigma, ms (default 2)")
    parser.add_argument("--drop-rate", type=float, default=0.02,
                        help="share of frames dropped: absent, a gap in timestamps (default 0.02)")
    parser.add_argument("--zero-rate", type=float, default=0.01,
                        help="share of frames whose depth is all zero (default 0.01)")
    parser.add_argument("--noise-px", type=float, default=0.07,
                        help="disparity noise sigma, px (default 0.07)")
    parser.add_argument("--seed", type=seed_arg, default=0, help="random seed (default 0)")
    parser.add_argument("--no-rgb", action="store_true", help="write no colour images")
    parser.add_argument("--compress", action="store_true", help="deflate the archive (smaller, slower)")
    parser.add_argument("--size", type=_size, default=(640, 480), metavar="WxH",
                        help="image size: 640x480 or e.g. 320x240 (intrinsics scale) (default 640x480)")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")
    parser.add_argument("--fakenect", metavar="DIR",
                        help="also write the depth as a fakenect dump (raw 11-bit disparity) into DIR")
    g = parser.add_argument_group("scene and face (any flag given overrides the --kind)")
    g.add_argument("--kind", choices=list(SCENES), metavar="NAME",
                   help="a named scene kind (tracker.synth.scenes): " + ", ".join(SCENES))
    g.add_argument("--scene", choices=SCENE_KINDS, default=None,
                   help="supine: the camera above a couch (default); seated: a person facing "
                        "the camera, the reference plane vertical behind the head")
    g.add_argument("--face", choices=FACES, default=None,
                   help="mannequin (procedural, default), scan (Lee Perry-Smith's scanned head), "
                        "param (anthropometric: --nose-mm, --face-width-mm), none (no head: "
                        "no truth; for scenes that must give no height)")
    g.add_argument("--nose-mm", type=float, default=None,
                   help="param face: nose protrusion 12-30 mm (default 22)")
    g.add_argument("--face-width-mm", type=float, default=None,
                   help="scan / param face: head breadth, 120-170 mm (scan 110-190; default "
                        "150 scan, 148 param)")
    for axis, what in (("pitch", "positive lifts the chin"), ("yaw", "positive turns the face "
                       "toward image right"), ("roll", "positive moves the image-right ear toward the crown")):
        g.add_argument(f"--head-{axis}-deg", type=float, default=None,
                       help=f"static head {axis}, -30..30 deg ({what}; default 0)")
    g.add_argument("--camera-distance-mm", type=float, default=None,
                   help="the camera's distance from the rest nose tip, along the reference "
                        "plane's normal, mm (instead of --camera-height-mm; seated default 850)")
    g.add_argument("--clip-mm", type=float, default=None,
                   help="remove everything farther than this to depth 0, as a real pipeline's "
                        "background removal does, mm (seated kinds: 1100)")
    g.add_argument("--hand-near-face", action="store_true", default=None,
                   help="a hand beside the face (supine: on the pillow, fingers at the cheek; "
                        "seated: raised to the cheek)")
    g.add_argument("--hand-over-face", action="store_true", default=None,
                   help="a hand held over the face, 45 mm in front of the nose, covering it")
    g.add_argument("--blanket", action="store_true", default=None,
                   help="supine: a blanket over the body up to the chin")
    g.add_argument("--no-body", dest="body", action="store_false", default=None,
                   help="no torso, arms or neck (an empty couch, a bare pillow)")
    g.add_argument("--ball-mm", type=float, default=None,
                   help="a ball of this diameter where the nose would be (on the pillow when "
                        "supine, held up when seated), mm")
    g.add_argument("--fist", action="store_true", default=None,
                   help="a fist where the nose would be (beside the ball if both)")


# Options a --kind may set; the parser leaves them None (or False) when not given.
_KIND_OPTIONS = ("motion", "camera_height_mm", "tilt_deg", "tilt_axis_deg", "calib", "scene", "face",
                 "nose_mm", "face_width_mm", "head_pitch_deg", "head_yaw_deg", "head_roll_deg",
                 "camera_distance_mm", "clip_mm", "hand_near_face", "hand_over_face", "blanket", "body", "ball_mm",
                 "fist")


def synth_options(args: argparse.Namespace) -> dict:
    """synthesize() keywords from the command line: the --kind's set, then every flag given."""
    opts = scene_kind(args.kind) if args.kind else {}
    opts.setdefault("motion", "step")
    given = {k: getattr(args, k) for k in _KIND_OPTIONS if getattr(args, k, None) is not None}
    if args.camera_distance_mm is not None:
        opts.pop("camera_height_mm", None)
    elif given.get("camera_height_mm") is not None:
        opts.pop("camera_distance_mm", None)
    opts.update(given)
    if args.no_pillow:
        opts["pillow"] = False
    if args.distractor:
        opts["distractor"] = True
    if args.no_hair:
        opts["hair"] = False
    if opts.get("scene") == "seated" and "camera_height_mm" not in opts:
        opts.setdefault("camera_distance_mm", 850.0)
    opts.update(fps=args.fps, jitter_ms=args.jitter_ms, drop_rate=args.drop_rate,
                zero_rate=args.zero_rate, disparity_noise_px=args.noise_px, seed=args.seed,
                rgb=not args.no_rgb, compress=args.compress, width=args.size[0], height=args.size[1])
    if args.kind:
        opts["kind"] = args.kind
    return opts


def run(args: argparse.Namespace) -> int:
    for name in ("seconds", "camera_height_mm", "tilt_deg", "tilt_axis_deg", "fps", "jitter_ms",
                 "drop_rate", "zero_rate", "noise_px", "nose_mm", "face_width_mm", "head_pitch_deg",
                 "head_yaw_deg", "head_roll_deg", "camera_distance_mm", "clip_mm", "ball_mm"):
        if getattr(args, name) is not None and not math.isfinite(getattr(args, name)):
            raise InputError(f"--{name.replace('_', '-')} must be a finite number")
    if args.seconds > 24 * 3600:
        raise InputError(f"--seconds {args.seconds} is longer than a day")
    width, height = args.size
    if args.fakenect:
        from .fakenect import check_target
        check_target(args.fakenect, width, height)
    started = time.monotonic()
    last = [0.0]

    def progress(done: int, total: int) -> None:
        now = time.monotonic()
        if args.quiet or (now - last[0] < 1.0 and done != total):
            return
        last[0] = now
        rate = done / max(now - started, 1e-9)
        sys.stderr.write(f"\rtracker synth: {done}/{total} frames, {rate:.0f} frames/s")
        if done == total:
            sys.stderr.write("\n")
        sys.stderr.flush()

    done = [0]

    def counted(n: int, total: int) -> None:
        done[0] = n
        progress(n, total)

    install_sigterm()   # SIGTERM stops as Ctrl-C does: the frames rendered so far are kept
    try:
        path = synthesize(args.out, args.seconds, progress=counted, **synth_options(args))
    except KeyboardInterrupt:   # (SigTerm too)
        if done[0] and not args.quiet:
            sys.stderr.write(f"\ntracker synth: stopped; wrote the {done[0]} frames rendered so far "
                             f"to {args.out}\n")
        raise
    if not args.quiet:
        sys.stderr.write(f"tracker synth: wrote {path}\n")
    if args.fakenect:
        from .fakenect import write_dump
        n = write_dump(path, args.fakenect)
        if not args.quiet:
            sys.stderr.write(f"tracker synth: wrote {n} frames as a fakenect dump in {args.fakenect}\n")
    return 0
