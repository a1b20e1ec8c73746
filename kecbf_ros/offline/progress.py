"""A progress bar on stderr for the bag tools (and kecbf train): messages (``unit``) done
of the total and the time left, shown only once a tool has taken more than ``AFTER_S`` (a
short bag prints nothing). On a terminal it redraws one line; elsewhere (a log) it writes a
line at most every ``LOG_EVERY_S``."""

import sys
import time

AFTER_S = 2.0
LOG_EVERY_S = 10.0


class Progress:
    def __init__(self, what: str, total: int | None, enabled: bool = True, stream=None,
                 unit: str = "messages"):
        self.what, self.total, self.enabled, self.unit = what, total or 0, enabled, unit
        self.stream = stream or sys.stderr
        self.started = time.monotonic()
        self.last_shown, self.shown, self.done_count = 0.0, False, 0

    def update(self, done: int) -> None:
        self.done_count = min(done, self.total) if self.total else done
        if not self.enabled:
            return
        now = time.monotonic()
        elapsed = now - self.started
        tty = getattr(self.stream, "isatty", lambda: False)()
        if elapsed < AFTER_S or (now - self.last_shown < (0.2 if tty else LOG_EVERY_S)):
            return
        self.last_shown, self.shown = now, True
        line = self._line(elapsed)
        self.stream.write(f"\r{line}" if tty else f"{line}\n")
        self.stream.flush()

    def _line(self, elapsed: float) -> str:
        if not self.total:
            return f"{self.what}: {self.done_count} {self.unit}, {elapsed:.0f} s"
        share = self.done_count / self.total
        filled = round(30 * share)
        left = elapsed * (1 - share) / share if share > 0 else float("nan")
        return (f"{self.what}: [{'#' * filled}{'.' * (30 - filled)}] {self.done_count}/"
                f"{self.total} {self.unit}, {left:.0f} s left")

    def done(self) -> None:
        """The last line (only where the bar was shown)."""
        if self.enabled and self.shown:
            self.done_count = self.total or self.done_count
            tty = getattr(self.stream, "isatty", lambda: False)()
            line = f"{self.what}: {self.done_count} {self.unit} in " \
                   f"{time.monotonic() - self.started:.1f} s"
            self.stream.write(f"\r{line}\n" if tty else f"{line}\n")
            self.stream.flush()
