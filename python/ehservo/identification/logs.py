"""ehservo-rt's telemetry CSV as the identification reads it: the usable rows of an excitation run, in contiguous
runs of one control period.

Row j holds the state sampled at t_run_s (x1_m, x2_m_s, p1_pa, p2_pa, all at the same instant) and `spool`, the
valve opening held from that instant over the next period. A row is usable when the node was running, no fault
was latched, an excitation step was active and every device's sample answered the SYNC it is of (phase ==
"running", faults == 0, step >= 0, fresh == 1: a sample that came late leaves the last one held in its row, which
would pair the wrong states with the period's opening).
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

SIGNALS = ("x1_m", "x2_m_s", "p1_pa", "p2_pa", "spool")
REQUIRED_COLUMNS = ("t_run_s", "phase", "faults", "step", "fresh") + SIGNALS
# t_run_s is printed to 1 µs; a spacing within 1 % of the period (at least 2 µs) is one period.
PERIOD_TOLERANCE = 0.01
PRINT_RESOLUTION_S = 2e-6


class LogError(ValueError):
    """A log the identification cannot use; the message names the file and what is wrong with it."""


@dataclass(frozen=True)
class Segment:
    """One contiguous run of usable rows, one period apart: position x (m), velocity v (m/s), chamber pressures
    p1, p2 (Pa) sampled at t_run_s, and the opening `spool` (units of u) held from each sample to the next."""

    source: Path
    t_run_s: np.ndarray
    x: np.ndarray
    v: np.ndarray
    p1: np.ndarray
    p2: np.ndarray
    spool: np.ndarray

    def __len__(self) -> int:
        return len(self.t_run_s)

    def part(self, start: int, stop: int) -> Segment:
        """Rows start … stop − 1 as a segment of their own."""
        cut = slice(start, stop)
        return Segment(self.source, self.t_run_s[cut], self.x[cut], self.v[cut], self.p1[cut], self.p2[cut],
                       self.spool[cut])


@dataclass(frozen=True)
class Log:
    """One telemetry file: its period, its row count and its usable rows in contiguous segments."""

    path: Path
    period_s: float
    rows: int
    segments: tuple[Segment, ...]

    @property
    def usable_rows(self) -> int:
        return sum(len(s) for s in self.segments)


def _number(path: Path, line: int, column: str, text: str, kind=float):
    try:
        return kind(text)
    except ValueError:
        raise LogError(f"{path}: line {line}: {column} = {text!r} is not a number") from None


def read_log(path: Path) -> Log:
    """Reads one telemetry CSV. Raises LogError naming the file for a missing column, a log without rows or
    without usable rows, a NaN or infinite value in a usable row, or usable rows not a whole number of periods
    apart (an overrun that skipped periods splits the run; any other spacing is an error)."""
    path = Path(path)
    with path.open(newline="", encoding="utf-8") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None:
            raise LogError(f"{path}: empty file (no header)")
        missing = [c for c in REQUIRED_COLUMNS if c not in header]
        if missing:
            raise LogError(f"{path}: missing column(s) {', '.join(missing)}")
        col = {name: header.index(name) for name in REQUIRED_COLUMNS}
        lines, values = [], []
        rows = 0
        for line, row in enumerate(reader, start=2):
            rows += 1
            if len(row) != len(header):
                raise LogError(f"{path}: line {line}: {len(row)} fields, the header has {len(header)}")
            usable = (row[col["phase"]] == "running" and _number(path, line, "faults", row[col["faults"]], int) == 0
                      and _number(path, line, "step", row[col["step"]], int) >= 0
                      and _number(path, line, "fresh", row[col["fresh"]], int) == 1)
            if not usable:
                continue
            numbers = [_number(path, line, c, row[col[c]]) for c in ("t_run_s",) + SIGNALS]
            bad = [c for c, v in zip(("t_run_s",) + SIGNALS, numbers) if not math.isfinite(v)]
            if bad:
                raise LogError(f"{path}: line {line}: {', '.join(bad)} not finite ({row[col[bad[0]]]})")
            lines.append(line)
            values.append(numbers)
    if rows == 0:
        raise LogError(f"{path}: no rows after the header")
    if not values:
        raise LogError(f"{path}: no usable rows (phase running, faults 0, step >= 0, fresh 1) among its {rows}")
    return _split(path, rows, np.array(lines), np.array(values))


def _split(path: Path, rows: int, lines: np.ndarray, data: np.ndarray) -> Log:
    """The usable rows (file line numbers, columns t_run_s and SIGNALS) cut into runs of one period."""
    t = data[:, 0]
    adjacent = np.diff(lines) == 1
    spacing = np.diff(t)
    if not adjacent.any():
        raise LogError(f"{path}: no two usable rows in a row: no period to read")
    period = float(np.median(spacing[adjacent]))
    if not period > 0:
        raise LogError(f"{path}: t_run_s does not advance between usable rows")
    tolerance = max(PERIOD_TOLERANCE * period, PRINT_RESOLUTION_S)
    periods = np.rint(spacing / period)
    off = adjacent & ((periods < 1) | (np.abs(spacing - periods * period) > tolerance))
    if off.any():
        i = int(np.argmax(off))
        raise LogError(f"{path}: lines {lines[i]} and {lines[i + 1]} are {spacing[i]:.6g} s apart in t_run_s, not a "
                       f"whole number of periods of {period:.6g} s")
    breaks = np.flatnonzero(~adjacent | (periods != 1)) + 1
    bounds = np.r_[0, breaks, len(t)]
    segments = tuple(Segment(path, *(data[a:b, i].copy() for i in range(data.shape[1])))
                     for a, b in zip(bounds[:-1], bounds[1:]))
    return Log(path, period, rows, segments)


def read_logs(paths: Sequence[Path]) -> list[Log]:
    """Reads several logs; all must share one period (LogError naming the file that differs)."""
    if not paths:
        raise LogError("no log given")
    logs = [read_log(Path(p)) for p in paths]
    first = logs[0]
    for log in logs[1:]:
        if abs(log.period_s - first.period_s) > PERIOD_TOLERANCE * first.period_s:
            raise LogError(f"{log.path}: period {log.period_s:.6g} s, but {first.path} has {first.period_s:.6g} s")
    return logs
