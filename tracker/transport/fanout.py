"""The Publisher protocol and FanOut: one reading to several transports, none of which can stall another."""

from __future__ import annotations

import logging
import threading
from collections import deque
from typing import Protocol, Sequence, runtime_checkable

from .messages import Reading

log = logging.getLogger("tracker.transport")

# A live tracker's mailbox per transport: 4 readings (133 ms at 30 Hz) ride out a sending
# thread that the scheduler kept waiting, which a one-slot mailbox turned into lost readings
# on a loaded machine; a transport stuck for longer still loses the oldest, never the newest.
LIVE_MAILBOX = 4


@runtime_checkable
class Publisher(Protocol):
    """Anything that sends a Reading somewhere: ZenohPublisher, UdpPublisher, FanOut itself."""

    def publish(self, reading: Reading) -> None: ...

    def close(self) -> None: ...


class _Lane:
    """One transport behind a mailbox of `depth` readings and its own thread.

    The caller only appends to the mailbox, so a transport that blocks costs the caller
    nothing; when the mailbox is full the oldest reading is dropped and counted as `overrun`
    (a controller wants the freshest height, not a backlog of stale ones).
    """

    def __init__(self, name: str, publisher: Publisher, counts: dict[str, int], depth: int):
        self.name, self.publisher, self.counts = name, publisher, counts
        self._cv = threading.Condition()
        self._pending: deque[Reading] = deque(maxlen=depth)
        self._stop = False
        self._thread = threading.Thread(target=self._run, name=f"fanout-{name}", daemon=True)
        self._thread.start()

    def offer(self, reading: Reading) -> None:
        with self._cv:
            if len(self._pending) == self._pending.maxlen:
                self.counts["overrun"] += 1
            self._pending.append(reading)
            self._cv.notify()

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._pending and not self._stop:
                    self._cv.wait()
                if not self._pending:  # stopping, nothing left to send
                    return
                reading = self._pending.popleft()
            _send(self.name, self.publisher, reading, self.counts)

    def close(self, timeout_s: float) -> bool:
        """Stop after the pending reading; False if the transport is still stuck after `timeout_s`."""
        with self._cv:
            self._stop = True
            self._cv.notify()
        self._thread.join(timeout_s)
        return not self._thread.is_alive()


def _send(name: str, publisher: Publisher, reading: Reading, counts: dict[str, int]) -> None:
    try:
        publisher.publish(reading)
    except Exception as exc:  # noqa: BLE001 -- a transport's failure must never reach the frame loop
        counts["error"] += 1
        if counts["error"] == 1:
            log.warning("%s: publish failed (%s: %s); further failures are only counted",
                        name, type(exc).__name__, exc)
    else:
        counts["published"] += 1


class FanOut:
    """Publish each reading on every transport; a failing or slow one never stalls the rest.

    `threaded=True` (default) gives each transport its own thread and a mailbox of `depth`
    readings (default 1: only the freshest waits), so `publish` returns after a few
    microseconds whatever the transports do. A caller that publishes faster than real time
    (a virtual-clock loop) wants `threaded=False`, or a larger `depth`. `threaded=False`
    calls them in turn on the caller's thread (for transports known not to block, or for a
    single-threaded virtual-clock loop); exceptions are still contained per transport.
    Each transport's first error is logged once; all are counted in `counts[name]`:
    published, error, overrun (readings replaced before a busy transport took them).
    """

    def __init__(self, publishers: Sequence[Publisher] | dict[str, Publisher], *,
                 threaded: bool = True, depth: int = 1):
        if depth < 1:
            raise ValueError("depth must be >= 1")
        if not isinstance(publishers, dict):
            publishers = {f"{type(p).__name__}#{i}": p for i, p in enumerate(publishers)}
        self.publishers: dict[str, Publisher] = dict(publishers)
        self.counts: dict[str, dict[str, int]] = {
            name: {"published": 0, "error": 0, "overrun": 0} for name in self.publishers}
        self._lanes = ([_Lane(n, p, self.counts[n], depth) for n, p in self.publishers.items()]
                       if threaded else None)
        self._closed = False

    def publish(self, reading: Reading) -> None:
        if self._closed:
            return
        if self._lanes is not None:
            for lane in self._lanes:
                lane.offer(reading)
        else:
            for name, publisher in self.publishers.items():
                _send(name, publisher, reading, self.counts[name])

    def close(self, timeout_s: float = 1.0) -> None:
        """Flush pending readings, then close every transport (a stuck one is left behind, logged)."""
        if self._closed:
            return
        self._closed = True
        stuck = set()
        for lane in self._lanes or ():
            if not lane.close(timeout_s):
                stuck.add(lane.name)
                log.warning("%s: still blocked in publish after %.1f s; abandoning it",
                            lane.name, timeout_s)
        for name, publisher in self.publishers.items():
            if name in stuck:
                continue
            try:
                publisher.close()
            except Exception as exc:  # noqa: BLE001 -- closing one must not keep the others open
                log.warning("%s: close failed (%s: %s)", name, type(exc).__name__, exc)

    def __enter__(self) -> "FanOut":
        return self

    def __exit__(self, *_exc) -> None:
        self.close()
