"""Plumbing shared by the controller and twin processes: endpoint names, keys, Zenoh options, a fixed-rate loop."""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from typing import Iterator, Sequence

# The twin process listens here; `--source sim` and `tracker controller --valve sim:zenoh`
# connect to it. The tracker's own default (7447) is transport.zenoh_io.DEFAULT_ENDPOINT.
TWIN_ENDPOINT = "tcp/127.0.0.1:7448"

HEIGHT_KEY = "rt/head/height"
POSE_KEY = "rt/head/pose"
SETPOINT_KEY = "rt/head/setpoint"
FAULT_KEY = "rt/head/fault"
BEAM_HOLD_KEY = "rt/head/beam_hold"
CONTROLLER_STATE_KEY = "rt/controller/state"
TWIN_STATE_KEY = "rt/twin/state"
VALVE_COMMAND_KEY = "rt/valve/command"


@dataclass(frozen=True)
class ZenohSettings:
    """Where a process's Zenoh session goes: a config file as it is, or loopback endpoints."""

    config_path: str | None = None
    endpoint: str = "tcp/127.0.0.1:7447"   # connect here
    connect: tuple[str, ...] = ()          # and here
    listen: str | None = None              # listen here (None: an ephemeral loopback port)

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> "ZenohSettings":
        return cls(args.zenoh_config, args.zenoh_endpoint, tuple(args.zenoh_connect),
                   args.zenoh_listen or None)

    def config(self, extra_connect: Sequence[str] = ()):
        """The zenoh.Config; InputError (one line) for a bad file or endpoint."""
        from ..transport.zenoh_io import check_endpoint, make_config
        if self.config_path is not None:
            return make_config(self.config_path)
        config = make_config(None, listen=self.listen, connect=self.endpoint)
        endpoints = [self.endpoint, *self.connect, *extra_connect]
        if len(endpoints) > 1:
            for e in endpoints:
                check_endpoint(e)
            config.insert_json5("connect/endpoints", json.dumps(list(dict.fromkeys(endpoints))))
        return config


def add_zenoh_multi_arguments(parser: argparse.ArgumentParser, *, listen_default: str | None) -> None:
    """The transport's --zenoh-config/--zenoh-endpoint (connect) plus --zenoh-connect and --zenoh-listen.

    Zenoh peers do not relay for one another, so a process that talks to two others (the
    controller: the tracker's heights and the twin's command key) connects to both.
    """
    from ..transport.zenoh_io import add_zenoh_arguments
    add_zenoh_arguments(parser, publisher=False)
    parser.add_argument("--zenoh-connect", metavar="ENDPOINT", action="append", default=[],
                        help="another endpoint to connect to (repeatable)")
    parser.add_argument("--zenoh-listen", metavar="ENDPOINT", default=listen_default,
                        help="also listen here, for peers that connect to this process"
                             + (f" (default {listen_default})" if listen_default else ""))


def fixed_rate(period_s: float, seconds: float | None = None,
               clock=time.monotonic, sleep=time.sleep) -> Iterator[int]:
    """Yield 0, 1, 2, ... once per period_s on a monotonic deadline, until `seconds` have passed.

    A late iteration does not build a backlog: the deadlines restart from now, and the
    number of periods skipped shows in the index (it jumps).
    """
    start = clock()
    k = 0
    while seconds is None or clock() - start < seconds:
        yield k
        k += 1
        delay = start + k * period_s - clock()
        if delay > 0:
            sleep(delay)
        elif delay < -period_s:
            k = int((clock() - start) / period_s)  # skip what was missed
