"""Finding, loading and releasing the OpenNI2 runtime (Debian's libopenni2-0 with the `openni` bindings)."""

from __future__ import annotations

import atexit
import os
import subprocess
import sys
import sysconfig
import tempfile
import threading
from pathlib import Path
from types import ModuleType

from ..errors import DeviceError

INSTALL_TEXT = "install it with: sudo apt install libopenni2-0 && pip install openni"
LIB_NAME = "libOpenNI2.so"

_lock = threading.Lock()
_users = 0                      # open sources holding the runtime
_drivers_dir: Path | None = None
_wedged = False                 # a runtime call never returned: see mark_wedged()


def _triplet() -> str:
    """The Debian multiarch triplet of this Python, e.g. x86_64-linux-gnu."""
    triplet = sysconfig.get_config_var("MULTIARCH")
    if triplet:
        return str(triplet)
    try:
        out = subprocess.run(["dpkg-architecture", "-qDEB_HOST_MULTIARCH"], capture_output=True,
                             text=True, timeout=5)
        if out.returncode == 0 and out.stdout.strip():
            return out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    import platform
    return f"{platform.machine()}-linux-gnu"


def _dpkg_library() -> Path | None:
    """Where the libopenni2-0 package put libOpenNI2.so.0, if dpkg knows the package."""
    try:
        out = subprocess.run(["dpkg", "-L", "libopenni2-0"], capture_output=True, text=True,
                             timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    if out.returncode != 0:
        return None
    for line in out.stdout.splitlines():
        if line.endswith("/libOpenNI2.so.0") and Path(line).is_file():
            return Path(line)
    return None


def find_library() -> tuple[Path, Path]:
    """(libOpenNI2 shared library, its Drivers folder); DeviceError when the runtime is absent.

    `OPENNI2_REDIST64` / `OPENNI2_REDIST` (an OpenNI2 SDK's Redist folder) win over the
    packaged runtime.
    """
    for var in ("OPENNI2_REDIST64", "OPENNI2_REDIST"):
        redist = os.environ.get(var)
        if redist:
            lib = Path(redist) / LIB_NAME
            if not lib.is_file():
                raise DeviceError(f"{var}={redist} holds no {LIB_NAME}: point it at an OpenNI2 "
                                  f"Redist folder or unset it to use the packaged runtime")
            return lib, Path(redist) / "OpenNI2" / "Drivers"
    candidates = [_dpkg_library()]
    triplet = _triplet()
    for d in (f"/usr/lib/{triplet}", f"/lib/{triplet}", "/usr/lib", "/usr/local/lib"):
        candidates += [Path(d) / (LIB_NAME + ".0"), Path(d) / LIB_NAME]
    for lib in candidates:
        if lib is not None and lib.is_file():
            drivers = lib.parent / "OpenNI2" / "Drivers"
            if not drivers.is_dir():
                raise DeviceError(f"the OpenNI2 runtime {lib} has no driver folder {drivers}: "
                                  f"reinstall it (sudo apt install --reinstall libopenni2-0)")
            return lib, drivers
    raise DeviceError(f"the OpenNI2 runtime is not installed (no {LIB_NAME}.0 in /usr/lib/{triplet}); "
                      + INSTALL_TEXT)


def _cache_root() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "tracker"


def _symlink(target: Path, link: Path) -> None:
    if link.is_symlink() and Path(os.readlink(link)) == target:
        return
    tmp = link.with_name(f".{link.name}.{os.getpid()}.tmp")
    try:
        tmp.unlink()
    except FileNotFoundError:
        pass
    tmp.symlink_to(target)
    os.replace(tmp, link)       # atomic: two processes starting at once both end up right


def runtime_dir(lib: Path, drivers: Path) -> Path:
    """A folder laid out as `openni2.initialize()` wants: libOpenNI2.so and OpenNI2/Drivers.

    The packaged runtime keeps them apart (/usr/lib/<triplet>/libOpenNI2.so.0 and
    /usr/lib/<triplet>/OpenNI2/Drivers), so this builds a per-user folder of symlinks.
    """
    if lib.name == LIB_NAME and lib.parent / "OpenNI2" / "Drivers" == drivers:
        return lib.parent
    key = str(lib.parent).strip("/").replace("/", "_") or "root"
    for root in (_cache_root(), Path(tempfile.gettempdir()) / f"tracker-{os.getuid()}"):
        folder = root / f"openni2-{key}"
        try:
            (folder / "OpenNI2").mkdir(parents=True, exist_ok=True)
            _symlink(lib, folder / LIB_NAME)
            _symlink(drivers, folder / "OpenNI2" / "Drivers")
            return folder
        except OSError:
            continue
    raise DeviceError(f"cannot make a folder for the OpenNI2 runtime under {_cache_root()} "
                      f"or {tempfile.gettempdir()}: set XDG_CACHE_HOME to a writable folder")


def bindings() -> ModuleType:
    """The `openni.openni2` module; DeviceError when the Python bindings are missing."""
    try:
        from openni import openni2
    except ImportError:
        raise DeviceError("the OpenNI2 Python bindings are not installed (no module 'openni'); "
                          + INSTALL_TEXT) from None
    return openni2


def acquire() -> ModuleType:
    """Load and initialise the runtime for one more user; pair with `release()`."""
    global _users, _drivers_dir
    openni2 = bindings()
    with _lock:
        if _wedged:
            raise DeviceError("the OpenNI2 runtime stopped answering earlier in this process; "
                              "restart the program")
        if not openni2.is_initialized():
            lib, drivers = find_library()
            folder = runtime_dir(lib, drivers)
            from openni.utils import InitializationError, OpenNIError
            try:
                openni2.initialize(str(folder))
            except (InitializationError, OpenNIError, OSError) as exc:
                text = " ".join(str(exc).split())
                raise DeviceError(f"the OpenNI2 runtime {lib} does not load ({text}); "
                                  + INSTALL_TEXT) from None
            _drivers_dir = drivers
        _users += 1
    return openni2


def release() -> None:
    """Drop one user; the last one shuts the runtime down, so process exit has nothing left to tear down."""
    global _users
    openni2 = bindings()
    with _lock:
        _users = max(0, _users - 1)
        if _users == 0 and not _wedged and openni2.is_initialized():
            openni2.unload()


def drivers_dir() -> Path | None:
    return _drivers_dir


def driver_names() -> list[str]:
    """Driver libraries in the runtime's Drivers folder, e.g. ['libDummyDevice', 'libPS1080']."""
    d = _drivers_dir
    if d is None or not d.is_dir():
        return []
    return sorted({p.name.split(".so")[0] for p in d.iterdir() if ".so" in p.name})


def mark_wedged() -> None:
    """A runtime call is stuck in C (a driver thread spinning): stop touching the runtime.

    Any further OpenNI2 call, including the bindings' own shutdown at exit, could block or
    crash, so the bindings' exit hook is removed and the process ends with os._exit(2) (the
    status of the DeviceError that follows a wedge) at interpreter exit, after the program's
    context managers have closed its outputs; later-registered exit hooks still run first.
    """
    global _wedged
    with _lock:
        if _wedged:
            return
        _wedged = True
    try:
        atexit.unregister(bindings().unload)
    except DeviceError:
        pass
    atexit.register(_hard_exit)


def is_wedged() -> bool:
    return _wedged


def _hard_exit() -> None:
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):   # a closed or broken stream must not stop the exit
            continue
    os._exit(2)
