"""A plain (non-editable) install of the wheel works away from the source tree: the packaged model and data."""

from __future__ import annotations

import os
import shutil
import site
import subprocess
import sys
from pathlib import Path

import pytest

from .util import REPO


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_wheel_in_a_fresh_venv_runs_tracker_loop(tmp_path):
    wheels = tmp_path / "wheels"
    # build from a copy: setuptools writes build/ and *.egg-info into the tree it builds
    src = tmp_path / "src"
    shutil.copytree(REPO, src, ignore=shutil.ignore_patterns(
        ".git", ".venv", "build", "*.egg-info", "__pycache__", "recordings", "reports", ".pytest_cache"))
    # --no-deps: the run-time dependencies come from this environment (the fresh venv sees
    # them through --system-site-packages); the build backend (setuptools >= 68, as
    # pyproject.toml asks) comes from PyPI in pip's isolated build environment.
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(wheels),
                        str(src)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    wheel = next(wheels.glob("tracker-*.whl"))
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", str(venv)], check=True,
                   timeout=120)
    py = venv / "bin" / "python"
    # the dependencies installed here (this interpreter may itself be a venv, whose packages
    # --system-site-packages would not reach): a .pth file, no copies, no downloads
    site_dir = next((venv / "lib").glob("python3*/site-packages"))
    deps = [p for p in site.getsitepackages() if Path(p).is_dir()]
    (site_dir / "test-deps.pth").write_text("\n".join(deps) + "\n")
    # away from the checkout, with no PYTHONPATH: the installed package, not the source tree
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    r = subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(wheel)],
                       cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    where = subprocess.run([str(py), "-c", "import tracker; print(tracker.__file__)"], cwd=tmp_path,
                           env=env, capture_output=True, text=True, timeout=60)
    assert str(venv) in where.stdout, (where.stdout, where.stderr)
    r = subprocess.run([str(venv / "bin" / "tracker"), "loop", "--seconds", "5", "--setpoint-mm", "250",
                        "--size", "320x240", "--csv", "loop.csv"], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    rows = (tmp_path / "loop.csv").read_text().splitlines()
    assert rows[0] == "t,setpoint_mm,true_height_mm,measured_mm,status,valve_u" and len(rows) == 152
    assert sum(1 for row in rows[1:] if row.split(",")[4] == "ok") > 140
