"""Camera frame assembly with no device in it: clocks, mirroring, colour pairing and the read-ahead queue."""

# Every camera source (OpenNI2, libfreenect, RealSense) feeds what its runtime hands over
# into these pure parts, so their behaviour is tested on arrays; the device-bound loops stay
# a few lines that read, convert and call FrameAssembler.depth / .colour.

from __future__ import annotations

import queue
from dataclasses import dataclass, field

import numpy as np

from ..errors import DeviceError
from ..recording import Frame


class StampClock:
    """Device timestamps (integer ticks at `tick_hz`) -> strictly rising seconds.

    `wrap_ticks`: the counter's modulus (a Kinect v1 stamps frames with a 32-bit count of a
    60 MHz clock, which wraps every 71.6 s): a step back of more than half of it is a wrap.
    A step back of more than `rebase_after_s` otherwise is a reset (device re-opened, an
    OpenNI2 driver restarting its clock) and is re-based onto the running clock one frame
    period later; a repeated or slightly earlier stamp is a duplicate (None: drop it).
    """

    def __init__(self, tick_hz: float, period_s: float, wrap_ticks: int | None = None,
                 rebase_after_s: float = 1.0):
        self.tick_hz = float(tick_hz)
        self.period_ticks = max(1, int(round(period_s * tick_hz)))
        self.wrap_ticks = wrap_ticks
        self.rebase_after_ticks = int(rebase_after_s * tick_hz)
        self.offset_ticks = 0
        self.last_ticks: int | None = None
        self.rebases = 0
        self.wraps = 0

    def stamp(self, ticks: int) -> float | None:
        """Seconds for a frame stamped `ticks`, or None for a duplicate."""
        ticks = int(ticks)
        t = ticks + self.offset_ticks
        last = self.last_ticks
        if last is not None and t <= last:
            back = last - t
            if self.wrap_ticks is not None and back > self.wrap_ticks // 2:
                self.offset_ticks += self.wrap_ticks * ((back + self.wrap_ticks // 2) // self.wrap_ticks)
                self.wraps += 1
                t = ticks + self.offset_ticks
            elif back > self.rebase_after_ticks:
                self.offset_ticks = last + self.period_ticks - ticks
                self.rebases += 1
                t = ticks + self.offset_ticks
            else:
                return None
        self.last_ticks = t
        return t / self.tick_hz


@dataclass
class AssemblyStats:
    """What the assembler did, for a source's `meta`."""

    duplicates: int = 0
    waiting_for_colour: int = 0
    notes: dict = field(default_factory=dict)


class FrameAssembler:
    """Depth and colour images in, `Frame`s out: one per depth image, colour paired.

    Depth is (H, W) uint16 mm, colour (h, w, 3) uint8 RGB; `mirror_*` flips a stream that
    the device will not un-mirror, colour of another size is resized onto the depth grid.
    Colour is in every frame or in none: depth before the first colour image is held back,
    for at most `colour_grace_s` of a live device (a file waits for it) after which the
    colour is given up (`colour_given_up`, the caller stops the stream) and depth flows
    alone. `now_s` is any monotonic clock, passed in so tests can step it.
    """

    def __init__(self, width: int, height: int, clock: StampClock, *, colour: bool = False,
                 is_file: bool = False, colour_grace_s: float = 1.0, mirror_depth: bool = False,
                 mirror_colour: bool = False, label: str = "camera"):
        self.width, self.height = int(width), int(height)
        self.clock = clock
        self.colour_expected = bool(colour)
        self.is_file = bool(is_file)
        self.colour_grace_s = float(colour_grace_s)
        self.mirror_depth, self.mirror_colour = bool(mirror_depth), bool(mirror_colour)
        self.label = label
        self.latest_rgb: np.ndarray | None = None
        self.first_depth_at_s: float | None = None
        self.colour_given_up = False
        self.stats = AssemblyStats()

    def colour(self, rgb: np.ndarray) -> None:
        """A colour image (h, w, 3) uint8 RGB; kept for the next depth image."""
        if not self.colour_expected:
            return
        if self.mirror_colour:
            rgb = rgb[:, ::-1]
        if rgb.shape[:2] != (self.height, self.width):
            import cv2
            rgb = cv2.resize(np.ascontiguousarray(rgb), (self.width, self.height),
                             interpolation=cv2.INTER_LINEAR)
        self.latest_rgb = np.ascontiguousarray(rgb)

    def depth(self, depth_mm: np.ndarray, ticks: int, now_s: float) -> Frame | None:
        """A depth image (H, W) uint16 mm stamped `ticks`; the Frame to deliver, or None."""
        if depth_mm.shape != (self.height, self.width):
            raise DeviceError(f"{self.label}: a depth frame of {depth_mm.shape[1]}x"
                              f"{depth_mm.shape[0]} in a {self.width}x{self.height} stream")
        if self.mirror_depth:
            depth_mm = np.ascontiguousarray(depth_mm[:, ::-1])
        if self.first_depth_at_s is None:
            self.first_depth_at_s = now_s
        if self.colour_expected and self.latest_rgb is None:
            if self.is_file or now_s - self.first_depth_at_s <= self.colour_grace_s:
                self.stats.waiting_for_colour += 1
                return None
            # A live colour stream that never starts must not hold depth back.
            self.colour_expected = False
            self.colour_given_up = True
            self.stats.notes["colour"] = "the colour stream sent no frame; depth only"
        t_s = self.clock.stamp(ticks)
        if t_s is None:
            self.stats.duplicates += 1
            return None
        if self.clock.rebases:
            self.stats.notes["timestamp_rebases"] = self.clock.rebases
        if self.clock.wraps:
            self.stats.notes["timestamp_wraps"] = self.clock.wraps
        return Frame(0, t_s, depth_mm, self.latest_rgb if self.colour_expected else None)


class FrameQueue:
    """The read-ahead between a device thread and `frames()`.

    A file (`lossless`) blocks the producer until there is room, so no frame is lost; a
    live camera keeps the newest `maxsize` items and drops the oldest (counted in
    `dropped`, unless the item posted is `urgent`: an error or the end, never dropped).
    """

    def __init__(self, maxsize: int, lossless: bool):
        self._q: queue.Queue = queue.Queue(maxsize=maxsize)
        self.lossless = lossless
        self.dropped = 0

    def post(self, item, *, urgent: bool = False, stop=None, poll_s: float = 0.1) -> bool:
        """Queue `item`; False when `stop` (an Event) was set before room was found."""
        if self.lossless:
            while stop is None or not stop.is_set():
                try:
                    self._q.put(item, timeout=poll_s)
                    return True
                except queue.Full:
                    continue
            return False
        while True:
            try:
                self._q.put_nowait(item)
                return True
            except queue.Full:
                try:
                    self._q.get_nowait()        # live: the oldest frame is the one to lose
                    if not urgent:
                        self.dropped += 1
                except queue.Empty:
                    pass

    def get(self, timeout_s: float):
        """The next item; raises queue.Empty after `timeout_s`."""
        return self._q.get(timeout=timeout_s)

    def drain(self, first_timeout_s: float, timeout_s: float, silence, on_silence=None):
        """Yield the queued frames, numbered from 0, until END; re-raise what the producer posted.

        No item for `first_timeout_s` (then `timeout_s` after the first frame) raises
        DeviceError(silence(frames_delivered, seconds_waited)); `on_silence()` runs first (a
        source marks a wedged runtime there).
        """
        index, wait_s = 0, first_timeout_s
        while True:
            try:
                item = self._q.get(timeout=wait_s)
            except queue.Empty:
                if on_silence is not None:
                    on_silence()
                raise DeviceError(silence(index, wait_s)) from None
            if item is END:
                return
            if isinstance(item, BaseException):
                raise item
            item.index = index
            index += 1
            wait_s = timeout_s
            yield item


class EndOfStream:
    """Posted after the last frame of a file."""


END = EndOfStream()
