"""One commander drives the valves: a lease that a valve board (or the twin) grants to the first live commander."""

from __future__ import annotations

import os
import secrets
from dataclasses import dataclass, field


# Between control steps the current command is sent again at least this often (new seq and
# time), by the controller and by `sysid excite`: the valves' watchdog (0.2 s, the twin's
# --command-timeout-s) then holds within 0.2 s of a commander's death, and a live one misses
# four keepalives in a row before it trips.
KEEPALIVE_S = 0.04


def new_commander_id() -> int:
    """A random non-zero 64-bit id for this controller process (0 means "no commander")."""
    while True:
        cid = secrets.randbits(64) ^ (os.getpid() & 0xFFFF)
        if cid:
            return cid


@dataclass
class CommanderLease:
    """Which commander the valves follow, judged on each command's arrival (pure: time is an argument).

    The first commander heard takes the lease; each of its commands renews it for `lease_s`.
    A command from any other commander while the lease is live is refused (counted per
    commander; `accept` says whether this one is the first refusal of that commander, for
    logging once). A commander silent for `lease_s` loses the lease: the valves go to hold by
    their own watchdog, and the next commander heard takes over (a restarted controller).
    A command whose seq is not newer than its commander's last accepted one is a replay or
    a duplicate and is refused too, within the lease and after it lapsed.
    """

    lease_s: float = 0.2   # the valve board's watchdog: a live controller re-sends every 40 ms
    holder: int | None = None
    last_s: float | None = None
    last_seq: int | None = None
    counts: dict = field(default_factory=lambda: {"accepted": 0, "refused_commander": 0,
                                                  "replayed": 0, "takeovers": 0})
    refused_by: dict = field(default_factory=dict)

    def live(self, now_s: float) -> bool:
        return self.holder is not None and self.last_s is not None and now_s - self.last_s <= self.lease_s

    def accept(self, commander: int, seq: int, now_s: float) -> tuple[bool, str]:
        """(accepted, why): why is "ok", "new" (took the lease), "other" (another holds it,
        first time for this commander), "other-again", or "replay"."""
        if not self.live(now_s):
            why = "ok" if commander == self.holder else "new"
            if why == "ok" and not self._newer(seq):
                # The same commander after a lapse goes on with its own numbering: an older
                # seq is a replay (one of full inflate was applied until the watchdog).
                self.counts["replayed"] += 1
                return False, "replay"
            if why == "new":
                self.counts["takeovers"] += 1
                self.refused_by.pop(commander, None)
            self.holder, self.last_s, self.last_seq = commander, now_s, seq
            self.counts["accepted"] += 1
            return True, why
        if commander != self.holder:
            self.counts["refused_commander"] += 1
            n = self.refused_by.get(commander, 0)
            self.refused_by[commander] = n + 1
            return False, "other" if n == 0 else "other-again"
        if not self._newer(seq):
            self.counts["replayed"] += 1
            return False, "replay"
        self.last_s, self.last_seq = now_s, seq
        self.counts["accepted"] += 1
        return True, "ok"

    def _newer(self, seq: int) -> bool:
        """seq after the holder's last accepted one (32-bit serial-number order)."""
        return self.last_seq is None or 0 < (seq - self.last_seq) % 2**32 < 2**31
