"""Render a synthetic Kinect v1 recording of a supine mannequin, with the nose tip's true height."""

from __future__ import annotations

import argparse
import math
import sys
import time

from ..errors import InputError
from .motion import MOTIONS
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
    parser.add_argument("--motion", default="step", choices=list(MOTIONS),
                        help="head motion: step 245.1->253.2 mm at 30%% of the recording, sine "
                             "lift, flexion +-4 deg, slide +-12 mm, still, mix, or six (+-12 mm and "
                             "+-5 deg on every axis) (default step)")
    parser.add_argument("--camera-height-mm", type=float, default=710.0,
                        help="optical centre above the table, mm (default 710)")
    parser.add_argument("--tilt-deg", type=float, default=0.0, help="camera tilt, deg (default 0)")
    parser.add_argument("--tilt-axis-deg", type=float, default=0.0,
                        help="direction of the tilt axis in the image plane, deg from +X (default 0)")
    parser.add_argument("--no-pillow", action="store_true", help="no pillow under the head")
    parser.add_argument("--distractor", action="store_true",
                        help="a hand resting on the chest, nearer the camera than the nose")
    parser.add_argument("--no-hair", action="store_true", help="a bald mannequin (hair returns no depth)")
    parser.add_argument("--calib", default="plane", choices=CALIB_MODES,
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
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--no-rgb", action="store_true", help="write no colour images")
    parser.add_argument("--compress", action="store_true", help="deflate the archive (smaller, slower)")
    parser.add_argument("--size", type=_size, default=(640, 480), metavar="WxH",
                        help="image size: 640x480 or e.g. 320x240 (intrinsics scale) (default 640x480)")
    parser.add_argument("--quiet", action="store_true", help="no progress on stderr")


def run(args: argparse.Namespace) -> int:
    for name in ("seconds", "camera_height_mm", "tilt_deg", "tilt_axis_deg", "fps", "jitter_ms",
                 "drop_rate", "zero_rate", "noise_px"):
        if not math.isfinite(getattr(args, name)):
            raise InputError(f"--{name.replace('_', '-')} must be a finite number")
    if args.seconds > 24 * 3600:
        raise InputError(f"--seconds {args.seconds} is longer than a day")
    width, height = args.size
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

    path = synthesize(args.out, args.seconds, args.motion, camera_height_mm=args.camera_height_mm,
                      tilt_deg=args.tilt_deg, tilt_axis_deg=args.tilt_axis_deg,
                      pillow=not args.no_pillow, distractor=args.distractor, hair=not args.no_hair,
                      calib=args.calib, fps=args.fps, jitter_ms=args.jitter_ms,
                      drop_rate=args.drop_rate, zero_rate=args.zero_rate,
                      disparity_noise_px=args.noise_px, seed=args.seed, rgb=not args.no_rgb,
                      compress=args.compress, width=width, height=height, progress=progress)
    if not args.quiet:
        sys.stderr.write(f"tracker synth: wrote {path}\n")
    return 0
