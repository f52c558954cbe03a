"""`--source kinect`, `openni:URI` and `FILE.oni`: depth and colour through the real OpenNI2 runtime.

Devices open at 640x480@30 unless `mode="WxH@FPS"` asks otherwise; the nearest mode the
device offers is used and reported (`description`, `meta`). Depth is registered to colour
where the device supports it, mirroring is off (undone in software where the device will
not turn it off), device timestamps (us) become `Frame.t_s` (s), depth is uint16 mm
(100 um formats converted), colour is RGB uint8 on the depth pixel grid.

Frames are read by a pump thread with bounded waits, so a device that is unplugged or goes
quiet ends `frames()` with a DeviceError (exit status 2) after the frames delivered so far,
within `frame_timeout_s`, even if an OpenNI2 call never returns.

`.oni` playback: OpenNI2 2.2's file player drops every frame of a stream whose recording
lacks an `xnCropping` property, which is the case for recordings of its DummyDevice (the
recorder writes the property only for devices that implement cropping; the player's
per-frame `getProperty(CROPPING)` then fails and it returns before delivering the frame).
Such a file is played from a temporary copy with that property added, see `openni_oni`;
recordings of real devices (PS1080 and libfreenect's driver implement cropping) play as
they are. Playback is lossless and in file order
(playback speed -1: the player hands over one frame per request), repeat off.

Teardown: DummyDevice's `stop()` does not wait for its 33 ms producer thread, so destroying
a stream right after stopping it is a use-after-free that crashed every such run here (15 of
15); streams are stopped, given 0.1 s, then destroyed, and the last user shuts the runtime
down (30 of 30 clean exits).
"""

from __future__ import annotations

import atexit
import ctypes
import math
import re
import shutil
import tempfile
import threading
import time
import weakref
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from ..errors import DeviceError, InputError
from ..recording import Frame, Intrinsics
from . import openni_oni, openni_runtime
from .assembly import END, FrameAssembler, FrameQueue, StampClock
from .base import Source

DEFAULT_MODE = "640x480@30"
# libfreenect's OpenNI2 driver (from Microsoft's NUI library): the Kinect v1 depth camera.
KINECT_V1_HFOV_RAD = math.radians(58.5)
KINECT_V1_VFOV_RAD = math.radians(45.6)
STOP_GRACE_S = 0.1              # > DummyDevice's 33 ms producer tick, see the module docstring
POLL_S = 0.1                    # the pump's wait on the runtime: how soon it sees a stop request
COLOUR_GRACE_S = 1.0            # a live colour stream silent this long after depth is dropped
TEARDOWN_TIMEOUT_S = 5.0        # stopping and destroying streams, closing the device
QUEUE_FRAMES = 4                # frames read ahead; a slow consumer of a live camera loses the oldest

# OniPixelFormat values (OpenNI2's OniCEnums.h), so pure helpers need no runtime.
PF_DEPTH_1_MM = 100
PF_DEPTH_100_UM = 101
PF_SHIFT_9_2 = 102
PF_SHIFT_9_3 = 103
PF_RGB888 = 200
PF_YUV422 = 201
PF_GRAY8 = 202
PF_GRAY16 = 203
PF_JPEG = 204
PF_YUYV = 205
PIXEL_FORMAT_NAMES = {PF_DEPTH_1_MM: "DEPTH_1_MM", PF_DEPTH_100_UM: "DEPTH_100_UM",
                      PF_SHIFT_9_2: "SHIFT_9_2", PF_SHIFT_9_3: "SHIFT_9_3", PF_RGB888: "RGB888",
                      PF_YUV422: "YUV422", PF_GRAY8: "GRAY8", PF_GRAY16: "GRAY16",
                      PF_JPEG: "JPEG", PF_YUYV: "YUYV"}
DEPTH_FORMATS = (PF_DEPTH_1_MM, PF_DEPTH_100_UM)           # in order of preference
COLOUR_FORMATS = (PF_RGB888, PF_YUV422, PF_YUYV, PF_JPEG)

NO_DEVICE_CHECKS = ("check that the camera is plugged in and powered (a Kinect v1 needs its "
                    "mains adapter), that lsusb lists it (Kinect v1 camera 045e:02ae or 02bf, "
                    "PrimeSense/Xtion 1d27:0600 or 0601), that the udev rules let you open it (see README), and "
                    "that its OpenNI2 driver is in {drivers} (Kinect v1: libFreenectDriver.so; "
                    "PrimeSense/Xtion: libPS1080.so); drivers there now: {names}")


# -- pure helpers ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Mode:
    """A video mode: `width` x `height` pixels at `fps` frames/s in OniPixelFormat `pixel_format`."""

    width: int
    height: int
    fps: int
    pixel_format: int = 0

    def __str__(self) -> str:
        text = f"{self.width}x{self.height}@{self.fps}"
        if self.pixel_format:
            text += " " + PIXEL_FORMAT_NAMES.get(self.pixel_format, f"format {self.pixel_format}")
        return text


def parse_mode(text: str) -> Mode:
    """'640x480@30' or '640x480' (30 fps) -> Mode; InputError otherwise."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*(?:@\s*(\d+)\s*)?", str(text))
    if not m or int(m.group(1)) == 0 or int(m.group(2)) == 0 or (m.group(3) and int(m.group(3)) == 0):
        raise InputError(f"bad OpenNI2 mode {text!r}: expected WIDTHxHEIGHT@FPS, e.g. 640x480@30")
    return Mode(int(m.group(1)), int(m.group(2)), int(m.group(3) or 30))


def nearest_mode(wanted: Mode, offered: list[Mode], formats: tuple[int, ...]) -> Mode | None:
    """The offered mode in one of `formats` closest to `wanted`: pixel count, then fps, then format order."""
    usable = [m for m in offered if m.pixel_format in formats]
    if not usable:
        return None

    def cost(m: Mode) -> tuple[float, float, int]:
        size = abs(math.log((m.width * m.height) / (wanted.width * wanted.height)))
        return (round(size, 6), abs(m.fps - wanted.fps), formats.index(m.pixel_format))
    return min(usable, key=cost)


def intrinsics_from_fov(width: int, height: int, hfov_rad: float, vfov_rad: float) -> Intrinsics:
    """Pinhole intrinsics, pixels, of a `width` x `height` image with these fields of view (rad).

    fx = W / (2 tan(hfov / 2)), fy = H / (2 tan(vfov / 2)), principal point at the image
    centre, the model OpenNI2's own depth-to-world conversion uses.
    """
    fx = width / (2.0 * math.tan(hfov_rad / 2.0))
    fy = height / (2.0 * math.tan(vfov_rad / 2.0))
    return Intrinsics(fx, fy, width / 2.0, height / 2.0, width, height)


def depth_to_mm(buf: np.ndarray, width: int, height: int, stride_bytes: int,
                pixel_format: int) -> np.ndarray:
    """A depth frame's bytes -> (height, width) uint16 Z in mm, 0 = no reading (a new array)."""
    if buf.size < height * stride_bytes or stride_bytes < width * 2:
        raise DeviceError(f"a depth frame holds {buf.size} bytes, too few for {width}x{height}")
    rows = buf[:height * stride_bytes].reshape(height, stride_bytes)[:, :width * 2]
    raw = rows.copy().view("<u2")       # a copy: the frame's buffer goes back to the runtime
    if pixel_format == PF_DEPTH_1_MM:
        return raw
    if pixel_format == PF_DEPTH_100_UM:
        # 0.1 mm units, rounded half up to the nearest mm, in uint16 (no overflow, no widening).
        whole = raw // np.uint16(10)
        return (whole + (raw - whole * np.uint16(10) >= 5)).astype(np.uint16)
    raise DeviceError(f"depth pixel format {PIXEL_FORMAT_NAMES.get(pixel_format, pixel_format)} "
                      "cannot be converted to mm")


def colour_to_rgb(buf: np.ndarray, width: int, height: int, stride_bytes: int,
                  pixel_format: int) -> np.ndarray:
    """A colour frame's bytes -> (height, width, 3) uint8 RGB (a new array)."""
    import cv2
    if pixel_format == PF_RGB888:
        rows = buf[:height * stride_bytes].reshape(height, stride_bytes)
        return rows[:, :width * 3].reshape(height, width, 3).copy()
    if pixel_format in (PF_YUV422, PF_YUYV):
        rows = buf[:height * stride_bytes].reshape(height, stride_bytes)[:, :width * 2]
        code = cv2.COLOR_YUV2RGB_UYVY if pixel_format == PF_YUV422 else cv2.COLOR_YUV2RGB_YUYV
        return cv2.cvtColor(np.ascontiguousarray(rows).reshape(height, width, 2), code)
    if pixel_format == PF_JPEG:
        bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR)
        if bgr is None:
            raise DeviceError("a JPEG colour frame does not decode")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    raise DeviceError(f"colour pixel format {PIXEL_FORMAT_NAMES.get(pixel_format, pixel_format)} "
                      "cannot be converted to RGB")


def _frame_bytes(frame) -> np.ndarray:
    """The bytes of an OpenNI2 frame as a uint8 view (valid until the frame is released)."""
    size = int(frame.dataSize)
    return np.ctypeslib.as_array((ctypes.c_uint8 * size).from_address(frame.data))


def _text(value: Any) -> str:
    return value.decode("utf-8", "replace") if isinstance(value, bytes) else str(value)


def _one_line(exc: BaseException) -> str:
    args = [a for a in getattr(exc, "args", ()) if a is not None]
    parts = [_text(a) for a in args[1:2]] or [str(exc)]
    return " ".join(" ".join(parts).split())


def disconnect_error(event_uri: Any, watched_uri: str, label: str) -> DeviceError | None:
    """What an OpenNI2 disconnect event means for the source watching `watched_uri`: its end
    (a DeviceError to deliver) when it is that device, nothing otherwise."""
    if _text(event_uri) == watched_uri:
        return DeviceError(f"{label} was unplugged")
    return None


# -- the sources ----------------------------------------------------------------------------
# Open sources, closed at interpreter exit before the bindings' own exit hook unloads the
# runtime: unloading under running streams crashed (a loop broken out of without close()).
# The only module state here; the runtime itself is process-wide.
_open_sources: "weakref.WeakSet[OpenNISource]" = weakref.WeakSet()
_exit_hook_registered = False


def _close_all_at_exit() -> None:
    # Registered after the bindings' own exit hook, so it runs first: a source left open
    # (a loop broken out of without close()) is stopped before the runtime shuts down.
    for src in list(_open_sources):
        src.close()


def _track(src: "OpenNISource") -> None:
    global _exit_hook_registered
    if not _exit_hook_registered:
        atexit.register(_close_all_at_exit)
        _exit_hook_registered = True
    _open_sources.add(src)


class OpenNISource(Source):
    """Frames from one OpenNI2 device or `.oni` file; see the module docstring."""

    def __init__(self, uri: str, *, is_file: bool, mode: str = DEFAULT_MODE, colour: bool = True,
                 frame_timeout_s: float = 2.0, first_frame_timeout_s: float = 5.0,
                 label: str | None = None, temp_dir: Path | None = None, oni_note: str = ""):
        self.uri = uri
        self.is_file = is_file
        self.live = not is_file
        self.frame_timeout_s = float(frame_timeout_s)
        self.first_frame_timeout_s = max(float(first_frame_timeout_s), self.frame_timeout_s)
        self._label = label or (uri if is_file else f"openni:{uri}")
        self._temp_dir = temp_dir
        # Bounded either way: a file's pump waits for the consumer, a live one drops the oldest.
        self._queue = FrameQueue(QUEUE_FRAMES, lossless=is_file)
        self._stop = threading.Event()
        self._pump: threading.Thread | None = None
        self._listener = None
        self._started = False
        self._closed = False
        self._depth = self._colour = None
        self._device = None
        self.meta: dict = {}
        wanted = parse_mode(mode)
        self._openni2 = openni_runtime.acquire()
        _track(self)
        from openni.utils import OpenNIError
        try:
            self._open(uri, wanted, colour, oni_note)
        except OpenNIError as exc:
            self._teardown()
            raise DeviceError(f"{self._label}: OpenNI2 refused to set up its streams "
                              f"({_one_line(exc)})") from None
        except BaseException:
            self._teardown()
            raise

    # -- opening ----------------------------------------------------------------------------
    def _open(self, open_uri: str, wanted: Mode, want_colour: bool, oni_note: str) -> None:
        openni2 = self._openni2
        from openni.utils import OpenNIError
        try:
            self._device = openni2.Device(open_uri.encode())
        except OpenNIError as exc:
            raise self._open_error(exc) from None
        dev = self._device
        info = dev.get_device_info()
        self.meta = {
            "source": self._label,
            "openni_version": ".".join(str(getattr(openni2.get_version(), k))
                                       for k in ("major", "minor", "maintenance", "build")),
            "device": {"uri": _text(info.uri), "vendor": _text(info.vendor),
                       "name": _text(info.name), "usb_vendor_id": int(info.usbVendorId),
                       "usb_product_id": int(info.usbProductId)},
        }
        if self.is_file:
            self.meta["oni"] = oni_note or "played as recorded"
        self._depth = dev.create_depth_stream()
        if self._depth is None:
            raise DeviceError(f"{self._label} has no depth sensor")
        depth_mode = self._setup_depth(wanted)
        colour_mode = self._setup_colour(depth_mode) if want_colour else None
        registered = self._setup_registration(colour_mode is not None)
        colour_dropped = colour_mode is not None and not registered and not self.is_file
        if colour_dropped:
            # A recording's rgb is colour on the depth pixel grid (spec/recording-npz.md), as
            # RealSense (aligned) and libfreenect (registered) give it: unregistered colour is
            # the other camera's view, a few centimetres away. Left out.
            self._colour.close()
            self._colour = colour_mode = None
            self.meta["colour"] = (f"left out: not registered to the depth grid (registration "
                                   f"{self.meta['registration']})")
        self._mirror_flip = {"depth": self._setup_mirroring(self._depth, "depth")}
        if self._colour is not None:
            self._mirror_flip["colour"] = self._setup_mirroring(self._colour, "colour")
        if self._colour is not None and not self.is_file:
            try:
                dev.set_depth_color_sync_enabled(True)
            except OpenNIError:
                pass                # pairing falls back to the latest colour frame
        self._depth_mode = depth_mode
        self._colour_mode = colour_mode
        self.nominal_fps = float(depth_mode.fps or 30)
        self.intrinsics = self._intrinsics(depth_mode, registered)
        self.n_frames = self._depth.get_number_of_frames() if self.is_file else None
        if self.is_file:
            dev.playback.set_speed(-1.0)     # one frame per request: lossless, caller-paced
            dev.playback.set_repeat_enabled(False)
        self.table_plane = None
        self.camera_height_mm = None
        parts = [f"{self._label}: depth {depth_mode}"]
        if not self.is_file and (depth_mode.width, depth_mode.height, depth_mode.fps) != \
                (wanted.width, wanted.height, wanted.fps):
            parts[0] += f" (nearest to the requested {wanted.width}x{wanted.height}@{wanted.fps})"
        parts.append(f"colour {colour_mode}" if colour_mode else
                     "no colour" + (" (not registered to depth: left out)" if colour_dropped else ""))
        parts.append(f"registration {self.meta['registration']}")
        if self.is_file:
            parts.append(f"{self.n_frames} depth frames")
        self.description = ", ".join(parts)

    @property
    def dropped_frames(self) -> int:
        """Live frames a slow consumer did not take."""
        return self._queue.dropped

    def _open_error(self, exc: BaseException) -> DeviceError:
        from openni.utils import OpenNIError
        text = _one_line(exc)
        if self.is_file:
            # (OpenNI2 gives no reason for a truncated file: the message had empty brackets.)
            why = text or "no reason given: a truncated or damaged .oni file?"
            return DeviceError(f"{self._label}: OpenNI2 cannot open this recording ({why})")
        try:
            uris = [_text(u) for u in self._openni2.Device.enumerate_uris()]
        except OpenNIError:
            uris = []
        present = ", ".join(f"openni:{u}" for u in uris) if uris else "none"
        return DeviceError(f"cannot open OpenNI2 device {self._label} ({text}); devices "
                           f"present: {present} (OpenNI2's own test device is openni:Dummy)")

    def _offered(self, sensor_type) -> list[Mode]:
        info = self._device.get_sensor_info(sensor_type)
        if info is None:
            return []
        return [Mode(int(m.resolutionX), int(m.resolutionY), int(m.fps), int(m.pixelFormat))
                for m in info.videoModes]

    def _current(self, stream) -> Mode:
        vm = stream.get_video_mode()
        return Mode(int(vm.resolutionX), int(vm.resolutionY), int(vm.fps), int(vm.pixelFormat))

    def _apply(self, stream, mode: Mode) -> Mode:
        from openni.utils import OpenNIError
        current = self._current(stream)
        if current != mode and not self.is_file:
            try:
                stream.set_video_mode(self._openni2.VideoMode(
                    resolutionX=mode.width, resolutionY=mode.height, fps=mode.fps,
                    pixelFormat=mode.pixel_format))
            except OpenNIError as exc:
                raise DeviceError(f"{self._label} refuses video mode {mode}: {_one_line(exc)}") from None
            current = self._current(stream)
        return current

    def _setup_depth(self, wanted: Mode) -> Mode:
        offered = self._offered(self._openni2.SENSOR_DEPTH)
        if self.is_file:
            mode = self._current(self._depth)
        else:
            mode = nearest_mode(wanted, offered, DEPTH_FORMATS)
            if mode is None:
                raise DeviceError(f"{self._label} offers no depth mode in mm or 100 um "
                                  f"(offered: {', '.join(map(str, offered)) or 'none'})")
            mode = self._apply(self._depth, mode)
        if mode.pixel_format not in DEPTH_FORMATS:
            raise DeviceError(f"{self._label}: depth is {mode}, not in mm or 100 um")
        return mode

    def _setup_colour(self, depth_mode: Mode) -> Mode | None:
        openni2 = self._openni2
        if not self._device.has_sensor(openni2.SENSOR_COLOR):
            self.meta["colour"] = "no colour sensor"
            return None
        stream = self._device.create_color_stream()
        if self.is_file:
            if stream.get_number_of_frames() <= 0:
                stream.close()
                self.meta["colour"] = "no colour frames in the file"
                return None
            mode = self._current(stream)
        else:
            wanted = Mode(depth_mode.width, depth_mode.height, depth_mode.fps)
            mode = nearest_mode(wanted, self._offered(openni2.SENSOR_COLOR), COLOUR_FORMATS)
            if mode is None:
                stream.close()
                self.meta["colour"] = "no colour mode in RGB888, YUV422, YUYV or JPEG"
                return None
            mode = self._apply(stream, mode)
        if mode.pixel_format not in COLOUR_FORMATS:
            stream.close()
            self.meta["colour"] = f"colour is {mode}, which is not converted"
            return None
        self._colour = stream
        self.meta["colour_mode"] = str(mode)
        if (mode.width, mode.height) != (depth_mode.width, depth_mode.height):
            self.meta["colour"] = (f"{mode.width}x{mode.height} resized to the "
                                   f"{depth_mode.width}x{depth_mode.height} depth grid")
        return mode

    def _setup_registration(self, has_colour: bool) -> bool:
        openni2 = self._openni2
        from openni.utils import OpenNIError
        if not has_colour:
            self.meta["registration"] = "none (no colour)"
            return False
        if self.is_file:
            self.meta["registration"] = "as recorded"
            return False
        mode = openni2.IMAGE_REGISTRATION_DEPTH_TO_COLOR
        try:
            if self._device.is_image_registration_mode_supported(mode):
                self._device.set_image_registration_mode(mode)
                self.meta["registration"] = "depth to colour"
                return True
        except OpenNIError as exc:
            self.meta["registration"] = f"off (the device refused: {_one_line(exc)})"
            return False
        self.meta["registration"] = "off (not supported by the device)"
        return False

    def _setup_mirroring(self, stream, name: str) -> bool:
        """Turn mirroring off; True when frames come mirrored anyway and are flipped here."""
        from openni.utils import OpenNIError
        key = f"mirroring_{name}"
        if not self.is_file:
            try:
                stream.set_mirroring_enabled(False)
                self.meta[key] = "off"
                return False
            except OpenNIError:
                pass
        try:
            mirrored = stream.get_mirroring_enabled()
        except OpenNIError:
            self.meta[key] = "no mirroring property (frames as the device sends them)"
            return False
        self.meta[key] = "on in the device, undone here" if mirrored else "off"
        return bool(mirrored)

    def _intrinsics(self, depth_mode: Mode, registered: bool) -> Intrinsics:
        from openni.utils import OpenNIError
        # Registered depth sits on the colour camera's pixel grid: its field of view applies.
        stream = self._colour if registered and self._colour is not None else self._depth
        try:
            hfov, vfov = stream.get_horizontal_fov(), stream.get_vertical_fov()
            if not (0 < hfov < math.pi and 0 < vfov < math.pi):
                raise ValueError
            source = f"field of view reported by the {'colour' if stream is self._colour else 'depth'} stream"
        except (OpenNIError, ValueError):
            hfov, vfov = KINECT_V1_HFOV_RAD, KINECT_V1_VFOV_RAD
            source = "nominal Kinect v1 field of view 58.5 x 45.6 deg (the device reports none)"
        self.meta["intrinsics_source"] = source
        self.meta["fov_deg"] = [math.degrees(hfov), math.degrees(vfov)]
        self.meta["depth_mode"] = str(depth_mode)
        return intrinsics_from_fov(depth_mode.width, depth_mode.height, hfov, vfov)

    # -- streaming --------------------------------------------------------------------------
    def frames(self) -> Iterator[Frame]:
        if self._closed:
            raise DeviceError(f"{self._label} is closed")
        if self._started:
            raise InputError(f"{self._label}: frames() can be iterated once")
        self._start()

        def wedged() -> None:
            if self._pump is not None and self._pump.is_alive() and self._pump_in_call():
                openni_runtime.mark_wedged()
        yield from self._queue.drain(self.first_frame_timeout_s, self.frame_timeout_s,
                                     self._silence_text, wedged)

    def _silence_text(self, delivered: int, waited_s: float) -> str:
        if self.is_file:
            return (f"{self._label}: the OpenNI2 file player delivered no frame for {waited_s:g} s "
                    f"after {delivered} of {self.n_frames} depth frames")
        if delivered == 0:
            return (f"{self._label} opened but sent no frame within {waited_s:g} s: check its "
                    "USB connection and power, and that no other program holds it")
        return (f"{self._label} stopped sending frames (none for {waited_s:g} s after "
                f"{delivered} frames): unplugged, or its driver stalled")

    def _start(self) -> None:
        from openni.utils import OpenNIError
        self._started = True
        try:
            self._depth.start()
            if self._colour is not None:
                self._colour.start()
        except OpenNIError as exc:
            raise DeviceError(f"{self._label}: streams do not start ({_one_line(exc)})") from None
        if not self.is_file:
            self._listen_for_unplug()
        self._in_call_since = None
        self._pump = threading.Thread(target=self._run_pump, name="openni-pump", daemon=True)
        self._pump.start()

    def _listen_for_unplug(self) -> None:
        from openni.utils import OpenNIError
        openni2 = self._openni2
        uri = self.meta["device"]["uri"]
        label, post = self._label, self._post

        class Listener(openni2.DeviceListener):
            def on_disconnected(self, devinfo):
                error = disconnect_error(devinfo.uri, uri, label)
                if error is not None:
                    post(error, urgent=True)
        try:
            self._listener = Listener()
        except OpenNIError as exc:      # no unplug events: the frame timeout still catches it
            self._listener = None
            self.meta["unplug_events"] = f"unavailable ({_one_line(exc)})"

    def _pump_in_call(self) -> bool:
        since = self._in_call_since
        return since is not None and time.monotonic() - since > 2 * POLL_S + 1.0

    def _post(self, item, urgent: bool = False) -> None:
        """Queue a frame, the end of the file or an error for `frames()` (see FrameQueue)."""
        self._queue.post(item, urgent=urgent, stop=self._stop, poll_s=POLL_S)

    def _run_pump(self) -> None:
        try:
            self._pump_loop()
        except DeviceError as exc:
            self._post(exc, urgent=True)
        except Exception as exc:        # any runtime failure ends the stream with one clear line
            self._post(DeviceError(f"{self._label}: OpenNI2 read failed ({_one_line(exc)})"),
                       urgent=True)

    def _pump_loop(self) -> None:
        """The runtime-bound loop: wait, read, convert the bytes, hand over to the assembler."""
        openni2 = self._openni2
        depth, colour = self._depth, self._colour
        streams = [depth] + ([colour] if colour is not None else [])
        mode = self._depth_mode
        assembler = FrameAssembler(
            mode.width, mode.height, StampClock(1e6, 1.0 / (mode.fps or 30), rebase_after_s=1.0),
            colour=colour is not None, is_file=self.is_file, colour_grace_s=COLOUR_GRACE_S,
            mirror_depth=self._mirror_flip.get("depth", False),
            mirror_colour=self._mirror_flip.get("colour", False), label=self._label)
        while not self._stop.is_set():
            self._in_call_since = time.monotonic()
            ready = openni2.wait_for_any_stream(streams, POLL_S)
            if ready is None:
                self._in_call_since = None
                continue
            frame = ready.read_frame()
            self._in_call_since = None
            try:
                f = frame._frame
                buf = _frame_bytes(f)
                fmt = int(f.videoMode.pixelFormat)
                if ready is colour:
                    assembler.colour(colour_to_rgb(buf, int(f.width), int(f.height), int(f.stride), fmt))
                    continue
                depth_mm = depth_to_mm(buf, int(f.width), int(f.height), int(f.stride), fmt)
                ts_us, frame_index = int(f.timestamp), int(f.frameIndex)
            finally:
                frame.close()
            out = assembler.depth(depth_mm, ts_us, time.monotonic())
            if assembler.colour_given_up and colour is not None:
                colour.stop()
                streams, colour = [depth], None
            self.meta.update(assembler.stats.notes)
            if out is not None:
                self._post(out)
            if self.is_file and self.n_frames and frame_index >= self.n_frames:
                self._post(END)
                return

    # -- closing ----------------------------------------------------------------------------
    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._pump is not None:
            self._pump.join(timeout=2 * POLL_S + 2.0)
            if self._pump.is_alive():
                # The pump is stuck inside the runtime: tearing streams down under it would
                # crash. Leave the runtime alone; see openni_runtime.mark_wedged.
                openni_runtime.mark_wedged()
        if not openni_runtime.is_wedged():
            # Bounded too: stopping the streams of a device that has just gone can block.
            worker = threading.Thread(target=self._teardown_quietly, name="openni-teardown",
                                      daemon=True)
            worker.start()
            worker.join(timeout=TEARDOWN_TIMEOUT_S)
            if worker.is_alive():
                openni_runtime.mark_wedged()
        if self._temp_dir is not None:
            shutil.rmtree(self._temp_dir, ignore_errors=True)
            self._temp_dir = None

    def _teardown_quietly(self) -> None:
        from openni.utils import OpenNIError
        try:
            self._teardown()
        except (OpenNIError, DeviceError, OSError) as exc:
            # The frames are delivered; a failed release is noted, not raised.
            self.meta["teardown_error"] = _one_line(exc)

    def _teardown(self) -> None:
        from openni.utils import OpenNIError
        if self._listener is not None:
            try:
                self._listener.unregister()
            except OpenNIError:
                pass
            self._listener = None
        streams = [s for s in (self._depth, self._colour) if s is not None]
        for s in streams:
            try:
                s.stop()
            except OpenNIError:
                pass
        if streams and self._started:
            time.sleep(STOP_GRACE_S)
        for s in streams:
            try:
                s.close()
            except OpenNIError:
                pass
        self._depth = self._colour = None
        if self._device is not None:
            try:
                self._device.close()
            except OpenNIError:
                pass
            self._device = None
        if self._openni2 is not None:
            self._openni2 = None
            openni_runtime.release()


# -- factories named by the sources registry ------------------------------------------------
def _options(options: dict[str, Any]) -> dict[str, Any]:
    known = ("mode", "colour", "frame_timeout_s", "first_frame_timeout_s")
    out = {k: options[k] for k in known if options.get(k) is not None}
    if "color" in options and options["color"] is not None and "colour" not in out:
        out["colour"] = bool(options["color"])
    return out


def open_uri(uri: str, **options: Any) -> OpenNISource:
    """`--source openni:URI`: the OpenNI2 device with that URI (e.g. `Dummy`)."""
    return OpenNISource(uri, is_file=False, **_options(options))


def open_first_device(**options: Any) -> OpenNISource:
    """`--source kinect`: the first OpenNI2 device the runtime lists."""
    openni2 = openni_runtime.acquire()
    try:
        uris = [_text(u) for u in openni2.Device.enumerate_uris()]
    finally:
        openni_runtime.release()
    if not uris:
        drivers = openni_runtime.drivers_dir()
        names = ", ".join(openni_runtime.driver_names()) or "none"
        raise DeviceError("no OpenNI2 device found: " +
                          NO_DEVICE_CHECKS.format(drivers=drivers, names=names))
    return OpenNISource(uris[0], is_file=False, label=f"kinect (openni:{uris[0]})",
                        **_options(options))


def open_oni(path: str, **options: Any) -> OpenNISource:
    """`--source FILE.oni`: an OpenNI2 recording played through the runtime's file driver."""
    layout = openni_oni.scan(path)
    plan = openni_oni.repair_plan(layout)
    opts = {k: v for k, v in _options(options).items() if k != "mode"}
    if not plan:
        return OpenNISource(str(Path(path).resolve()), is_file=True, label=str(path), **opts)
    folder = Path(tempfile.mkdtemp(prefix="tracker-oni-"))
    try:
        copy = openni_oni.repaired_copy(layout, plan, folder)
        note = ("played from a temporary copy with an xnCropping property added to "
                f"{len(plan)} stream(s): OpenNI2 2.2's player drops every frame of a stream "
                "recorded without one (e.g. from its DummyDevice)")
        return OpenNISource(str(copy), is_file=True, label=str(path), temp_dir=folder,
                            oni_note=note, **opts)
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise
