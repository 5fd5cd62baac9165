"""Progress of a long run on stderr, the same for every command that runs one (bringup, the demo)."""

from __future__ import annotations

import sys
import time

PERIOD_PROGRESS = "bringup: period"  # how bringup's progress lines begin (the demo shows them from its log)


class Progress:
    """Progress of a long run on stderr: periods done of total, rate and ETA; on a terminal one line
    rewritten at most twice a second, otherwise a line every ~10 % (logs, make)."""

    def __init__(self, total: int, what: str, stream: object = sys.stderr) -> None:
        self.total, self.what, self.stream = max(total, 1), what, stream
        self.tty = bool(getattr(stream, "isatty", lambda: False)())
        self.t0: float | None = None
        self._last_s = -1.0
        self._last_tenth = 0

    def update(self, done: int) -> None:
        """``done`` periods of the total are complete (``t0``, when unset, is the first call)."""
        now = time.monotonic()
        if self.t0 is None:
            self.t0 = now
        tenth = 10 * done // self.total
        if self.tty and now - self._last_s < 0.5 and done < self.total:
            return
        if not self.tty and tenth <= self._last_tenth and done < self.total:
            return
        self._last_s, self._last_tenth = now, tenth
        rate = done / (now - self.t0) if now > self.t0 else 0.0
        eta = f"{(self.total - done) / rate:.0f} s" if rate > 0 else "?"
        line = f"{self.what} {done}/{self.total} ({100 * done // self.total} %), {rate:.1f} periods/s, ETA {eta}"
        end = "\n" if not self.tty or done >= self.total else ""
        print(("\r" if self.tty else "") + line, end=end, file=self.stream, flush=True)
