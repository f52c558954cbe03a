"""Valve drivers by spec string: `sim` (the twin), `sim:zenoh[:KEY]`, `udp:HOST:PORT`, `null`.

The `udp:HOST:PORT` datagram, for an embedded valve board such as the paper's myRIO: one per
controller step (0.1 s) and the same command again every 40 ms between steps (a keepalive,
with its own seq and t), 44 bytes, network byte order, Python `struct` format `!4sIdfffB3xQI`:

    bytes  field      meaning
    0-3    magic      b"VLV2"
    4-7    seq        uint32, +1 per command from 0 (wraps at 2^32); drop one not newer
    8-15   t          float64, the controller's clock when it sent the command, seconds (Unix)
    16-19  inflate    float32, inflate valve opening, 0..1 of its span (4..20 mA: 4 + 16 x)
    20-23  deflate    float32, deflate valve opening, 0..1 of its span
    24-27  u          float32, the signed command in the model's units (inflate - deflate, scaled)
    28     flags      uint8: bit 0 hold (both valves shut, no air in or out), bit 1 fault
    29-31  padding    zero
    32-39  commander  uint64, the sending controller's random id (non-zero, new per process)
    40-43  crc        uint32, zlib.crc32 of bytes 0-39

At most one of inflate/deflate is non-zero. A board follows one commander (control/lease.py):
the first one heard holds a lease that each of its commands renews for 0.2 s; commands of
any other commander are refused while it lasts. A command whose `t` is more than 1 s from the
board's clock, or whose seq is not newer than its commander's last, is a replay and is
dropped (so controller and board need clocks within a second: same host, or NTP). A board
should shut both valves (hold) when no valid datagram of its commander has come for 0.2 s,
the lease (the twin process does, judged 10 ms early): a controller that dies has the valves
on hold within 0.2 s of its last command.
"""

from __future__ import annotations

import logging
import math
import struct
import time
import zlib
from dataclasses import dataclass
from typing import Callable

from ..errors import InputError
from ..transport.messages import MessageError
from .command import ValveCommand
from .lease import new_commander_id
from .params import ModelFile, load_model
from .plant import PlantTwin, RealTimePlant
from .process import VALVE_COMMAND_KEY

log = logging.getLogger("tracker.control.valves")

VALVE_FORMAT = "!4sIdfffB3xQI"
VALVE_MAGIC = b"VLV2"
VALVE_SIZE = struct.calcsize(VALVE_FORMAT)  # 44
_BODY = struct.Struct("!4sIdfffB3xQ")
FLAG_HOLD, FLAG_FAULT = 1, 2
KINDS = ("sim", "sim:zenoh[:KEY]", "udp:HOST:PORT", "null")
DEFAULT_COMMAND_KEY = VALVE_COMMAND_KEY


@dataclass(frozen=True)
class SentCommand:
    """A valve command as it travels: who sent it (commander id), its seq and send time (Unix s)."""

    commander: int
    seq: int
    t_s: float
    command: ValveCommand
    fault: bool = False


def encode_valve(sent: SentCommand) -> bytes:
    """The 44-byte datagram of the module docstring."""
    cmd = sent.command
    flags = (FLAG_HOLD if cmd.hold else 0) | (FLAG_FAULT if sent.fault else 0)
    body = _BODY.pack(VALVE_MAGIC, sent.seq & 0xFFFFFFFF, sent.t_s, cmd.inflate, cmd.deflate,
                      cmd.u, flags, sent.commander & 0xFFFFFFFFFFFFFFFF)
    return body + struct.pack("!I", zlib.crc32(body))


def _check_command(u: float, inflate: float, deflate: float) -> None:
    if not all(math.isfinite(v) for v in (u, inflate, deflate)) or not (0 <= inflate <= 1 and 0 <= deflate <= 1):
        raise MessageError("field", "valve openings must be finite and within 0..1")


def decode_valve(datagram: bytes) -> SentCommand:
    """The command in a datagram; MessageError (length, magic, crc, field)."""
    if len(datagram) != VALVE_SIZE:
        raise MessageError("length", f"valve datagram of {len(datagram)} bytes, expected {VALVE_SIZE}")
    magic, seq, t, inflate, deflate, u, flags, commander, crc = struct.unpack(VALVE_FORMAT, datagram)
    if magic != VALVE_MAGIC:
        raise MessageError("magic", f"bad magic {magic!r}")
    if zlib.crc32(datagram[:40]) != crc:
        raise MessageError("crc", "CRC mismatch")
    _check_command(u, inflate, deflate)
    if commander == 0:
        raise MessageError("field", "commander id 0 is not a commander")
    return SentCommand(commander, seq, t, ValveCommand(u, inflate, deflate, bool(flags & FLAG_HOLD)),
                       bool(flags & FLAG_FAULT))


def command_to_dict(sent: SentCommand) -> dict:
    """The JSON form on the Zenoh command key (same fields as the datagram; commander as hex)."""
    cmd = sent.command
    return {"v": 1, "commander": f"{sent.commander:016x}", "seq": sent.seq, "t": sent.t_s,
            "u": cmd.u, "inflate": cmd.inflate, "deflate": cmd.deflate, "hold": cmd.hold,
            "fault": sent.fault}


def command_from_dict(obj) -> SentCommand:
    """Parse the JSON form; MessageError("field") when it is not one."""
    if not isinstance(obj, dict) or obj.get("v") != 1:
        raise MessageError("field", "not a version-1 valve command object")
    try:
        u, inflate, deflate, t = (float(obj[k]) for k in ("u", "inflate", "deflate", "t"))
        commander = int(obj["commander"], 16)
        seq = obj["seq"]
    except (KeyError, TypeError, ValueError):
        raise MessageError("field", "valve command needs numbers u, inflate, deflate, t, "
                                    "an integer seq and a hex commander") from None
    hold = obj.get("hold")
    if not isinstance(hold, bool) or isinstance(seq, bool) or not isinstance(seq, int) \
            or not 0 <= seq < 2**32 or not 0 < commander < 2**64:
        raise MessageError("field", "valve command needs a boolean hold, a uint32 seq and a "
                                    "non-zero 64-bit commander")
    _check_command(u, inflate, deflate)
    return SentCommand(commander, seq, t, ValveCommand(u, inflate, deflate, hold),
                       bool(obj.get("fault", False)))


@dataclass
class NullValve:
    """Discards every command (counts them)."""

    kind: str = "null"
    sent: int = 0
    last: ValveCommand | None = None

    def write(self, cmd: ValveCommand, fault: bool = False) -> None:
        self.sent += 1
        self.last = cmd

    def close(self) -> None:
        pass


class SimValve:
    """Drives an in-process twin in real time: each write first advances the twin to `clock()`.

    The twin's state is readable (`twin.height_mm`, `twin.state_dict()`); `advance()` brings
    it up to now without a new command (for publishing its state between commands).
    """

    kind = "sim"

    def __init__(self, twin: PlantTwin, clock: Callable[[], float] = time.monotonic):
        self.twin = twin
        self._plant = RealTimePlant(twin, clock)
        self.sent = 0
        self.last: ValveCommand | None = None

    def advance(self) -> None:
        self._plant.advance()

    def write(self, cmd: ValveCommand, fault: bool = False) -> None:
        self._plant.apply(cmd)
        self.sent += 1
        self.last = cmd

    def close(self) -> None:
        pass


class ZenohSimValve:
    """Publishes each command as JSON on `key` for the twin process (tracker-twin)."""

    kind = "sim:zenoh"

    def __init__(self, session, key: str = DEFAULT_COMMAND_KEY, commander: int | None = None):
        from ..transport.zenoh_io import JsonPublisher
        self.key = key
        self.commander = commander if commander is not None else new_commander_id()
        self._pub = JsonPublisher(session, key)
        self.sent = 0
        self.last: ValveCommand | None = None

    def write(self, cmd: ValveCommand, fault: bool = False) -> None:
        self._pub.put(command_to_dict(SentCommand(self.commander, self.sent & 0xFFFFFFFF,
                                                  time.time(), cmd, fault)))
        self.sent += 1
        self.last = cmd

    def close(self) -> None:
        self._pub.close()


class UdpValve:
    """Sends the 44-byte datagram of the module docstring to HOST:PORT; never blocks.

    `counts`: sent, dropped (socket buffer full), error (logged once), as UdpSender.
    `failing_for_s()`: how long the sends have failed in a row here (no route to the board,
    a broadcast address: the board hears nothing), 0 while they go out; `error` says why. (A
    board that is off but routable fails no send: only its watchdog knows.)
    """

    kind = "udp"

    def __init__(self, host: str, port: int, commander: int | None = None,
                 clock: Callable[[], float] = time.monotonic):
        from ..transport.udp_io import UdpSender
        self.commander = commander if commander is not None else new_commander_id()
        self.target = f"{host}:{port}"
        self._sender = UdpSender([(host, port)])
        self._clock = clock
        self.counts = self._sender.counts
        self.sent = 0
        self.last: ValveCommand | None = None
        self._failing_since_s: float | None = None
        self.error: str | None = None

    def write(self, cmd: ValveCommand, fault: bool = False) -> None:
        self._sender.send(encode_valve(SentCommand(self.commander, self.sent & 0xFFFFFFFF,
                                                   time.time(), cmd, fault)))
        self.sent += 1
        self.last = cmd
        self.error = self._sender.last_error
        if self.error is None:
            self._failing_since_s = None
        elif self._failing_since_s is None:
            self._failing_since_s = self._clock()

    def failing_for_s(self) -> float:
        return 0.0 if self._failing_since_s is None else self._clock() - self._failing_since_s

    def close(self) -> None:
        self._sender.close()


def open_valve(spec: str, *, model: ModelFile | None = None, session=None,
               clock: Callable[[], float] = time.monotonic, commander: int | None = None):
    """A valve driver for `spec` (see KINDS); InputError naming the known kinds otherwise.

    `sim` builds a twin at rest from `model` (default: the packaged Table I model); `sim:zenoh` needs an
    open Zenoh `session`.
    """
    if spec == "null":
        return NullValve()
    if spec == "sim":
        return SimValve(PlantTwin.from_model(model if model is not None else load_model()), clock)
    if spec == "sim:zenoh" or spec.startswith("sim:zenoh:"):
        key = spec[len("sim:zenoh:"):] if spec.startswith("sim:zenoh:") else ""
        key = key or DEFAULT_COMMAND_KEY
        if session is None:
            raise InputError("valve sim:zenoh needs a Zenoh session")
        return ZenohSimValve(session, key, commander)
    if spec.startswith("udp:"):
        from ..transport.udp_io import parse_hostport
        host, port = parse_hostport(spec[4:])
        return UdpValve(host, port, commander)
    raise InputError(f"unknown valve {spec!r}: known kinds are {', '.join(KINDS)}")
