"""UDP endpoints of spec/messages.md: a non-blocking 28-byte publisher, the receiver rules, a receiver thread."""

from __future__ import annotations

import logging
import socket
import threading
from typing import Any, Callable

from ..errors import InputError
from .messages import MessageError, Reading, decode_udp, encode_udp

log = logging.getLogger("tracker.transport.udp")

SEQ_MODULUS = 2**32
_HALF = 2**31
DROP_KINDS = ("length", "magic", "crc", "field", "stale")


def parse_hostport(text: str, *, allow_port_zero: bool = False) -> tuple[str, int]:
    """'127.0.0.1:9870', 'localhost:9870' or '[::1]:9870' -> (host, port); bad text -> InputError."""
    hint = f"bad address {text!r}: expected HOST:PORT, e.g. 127.0.0.1:9870"
    text = text.strip()
    host, sep, port_text = text.rpartition(":")
    if not sep or not host or not port_text.isdigit():
        raise InputError(hint)
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    elif ":" in host:  # a bare IPv6 address is ambiguous with its port
        raise InputError(f"{hint} (write an IPv6 address in brackets, [::1]:9870)")
    port = int(port_text)
    if not (0 if allow_port_zero else 1) <= port <= 65535:
        raise InputError(f"bad address {text!r}: port {port} is outside 1..65535")
    if not host:
        raise InputError(hint)
    return host, port


def _resolve(host: str, port: int) -> tuple[int, tuple]:
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
    except socket.gaierror as exc:
        raise InputError(f"cannot resolve UDP host {host!r}: {exc.strerror}") from None
    family, _, _, _, sockaddr = infos[0]
    return family, sockaddr


class UdpSender:
    """Sends datagrams to every target; never blocks, never raises.

    Targets are resolved once here (no DNS in the frame loop). A send that would block (socket
    buffer full) or fails is dropped and counted; each target's first failure is logged once.
    `counts`: sent, dropped (buffer full), error; `target_counts[(host, port)]` the same per target.
    """

    def __init__(self, targets: list[tuple[str, int]]):
        self.targets = [(h, int(p)) for h, p in targets]
        self._dest: list[tuple[tuple[str, int], socket.socket, tuple]] = []
        self._sockets: dict[int, socket.socket] = {}
        try:
            for target in self.targets:
                family, sockaddr = _resolve(*target)
                if family not in self._sockets:
                    sock = socket.socket(family, socket.SOCK_DGRAM)
                    sock.setblocking(False)
                    self._sockets[family] = sock
                self._dest.append((target, self._sockets[family], sockaddr))
        except BaseException:
            self.close()
            raise
        self.counts = {"sent": 0, "dropped": 0, "error": 0}
        self.target_counts = {t: {"sent": 0, "dropped": 0, "error": 0} for t in self.targets}
        # Why the last send to any target failed (None after a send that went out to all).
        self.last_error: str | None = None

    def send(self, datagram: bytes) -> None:
        """Send one encoded datagram (a reading's, a pose's HHP1, a valve command) to every target."""
        failed = None
        for target, sock, sockaddr in self._dest:
            per = self.target_counts[target]
            try:
                sock.sendto(datagram, sockaddr)
            except BlockingIOError:
                kind = "dropped"
            except OSError as exc:  # e.g. ECONNREFUSED reported from an earlier send, ENETUNREACH
                kind = "error"
                failed = exc.strerror or str(exc)
                if per["error"] == 0:
                    log.warning("UDP %s:%d: send failed (%s); further failures are only counted",
                                target[0], target[1], exc.strerror or exc)
            else:
                kind = "sent"
            per[kind] += 1
            self.counts[kind] += 1
        self.last_error = failed

    def close(self) -> None:
        for sock in self._sockets.values():
            sock.close()
        self._sockets.clear()
        self._dest = []

    def __enter__(self):
        return self

    def __exit__(self, *_exc) -> None:
        self.close()


class UdpPublisher(UdpSender):
    """Sends each Reading as one 28-byte datagram (spec/messages.md) to every target, as UdpSender."""

    def publish(self, reading: Reading) -> None:
        self.send(encode_udp(reading))


def seq_newer(seq: int, last: int) -> bool:
    """Serial-number order on uint32 (RFC 1982): True when `seq` comes after `last`, across the wrap."""
    return 0 < (seq - last) % SEQ_MODULUS < _HALF


class SeqFilter:
    """The receiver rules of spec/messages.md, pure: decode, then drop anything not newer than the last.

    `accept(datagram)` returns the Reading, or None with `last_error` (a MessageError whose kind
    is length, magic, crc, field or stale) saying why. `counts` has accepted and each drop kind.

    A tracker that restarts counts `seq` from 0 again, which the plain rule would drop as stale
    until it passed the old count (minutes at 30 Hz). So after `resync_after` consecutive stale
    datagrams that are in order among themselves, the filter follows the new stream and counts
    a `resync`; a replay mixed into a live stream never reaches that many in a row. Only `seq`
    decides, as the spec says: a sender's `t` is its capture time, which a restarted tracker
    replaying the same recording sends again (a rule on `t` never followed its second run).
    """

    def __init__(self, resync_after: int = 15, decode: Callable[[bytes], Any] = decode_udp):
        if resync_after < 1:
            raise ValueError("resync_after must be >= 1")
        self.resync_after = resync_after
        self._decode = decode
        self.last_seq: int | None = None
        self.last_error: MessageError | None = None
        self.counts: dict[str, int] = {"accepted": 0, **{k: 0 for k in DROP_KINDS}, "resync": 0}
        self._run_last: int | None = None  # newest seq of the current run of stale datagrams
        self._run_len = 0

    def accept(self, datagram: bytes) -> Reading | None:
        """The decoded message (a Reading, or whatever `decode` returns: it needs `seq`), or None."""
        try:
            reading = self._decode(datagram)
        except MessageError as exc:
            return self._drop(exc)
        seq = reading.seq
        if self.last_seq is not None and not seq_newer(seq, self.last_seq):
            if self._run_last is not None and seq_newer(seq, self._run_last):
                self._run_len += 1
                self._run_last = seq
            else:
                self._run_len = 1
                self._run_last = seq
            if self._run_len < self.resync_after:
                kind = "late" if seq != self.last_seq else "duplicated"
                return self._drop(MessageError(
                    "stale", f"{kind} seq {seq} (last accepted {self.last_seq})"))
            self.counts["resync"] += 1
            log.warning("UDP seq went back from %d to %d for %d datagrams in a row: "
                        "following the new stream (sender restarted?)",
                        self.last_seq, seq, self._run_len)
        self._run_last, self._run_len = None, 0
        self.last_seq = seq
        self.last_error = None
        self.counts["accepted"] += 1
        return reading

    def _drop(self, exc: MessageError) -> None:
        self.last_error = exc
        self.counts[exc.kind] += 1
        return None


class DatagramReceiver:
    """A bound UDP socket and a thread that calls `on_datagram(bytes)` for each datagram.

    `port` is the bound port (pass port 0 to let the system choose). An exception from
    `on_datagram` is logged once and counted as `counts["handler"]`, and reception goes on.
    At most `max_size` bytes of a datagram are read (longer ones arrive truncated to it).
    """

    _POLL_S = 0.1  # how often the thread looks for close(); a blocked recv cannot be woken portably

    def __init__(self, host: str, port: int, on_datagram: Callable[[bytes], None], *,
                 max_size: int = 65536, name: str = "udp-rx"):
        self.on_datagram = on_datagram
        if not hasattr(self, "counts"):
            self.counts: dict[str, int] = {}
        self.counts.setdefault("handler", 0)
        family, sockaddr = _resolve(host, port)
        self._sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            self._sock.bind(sockaddr)
        except OSError as exc:
            self._sock.close()
            raise InputError(f"cannot receive UDP on {host}:{port}: {exc.strerror or exc}") from None
        self._sock.settimeout(self._POLL_S)
        self.host, self.port = host, self._sock.getsockname()[1]
        self._max = max_size
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"{name}-{self.port}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        buf = bytearray(self._max)
        while not self._stop.is_set():
            try:
                n = self._sock.recv_into(buf)
            except TimeoutError:
                continue
            except OSError:
                if self._stop.is_set():
                    return
                continue
            try:
                self.on_datagram(bytes(buf[:n]))
            except Exception as exc:  # noqa: BLE001 -- a consumer bug must not kill reception
                self.counts["handler"] += 1
                if self.counts["handler"] == 1:
                    log.exception("UDP :%d: handler failed (%s); further failures are only counted",
                                  self.port, exc)

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(2 * self._POLL_S + 1.0)
        self._sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *_exc) -> None:
        self.close()


class UdpReceiver(DatagramReceiver):
    """Calls `handler(reading)` for each height datagram SeqFilter accepts, on a receiver thread.

    `on_drop(error)` gets the MessageError of each dropped datagram; the first of each kind is
    logged once. Handler and on_drop run on the receiver thread; an exception from them is
    logged once and counted as `handler`, and reception goes on.
    """

    def __init__(self, host: str, port: int, handler: Callable[[Reading], None],
                 on_drop: Callable[[MessageError], None] | None = None, *,
                 resync_after: int = 15):
        self.handler, self.on_drop = handler, on_drop
        self.filter = SeqFilter(resync_after)
        self._logged: set[str] = set()
        self.counts = self.filter.counts
        super().__init__(host, port, self._on_datagram, name="udp-rx")

    def _on_datagram(self, datagram: bytes) -> None:
        reading = self.filter.accept(datagram)
        if reading is not None:
            self.handler(reading)
            return
        err = self.filter.last_error
        if err.kind not in self._logged:
            self._logged.add(err.kind)
            log.warning("UDP :%d: dropped a datagram (%s: %s); further %s drops are "
                        "only counted", self.port, err.kind, err, err.kind)
        if self.on_drop is not None:
            self.on_drop(err)
