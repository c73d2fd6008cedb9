"""Baselines of a run's metrics (JSON) and signals (Parquet) beside the test file, compared within tolerances:
a value passes if |value − baseline| <= atol + rtol·|baseline| (numpy.isclose's rule).

The defaults (rtol 1e-6, atol 1e-12 in the signal's SI unit) hold across platforms for this project's runs:
the C++ core is IEEE double throughout, and what differs from one libm or CPU to another (the last bits of
sin, exp, fused multiply-adds) stays orders below them over a simulated run. A baseline that must also hold
across compilers' -ffast-math or another Eigen version wants looser ones, given per key.

A missing baseline fails the test (nothing is written behind a user's back); ``pytest --ehservo-rebaseline``
writes or rewrites every baseline the selected tests compare against, and those tests pass. Each run of a test
has files of its own, named by the run's label (``<test>.<label>.metrics.json``): a test that checks two
controllers keeps both; two checks of one run in a test go into one file.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Mapping, Optional, Sequence

import numpy as np

from ehservo.testing.runs import ClosedLoopRun, file_name

DEFAULT_RTOL = 1e-6
DEFAULT_ATOL = 1e-12


class BaselineMismatch(AssertionError):
    """A value off its baseline beyond the tolerance, or no baseline to compare with."""


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


class Baseline:
    """The baselines of one test: ``<directory>/<name>.<run label>.metrics.json`` and ``….trace.parquet``.
    `written`: the files rewritten so far in this session (shared by the plugin), so that a second check of the
    same run adds to its file rather than replacing it."""

    def __init__(self, directory: Path, name: str, *, rewrite: bool = False, written: Optional[set] = None):
        self.directory = Path(directory)
        self.name = name
        self.rewrite = rewrite
        self.written = written if written is not None else set()

    def _path(self, run: ClosedLoopRun, suffix: str) -> Path:
        return self.directory / f"{self.name}.{file_name(run.label)}.{suffix}"

    def _missing(self, path: Path) -> BaselineMismatch:
        return BaselineMismatch(f"no baseline {path}: run pytest with --ehservo-rebaseline to write it")

    def check_metrics(self, run: ClosedLoopRun, keys: Optional[Sequence[str]] = None, *, rtol: float = DEFAULT_RTOL,
                      atol: float = DEFAULT_ATOL, tolerances: Optional[Mapping[str, tuple[float, float]]] = None
                      ) -> None:
        """The run's metrics `keys` (default: every number, bool or None among them) against the baseline;
        `tolerances`: {key: (rtol, atol)} where a metric needs its own. Every key off is named in one failure."""
        __tracebackhide__ = True  # pytest shows the test's line, not this method's
        names = list(keys) if keys is not None else [k for k, v in run.metrics.items()
                                                     if v is None or isinstance(v, (int, float, bool))]
        unknown = [k for k in names if k not in run.metrics]
        if unknown:
            raise KeyError(f"{run.label}: no metric {', '.join(unknown)}; it has {', '.join(run.metrics)}")
        values = {k: run.metrics[k] for k in names}
        path = self._path(run, "metrics.json")
        if self.rewrite:
            if path in self.written:  # a second check of this run, or another run with the same label
                earlier = json.loads(path.read_text(encoding="utf-8"))
                clash = [k for k in values if k in earlier and earlier[k] != values[k]]
                if clash:
                    raise BaselineMismatch(f"{run.label}: two runs with this label give {clash[0]} = "
                                           f"{earlier[clash[0]]!r} and {values[clash[0]]!r}: give them labels of "
                                           "their own (label=...)")
                values = {**earlier, **values}
            self.directory.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(values, indent=1, sort_keys=True) + "\n", encoding="utf-8")
            self.written.add(path)
            return
        if not path.is_file():
            raise self._missing(path)
        stored = json.loads(path.read_text(encoding="utf-8"))
        problems = [f"{k}: not in the baseline" for k in names if k not in stored]
        for k in names:
            if k not in stored:
                continue
            a, b = values[k], stored[k]
            r, t = (tolerances or {}).get(k, (rtol, atol))
            if _number(a) and _number(b) and math.isfinite(a) and math.isfinite(b):
                if abs(a - b) > t + r * abs(b):
                    rel = f" ({abs(a - b) / abs(b):.3g} relative)" if b else ""
                    problems.append(f"{k}: {a:.10g}, baseline {b:.10g}: off by {abs(a - b):.3g}{rel}, allowed "
                                    f"{t:.3g} + {r:.3g}·|baseline| = {t + r * abs(b):.3g}")
            elif a != b and not (_number(a) and _number(b) and math.isnan(a) and math.isnan(b)):
                problems.append(f"{k}: {a!r}, baseline {b!r}")
        if problems:
            raise BaselineMismatch(f"{run.label}: {len(problems)} metric(s) off the baseline {path}:\n  "
                                   + "\n  ".join(problems))

    def check_trace(self, run: ClosedLoopRun, signals: Sequence[str] = ("e", "u"), *, every: int = 1,
                    rtol: float = DEFAULT_RTOL, atol: float = DEFAULT_ATOL,
                    tolerances: Optional[Mapping[str, tuple[float, float]]] = None) -> None:
        """The run's `signals`, every `every`-th sample, against the baseline: the same times, and each signal
        within its tolerance at every sample; a failure names the first sample off and how many are."""
        __tracebackhide__ = True
        import pyarrow as pa
        import pyarrow.parquet as pq
        if every < 1:
            raise ValueError(f"every = {every}: must be >= 1")
        t = run.t[::every]
        columns = {"t": t}
        for s in signals:
            columns[s] = np.asarray(run.signal(s)[1], dtype=float)[::every]
        path = self._path(run, "trace.parquet")
        if self.rewrite:
            if path in self.written:
                earlier = pq.read_table(path).to_pydict()
                if len(earlier["t"]) != len(t) or not np.array_equal(earlier["t"], t):
                    raise BaselineMismatch(f"{run.label}: two traces with this label on different times: give the "
                                           "runs labels of their own (label=...)")
                columns = {**earlier, **columns}
            self.directory.mkdir(parents=True, exist_ok=True)
            pq.write_table(pa.table(columns), path)
            self.written.add(path)
            return
        if not path.is_file():
            raise self._missing(path)
        stored = pq.read_table(path).to_pydict()
        problems = []
        if len(stored["t"]) != len(t) or not np.allclose(stored["t"], t, rtol=0, atol=1e-9):
            raise BaselineMismatch(f"{run.label}: the trace's times differ from the baseline {path} "
                                   f"({len(t)} samples to {t[-1]:.6g} s, the baseline {len(stored['t'])} to "
                                   f"{stored['t'][-1]:.6g} s)")
        for s in signals:
            if s not in stored:
                problems.append(f"{s}: not in the baseline")
                continue
            a, b = columns[s], np.asarray(stored[s], dtype=float)
            r, tol = (tolerances or {}).get(s, (rtol, atol))
            off = ~np.isclose(a, b, rtol=r, atol=tol, equal_nan=True)
            if off.any():
                k = int(np.argmax(off))
                problems.append(f"{s}: {int(off.sum())} of {len(a)} samples off, the first at t = {t[k]:.6g} s: "
                                f"{a[k]:.10g}, baseline {b[k]:.10g} (off by {abs(a[k] - b[k]):.3g}, allowed "
                                f"{tol:.3g} + {r:.3g}·|baseline|); the largest {np.nanmax(np.abs(a - b)):.3g}")
        if problems:
            raise BaselineMismatch(f"{run.label}: the trace is off the baseline {path}:\n  " + "\n  ".join(problems))
