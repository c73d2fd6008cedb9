"""Progress of a long job, in a terminal and in a log.

Where the output is a terminal, tqdm's bar (rate and time left, redrawn in place). Anywhere else (a file, a
pipe, CI's log, journald), a bar redrawn with carriage returns is one unreadable line, or nothing until the
end; so there it is plain lines, at most one every `every_s` seconds and one at the end::

    tuned, 1 kHz, 1 period of delay: C1: 320/1000 runs (32 %), 41.3 runs/s, 16 s left
"""

from __future__ import annotations

import time
from typing import Callable, Optional, TextIO

EVERY_S = 10.0  # a log line at most this often


def is_terminal(out: Optional[TextIO]) -> bool:
    try:
        return out is not None and out.isatty()
    except (AttributeError, ValueError):  # no isatty, or closed
        return False


def _duration(s: float) -> str:
    s = max(0, round(s))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else (
        f"{s // 60} min {s % 60:02d} s" if s >= 60 else f"{s} s")


class Progress:
    """`total` steps of a job (`what`: "runs", "periods", "trials") named `label`, on `out` (None: silent)."""

    def __init__(self, total: int, out: Optional[TextIO], what: str = "runs", label: str = "", *,
                 every_s: float = EVERY_S, clock: Callable[[], float] = time.monotonic):
        self.total, self.out, self.what, self.label = int(total), out, what, label
        self.done = 0
        self.every_s = every_s
        self.clock = clock
        self.started = self.last_line = clock()
        self.bar = None
        self.closed = False
        if is_terminal(out):
            from tqdm import tqdm

            self.bar = tqdm(total=self.total, unit=" " + what, file=out, dynamic_ncols=True, mininterval=0.5,
                            smoothing=0.1, desc=label or None)

    def advance(self, n: int = 1, note: str = "") -> None:
        """`n` more steps done; `note` (e.g. the best value so far) goes with the next line."""
        self.done += n
        if self.bar is not None:
            self.bar.update(n)
            if note:
                self.bar.set_postfix_str(note, refresh=False)
        elif self.out is not None and self.clock() - self.last_line >= self.every_s:
            self._line(note)

    def trial(self, number: int, value: float, best: float) -> None:
        """An Optuna trial finished (ehservo.robustness.tuning.tune's progress callback)."""
        self.advance(1, f"trial {number}: {value:.4g}, best {best:.4g}")

    def close(self, note: str = "", *, failed: bool = False) -> None:
        """The job's end: the bar closed, or its last line (always written, however soon); `failed`: it stopped
        before its end, and the line says so."""
        if self.closed:
            return
        self.closed = True
        if self.bar is not None:
            if note or failed:
                self.bar.set_postfix_str("stopped" + (f"; {note}" if note else "") if failed else note, refresh=False)
            self.bar.close()
        elif self.out is not None:
            self._line(note, end="stopped" if failed else "done")

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, exc_type, *_) -> None:
        self.close(failed=exc_type is not None)

    def _line(self, note: str, end: str = "") -> None:
        now = self.clock()
        self.last_line = now
        elapsed = now - self.started
        share = f" ({100 * self.done / self.total:.0f} %)" if self.total > 0 else ""
        rate = self.done / elapsed if elapsed > 0 else 0.0
        if end == "stopped":
            timing = f"stopped after {_duration(elapsed)}"
        elif end:
            timing = f"in {_duration(elapsed)}, {rate:.3g} {self.what}/s"
        else:
            left = (self.total - self.done) / rate if rate > 0 else float("nan")
            timing = f"{rate:.3g} {self.what}/s, " + (f"{_duration(left)} left" if left == left else "time left unknown")
        head = f"{self.label}: " if self.label else ""
        self.out.write(f"{head}{self.done}/{self.total} {self.what}{share}, {timing}"
                       + (f"; {note}" if note else "") + "\n")
        self.out.flush()
