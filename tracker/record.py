"""`tracker record`: write any source to a spec .npz recording, streaming to disk."""

from __future__ import annotations

import argparse
import sys
import time

from .errors import InputError
from .paths import check_outputs
from .recording import RecordingWriter
from .cli import install_sigterm
from .service import add_source_arguments, ignore_stop_signals, source_options
from .sources import open_source


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_source_arguments(parser)
    parser.add_argument("--out", required=True, metavar="PATH.npz", help="the recording to write")
    stop = parser.add_mutually_exclusive_group()
    stop.add_argument("--max-frames", type=int, metavar="N", help="stop after N frames")
    stop.add_argument("--seconds", type=float, metavar="S",
                      help="stop after S seconds of capture time")
    parser.add_argument("--compress", action="store_true",
                        help="deflate the archive (smaller, slower to write)")
    parser.add_argument("--no-rgb", action="store_true", help="leave colour out")
    parser.add_argument("--quiet", action="store_true", help="no progress lines on stderr")


def run(args: argparse.Namespace) -> int:
    if args.max_frames is not None and args.max_frames <= 0:
        raise InputError(f"--max-frames must be positive, got {args.max_frames}")
    if args.seconds is not None and not args.seconds > 0:
        raise InputError(f"--seconds must be positive, got {args.seconds}")
    if not args.out.endswith(".npz"):
        raise InputError(f"--out {args.out}: a recording's name must end in .npz")
    check_outputs({"--out": args.out}, {"--source": args.source, "--calib": args.calib})
    install_sigterm()
    from .calibration import load_calib
    calib = load_calib(args.calib) if args.calib else None
    with open_source(args.source, **source_options(args)) as source:
        plane = calib.table_plane if calib else source.table_plane
        height = calib.camera_height_mm if calib else source.camera_height_mm
        meta = dict(source.meta or {})
        meta.update({"source": args.source, "recorded_by": "tracker record",
                     "recorded_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})
        writer = RecordingWriter(args.out, source.intrinsics, table_plane=plane,
                                 camera_height_mm=height, meta=meta, compress=args.compress)
        n, t_first, t_last_print = 0, None, time.monotonic()
        try:
            for frame in source.frames():
                if t_first is None:
                    t_first = frame.t_s
                if args.seconds is not None and frame.t_s - t_first >= args.seconds:
                    break
                writer.append(frame.depth_mm, frame.t_s, None if args.no_rgb else frame.rgb,
                              frame.truth_height_mm, frame.truth_camera_from_head)
                n += 1
                if not args.quiet and time.monotonic() - t_last_print > 2.0:
                    t_last_print = time.monotonic()
                    print(f"tracker record: {n} frames", file=sys.stderr, flush=True)
                if args.max_frames is not None and n >= args.max_frames:
                    break
        finally:
            stopped = isinstance(sys.exc_info()[1], KeyboardInterrupt)   # SigTerm too
            # Every frame taken so far is kept: Ctrl-C, SIGTERM, a device gone, all alike.
            path = writer.close(None if args.quiet else lambda n_frames: print(
                f"tracker record: {n_frames} frames; writing {args.out}", file=sys.stderr, flush=True))
            if stopped or writer.signals_while_closing:
                ignore_stop_signals()   # the file is in place: the rest is the exit
            if not args.quiet:
                where = path if path else "nothing written (no frames)"
                print(f"tracker record: {n} frames -> {where}", file=sys.stderr, flush=True)
    return 0
