"""`tracker recover`: rebuild the recording a hard-killed `tracker record` left as a `.partial` folder."""

from __future__ import annotations

import argparse
import sys

from .paths import check_outputs
from .recording import recover_partial


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("partial", metavar="FOLDER",
                        help="the .NAME.npz.*.partial folder beside the recording that was not finished")
    parser.add_argument("--out", required=True, metavar="PATH.npz", help="the recording to write")


def run(args: argparse.Namespace) -> int:
    check_outputs({"--out": args.out})
    n = recover_partial(args.partial, args.out)
    print(f"tracker recover: {n} frames -> {args.out}", file=sys.stderr)
    return 0
