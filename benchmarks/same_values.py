"""Same values before and after a speed change: `tracker evaluate --json` of two source trees on the same scenes.

    python benchmarks/same_values.py BEFORE_TREE [AFTER_TREE] [--seconds 6] [--out DIR]

BEFORE_TREE and AFTER_TREE are repository roots (AFTER_TREE defaults to this one), e.g. a
`git worktree` or a `git archive` of the commit before. The scenes (supine, seated,
scan-turned, param-turned, six-scan, slide at 640x480, and the shipped 320x240 recording) are
rendered once by AFTER_TREE and played through both trees' `tracker evaluate`. Prints bias,
sigma, max |error - bias|, ok share and the tracking CPU p50 / p99 of each, and the largest
difference of the accuracy figures (the CPU figures are the machine's, not the code's).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
KINDS = {"supine": 6.0, "seated": 6.0, "scan-turned": 6.0, "param-turned": 6.0, "six-scan": 8.0,
         "slide": 6.0}
FIGURES = ("bias_mm", "sigma_mm", "max_dev_mm", "ok_share")


def run_tracker(tree: Path, *args: str, **kw) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(tree))
    return subprocess.run([sys.executable, "-m", "tracker", *args], env=env, check=True, **kw)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("before", type=Path, help="the repository root before the change")
    ap.add_argument("after", type=Path, nargs="?", default=REPO, help="... and after (default: this one)")
    ap.add_argument("--seconds", type=float, help="length of every scene (default 6-8 s)")
    ap.add_argument("--out", type=Path, help="folder for the scenes and JSON (default: a temporary one)")
    a = ap.parse_args()
    for tree in (a.before, a.after):
        if not (tree / "tracker" / "__main__.py").is_file():
            print(f"{tree}: not a tracker source tree", file=sys.stderr)
            return 2
    out = a.out or Path(tempfile.mkdtemp(prefix="same-values-"))
    out.mkdir(parents=True, exist_ok=True)
    recs = []
    for kind, seconds in KINDS.items():
        path = out / f"{kind}.npz"
        if not path.exists():
            run_tracker(a.after, "synth", "--kind", kind, "--seconds", str(a.seconds or seconds),
                        "--no-rgb", "--quiet", "--out", str(path))
        recs.append((kind, path))
    recs.append(("step-320x240", REPO / "recordings" / "step-320x240.npz"))
    worst = 0.0
    same = True
    for kind, path in recs:
        got = {}
        for tag, tree in (("before", a.before), ("after", a.after)):
            js = out / f"{kind}-{tag}.json"
            run_tracker(tree, "evaluate", str(path), "--no-plot", "--json", str(js),
                        stdout=subprocess.DEVNULL)
            got[tag] = f = json.loads(js.read_text())
            print(f"{kind:14} {tag:6} bias {f['bias_mm']:+.6f} sigma {f['sigma_mm']:.6f} "
                  f"maxdev {f['max_dev_mm']:.6f} ok {100 * f['ok_share']:.3f} %  "
                  f"CPU tracking p50 {f['track_cpu_p50_ms']:.3f} ms, p99 {f['cpu_p99_ms']:.3f} ms",
                  flush=True)
        diff = max(abs(got["before"][k] - got["after"][k]) for k in FIGURES)
        same &= all(got["before"][k] == got["after"][k] for k in FIGURES)
        worst = max(worst, diff)
    print(f"largest difference of bias / sigma / maxdev / ok share: {worst:.2e}"
          + (" (bit-identical)" if same else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
