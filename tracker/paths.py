"""Checks on a command's output paths before anything is opened: no output overwrites an
input or another output, none is a folder, each one's folder exists and can be written."""

from __future__ import annotations

import os
from pathlib import Path

from .errors import InputError


def _same(a: Path, b: Path) -> bool:
    """The same file (a device, a FIFO or a terminal may take several outputs, as before)."""
    for p in (a, b):
        if p.exists() and not p.is_file():
            return False
    if a.resolve() == b.resolve():
        return True
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)   # hard links too
    except OSError:
        return False


def check_outputs(outputs: dict[str, str | os.PathLike | None],
                  inputs: dict[str, str | os.PathLike | None] | None = None, *,
                  makes_folders: bool = False) -> None:
    """InputError naming the option when an output (option name -> path, None: not given) is
    a folder, lies in a folder that does not exist (unless the command makes it), is one of
    `inputs` (option -> path; a source that is not a file, such as `kinect`, is never one),
    or is another output."""
    given = [(name, Path(p)) for name, p in outputs.items() if p]
    for name, path in given:
        if path.is_dir():
            raise InputError(f"{name} {path}: is a folder")
        folder = path.resolve().parent
        if not makes_folders and not folder.is_dir():
            raise InputError(f"{name} {path}: folder {path.parent} does not exist")
        # (access() says so for a read-only file system even to root, who may write anywhere
        # else: found here, not once another output has been emptied or the work is done.)
        if folder.is_dir() and not os.access(folder, os.W_OK | os.X_OK):
            raise InputError(f"{name} {path}: folder {path.parent} cannot be written")
        if path.is_file() and not os.access(path, os.W_OK):
            raise InputError(f"{name} {path}: cannot be written")
    for name, path in given:
        for in_name, src in (inputs or {}).items():
            if src and Path(src).is_file() and _same(path, Path(src)):
                raise InputError(f"{name} {path}: is the {in_name} file; it would be overwritten")
            if src and _in_dump(path, Path(src)):
                raise InputError(f"{name} {path}: is a frame of the {in_name} dump; it would be "
                                 f"overwritten")
    for i, (name, path) in enumerate(given):
        for other, opath in given[:i]:
            if _same(path, opath):
                raise InputError(f"{name} {path}: is also {other}'s file; give each its own")


def _in_dump(path: Path, src: Path) -> bool:
    """`path` is one of the files that `src`, a fakenect dump's INDEX.txt, names."""
    if src.name != "INDEX.txt" or not src.is_file() or not path.is_file():
        return False
    try:
        names = {line.strip() for line in src.read_text(errors="replace").splitlines()}
    except OSError:
        return False   # the source's own check says why it cannot be read
    return path.name in names and _same(path, src.parent / path.name)
