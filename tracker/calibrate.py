"""`tracker calibrate`: fit the table plane from a source's frames and write calib/*.toml."""

from __future__ import annotations

import argparse
import sys

import numpy as np

from .calibration import fit_table_plane, save_calib
from .errors import InputError
from .service import add_source_arguments, source_options
from .sources import open_source


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_source_arguments(parser, calib=False)
    parser.add_argument("--out", required=True, metavar="PATH.toml", help="calibration file to write")
    parser.add_argument("--frames", type=int, default=10, metavar="N",
                        help="frames with depth to fit from (their per-pixel median; default %(default)s)")


def run(args: argparse.Namespace) -> int:
    if args.frames <= 0:
        raise InputError(f"--frames must be positive, got {args.frames}")
    if not args.out.endswith(".toml"):
        raise InputError(f"--out {args.out}: a calibration file's name must end in .toml")
    with open_source(args.source, **source_options(args)) as source:
        depth, n_read = [], 0
        for frame in source.frames():
            n_read += 1
            if frame.depth_mm.any():   # a camera's first frames are often empty
                depth.append(frame.depth_mm)
            if len(depth) >= args.frames or n_read >= 10 * args.frames:
                break
        k = source.intrinsics
    if not n_read:
        raise InputError(f"{args.source}: delivered no frames")
    calib = fit_table_plane(depth or [frame.depth_mm], k)
    a, b, c, d = calib.table_plane
    note = f"fitted by `tracker calibrate` from {len(depth)} frames of {args.source}"
    try:
        save_calib(args.out, calib, k, note)
    except OSError as exc:
        raise InputError(f"--out {args.out}: {exc.strerror}") from None
    print(f"table plane {np.round(calib.table_plane, 6).tolist()}: camera {d:.1f} mm above the "
          f"table, tilt {calib.tilt_deg:.2f} deg -> {args.out}", file=sys.stderr)
    return 0
