"""`tracker calibrate`: fit the table plane from a source's frames and write calib/*.toml."""

from __future__ import annotations

import argparse
import sys

import numpy as np

from .calibration import fit_table_plane, frames_for_fit, save_calib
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
        read = frames_for_fit(source.frames(), args.frames, 10 * args.frames)
        k = source.intrinsics
    if not read:
        raise InputError(f"{args.source}: delivered no frames")
    calib = fit_table_plane([f.depth_mm for f in read], k)
    n_fit = sum(bool(f.depth_mm.any()) for f in read)
    a, b, c, d = calib.table_plane
    note = f"fitted by `tracker calibrate` from {n_fit} frames of {args.source}"
    try:
        save_calib(args.out, calib, k, note)
    except OSError as exc:
        raise InputError(f"--out {args.out}: {exc.strerror}") from None
    print(f"table plane {np.round(calib.table_plane, 6).tolist()}: camera {d:.1f} mm above the "
          f"table, tilt {calib.tilt_deg:.2f} deg -> {args.out}", file=sys.stderr)
    return 0
