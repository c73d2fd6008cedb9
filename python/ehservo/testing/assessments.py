"""Temporal assessments over a run's sampled signals, in the manner of Simulink Test's: a bound held always or
eventually, a trigger answered by a response within a time, settling into a band, the funnel |e| < ρ.

Each gives a Verdict: PASS, FAIL or UNTESTED (nothing to judge: no sample in the window, a trigger that never
fired, a run that ended before the deadline), the margin and, on failure, the first failing interval. The margin
is the quantitative robustness of signal temporal logic (Donzé and Maler, 2010), the semantics rtamt implements:
for ``x < b`` a sample's robustness is b − x, for ``x > b`` x − b; ``always`` takes the worst over its window,
``eventually`` the best, so the margin is positive when the check holds, negative when it fails, and says by how
much in the signal's unit. Comparisons of discrete signals (a valve state by name) have no margin (None).

The engine is numpy, not rtamt: rtamt evaluates the same robustness (the tests compare the two on random
signals), but it has no UNTESTED (an implication whose trigger never fires is simply true), it reports
robustness per sample rather than the interval that failed, its discrete-time bounds must be exact multiples
of the sampling period (a 1 ms window over a float time base is refused), it reads strings and not the valve
states, and it pins antlr4-python3-runtime to 4.7 in whatever environment installs it, a user's included: a
runtime that imports typing.io, removed in Python 3.13, so rtamt 0.4.10 does not import there at all.
"""

from __future__ import annotations

import enum
import math
import operator
from dataclasses import dataclass, field
from typing import Optional, Sequence, Union

import numpy as np

Bound = Union[float, int, str]
OPS = {"<": operator.lt, "<=": operator.le, ">": operator.gt, ">=": operator.ge, "==": operator.eq,
       "!=": operator.ne}


class Outcome(enum.Enum):
    PASS = "PASS"
    FAIL = "FAIL"
    UNTESTED = "UNTESTED"


@dataclass
class Verdict:
    """The result of one assessment. ``margin``: the STL robustness, the worst judged sample's signed distance
    to the bound (positive: inside with that much room; negative: outside by that much; 0: on the bound, where
    a strict ``<`` or ``!=`` fails and ``<=`` holds; None for comparisons of states or when nothing was
    judged); ``interval``: the first failing interval (t0, t1) in seconds, None unless FAIL; ``worst_t``: when
    the margin was taken; ``reason``: why it is UNTESTED or how it failed, in words."""
    outcome: Outcome
    check: str
    signal: str
    margin: Optional[float] = None
    interval: Optional[tuple[float, float]] = None
    worst_t: Optional[float] = None
    reason: str = ""
    during: Optional[tuple[float, float]] = None
    bound: Optional[Bound] = None
    op: Optional[str] = None
    extra: dict = field(default_factory=dict)

    @property
    def passed(self) -> bool:
        return self.outcome is Outcome.PASS

    def __str__(self) -> str:
        parts = [f"{self.outcome.value}: {self.check}"]
        if self.interval is not None:
            parts.append(f"first failing interval [{self.interval[0]:.6g}, {self.interval[1]:.6g}] s")
        if self.margin is not None:
            at = f" at t = {self.worst_t:.6g} s" if self.worst_t is not None else ""
            parts.append(f"margin {self.margin:+.6g}{at}")
        if self.reason:
            parts.append(self.reason)
        return "; ".join(parts)


class CheckFailed(AssertionError):
    """An assessment that did not pass; ``verdict`` holds its outcome, margin and interval."""

    def __init__(self, verdict: Verdict):
        super().__init__(str(verdict))
        self.verdict = verdict


# The plugin sets this to collect every verdict of a test (for its artifacts); None outside pytest.
_recorder: Optional[list] = None


def _record(run, verdict: Verdict) -> Verdict:
    if _recorder is not None:
        _recorder.append((run, verdict))
    return verdict


def _numeric(values: np.ndarray) -> bool:
    return np.asarray(values).dtype.kind in "fiub"


def _check_op(op: str) -> None:
    if op not in OPS:
        raise ValueError(f"op {op!r} is not one of {', '.join(OPS)}")


def _samples(run, signal: str) -> tuple[np.ndarray, np.ndarray]:
    t, x = run.signal(signal)
    if not len(t):
        raise ValueError(f"{run.label}: the run has no samples")
    return t, np.asarray(x)


def _bound_values(run, signal: str, x: np.ndarray, op: str, bound: Bound):
    """The bound as the comparison uses it: a number, a state's name, or another signal's samples when it names
    one. Refuses, naming what is wrong, a comparison that cannot mean what it says: a misspelt signal or state,
    a number against a state, an order between states, a NaN bound."""
    if isinstance(bound, str) and bound in run.signal_names():
        other = np.asarray(run.signal(bound)[1])
        if _numeric(other) != _numeric(x):
            raise ValueError(f"{signal} and {bound} cannot be compared: one is a number, the other a state")
        if not _numeric(x) and op not in ("==", "!="):
            raise ValueError(f"{signal} {op} {bound}: states compare by == or != only")
        return other
    if _numeric(x):
        if isinstance(bound, (str, bytes)) or not isinstance(bound, (int, float, np.number)) or isinstance(bound, bool):
            raise ValueError(f"bound {bound!r}: {signal} is a number, so its bound must be a number or the name of "
                             f"a signal of {run.label} ({', '.join(run.signal_names())})")
        if math.isnan(float(bound)):
            raise ValueError(f"bound of {signal}: NaN compares false with everything, so judges nothing")
        return bound
    states = run.states.get(signal)
    if not isinstance(bound, str):
        raise ValueError(f"bound {bound!r}: {signal} is a state, so its bound must be a state's name"
                         + (f" ({', '.join(states)})" if states else ""))
    if op not in ("==", "!="):
        raise ValueError(f"{signal} {op} {bound!r}: states compare by == or != only")
    if states and bound not in states:
        raise ValueError(f"{bound!r} is not a state of {signal}: {', '.join(states)}")
    return bound


def _robustness(values: np.ndarray, op: str, bound) -> Optional[np.ndarray]:
    """A sample's signed distance to the bound (positive where the comparison holds); None if not numeric."""
    if not _numeric(values) or not _numeric(np.asarray(bound)):
        return None
    x, b = values.astype(float), np.asarray(bound, dtype=float)
    if op in ("<", "<="):
        return b - x
    if op in (">", ">="):
        return x - b
    if op == "==":
        return 0.0 - np.abs(x - b)  # 0.0 −: an exact match is +0, not −0
    return np.abs(x - b)  # !=


def _holds(values: np.ndarray, op: str, bound) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        return np.asarray(OPS[op](values, bound), dtype=bool)


def _finite_check(values: np.ndarray, bound) -> np.ndarray:
    """Samples where the comparison can be judged: a NaN (no node running, no funnel) is not judged."""
    ok = np.ones(len(values), dtype=bool)
    if values.dtype.kind == "f":
        ok &= np.isfinite(values)
    b = np.asarray(bound)
    if b.ndim and b.dtype.kind == "f":
        ok &= np.isfinite(b)
    return ok


@dataclass
class _Window:
    mask: np.ndarray  # the samples inside the window
    span: tuple[float, float]  # the window asked for, s
    uncovered: str  # "" if the run covers the window, else which part it does not


def _window(t: np.ndarray, during: Optional[Sequence[float]], planned_end_s: Optional[float] = None) -> _Window:
    """The window `during` (default: the whole run, to where it was planned to end) on the run's samples. The
    run covers its first sample's time (less half a period) to its last sample's period's end (a 10 s run at
    10 kHz ends its last sample at 9.9999 s and covers to 10 s). A window reaching past that is not covered:
    nothing was seen there, so it can fail but not pass; so is the whole of a run that stopped short (a
    simulation that diverged)."""
    start, end = float(t[0]), float(t[-1])
    if during is None:
        if planned_end_s is None:
            return _Window(np.ones(len(t), dtype=bool), (start, end), "")
        during = (start, float(planned_end_s))
    t0, t1 = float(during[0]), float(during[1])
    if not (math.isfinite(t0) and math.isfinite(t1)):
        raise ValueError(f"during = ({t0}, {t1}): both ends must be finite times in seconds")
    if not t0 <= t1:
        raise ValueError(f"during = ({t0}, {t1}): the start must not be after the end")
    period = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    covered = (start - 0.5 * period, end + period)
    eps = 1e-9 * max(1.0, abs(end))
    uncovered = ""
    if t0 < covered[0] - eps or t1 > covered[1] + eps:
        uncovered = (f"the run covers [{start:.6g}, {covered[1]:.6g}] s, not all of the window "
                     f"[{t0:.6g}, {t1:.6g}] s")
    return _Window((t >= t0) & (t <= t1), (t0, t1), uncovered)


def _first_run(mask: np.ndarray) -> tuple[int, int]:
    """First and last index of the first stretch of True in mask (which has at least one True)."""
    i = int(np.argmax(mask))
    rest = mask[i:]
    j = i + (int(np.argmin(rest)) - 1 if not rest.all() else len(rest) - 1)
    return i, j


def _describe(signal: str, op: str, bound: Bound) -> str:
    return f"{signal} {op} {bound:.6g}" if isinstance(bound, (int, float)) else f"{signal} {op} {bound}"


@dataclass
class _Judged:
    """One comparison over a window: the samples, the bound, the window, which samples are judged, where the
    comparison holds, each sample's robustness (None: not numeric) and the verdict's common fields."""
    t: np.ndarray
    x: np.ndarray
    window: "_Window"
    judged: np.ndarray
    holds: np.ndarray
    rob: Optional[np.ndarray]
    base: dict


def _judge(run, quantifier: str, signal: str, op: str, bound: Bound, during) -> _Judged:
    _check_op(op)
    t, x = _samples(run, signal)
    b = _bound_values(run, signal, x, op, bound)
    w = _window(t, during, run.planned_end_s)
    judged = w.mask & _finite_check(x, b)
    check = f"{quantifier} {_describe(signal, op, bound)} during [{w.span[0]:.6g}, {w.span[1]:.6g}] s"
    return _Judged(t, x, w, judged, _holds(x, op, b), _robustness(x, op, b),
                   dict(check=check, signal=signal, during=w.span, bound=bound, op=op))


def _extreme(j: _Judged, worst: bool) -> tuple[Optional[float], Optional[float]]:
    """The margin and its time: the judged samples' least robustness (worst) or greatest."""
    if j.rob is None or not j.judged.any():
        return None, None
    k = int(np.argmin(np.where(j.judged, j.rob, np.inf)) if worst else np.argmax(np.where(j.judged, j.rob, -np.inf)))
    return float(j.rob[k]), float(j.t[k])


def always(run, signal: str, op: str, bound: Bound, during: Optional[Sequence[float]] = None) -> Verdict:
    """`signal op bound` at every sample of `during` (t0, t1) in seconds (default: the whole run). `bound`: a
    number, a state's name (``"DISABLED"``), or another signal's name (``always(run, "abs_e", "<", "rho")``).
    UNTESTED when no sample of the window can be judged (NaN samples are not judged) or, unless a sample
    already failed, when the window reaches past the run."""
    j = _judge(run, "always", signal, op, bound, during)
    holds = j.holds | ~j.judged
    margin, worst_t = _extreme(j, worst=True)
    if not holds.all():
        i, k = _first_run(~holds)
        first = f"{j.x[i]:.6g}" if j.rob is not None else str(j.x[i])
        return _record(run, Verdict(Outcome.FAIL, margin=margin, worst_t=worst_t,
                                    interval=(float(j.t[i]), float(j.t[k])),
                                    reason=f"{signal} = {first} at t = {j.t[i]:.6g} s", **j.base))
    if j.window.uncovered or not j.judged.any():
        return _record(run, Verdict(Outcome.UNTESTED, margin=margin, worst_t=worst_t,
                                    reason=j.window.uncovered or "no sample in the window can be judged", **j.base))
    return _record(run, Verdict(Outcome.PASS, margin=margin, worst_t=worst_t, **j.base))


def eventually(run, signal: str, op: str, bound: Bound, during: Optional[Sequence[float]] = None) -> Verdict:
    """`signal op bound` at one sample at least of `during` (default: the whole run); the margin is the best
    sample's, ``extra["first_t"]`` the first time it held. UNTESTED when no sample can be judged or, unless it
    held, when the window reaches past the run."""
    j = _judge(run, "eventually", signal, op, bound, during)
    holds = j.holds & j.judged
    margin, worst_t = _extreme(j, worst=False)
    if holds.any():
        return _record(run, Verdict(Outcome.PASS, margin=margin, worst_t=worst_t,
                                    extra={"first_t": float(j.t[int(np.argmax(holds))])}, **j.base))
    if j.window.uncovered or not j.judged.any():
        return _record(run, Verdict(Outcome.UNTESTED, margin=margin, worst_t=worst_t,
                                    reason=j.window.uncovered or "no sample in the window can be judged", **j.base))
    idx = np.flatnonzero(j.judged)
    return _record(run, Verdict(Outcome.FAIL, margin=margin, worst_t=worst_t,
                                interval=(float(j.t[idx[0]]), float(j.t[idx[-1]])), reason="never held", **j.base))


def _span_end(t: np.ndarray, j: int, duration: float, eps: float) -> int:
    """One past the last sample within `duration` s of sample j."""
    return int(np.searchsorted(t, t[j] + duration + eps, side="right"))


def response(run, trigger: tuple[str, str, Bound], then: tuple[str, str, Bound], within: float,
             during: Optional[Sequence[float]] = None, hold_for: float = 0.0) -> Verdict:
    """Whenever `trigger` becomes true in `during` (each rising edge, and the window's start if it holds there
    already: the response is still owed), `then` holds at a sample within `within` seconds of it (the edge's own
    sample included) and, with `hold_for` > 0, keeps holding for `hold_for` s from that sample (from any sample
    in time, as STL's eventually[0, within] always[0, hold_for] has it). E.g. a fault latched → the valve RPDO
    safe within one period: ``response(run, ("faults", ">", 0), ("rpdo_safe", "==", 1), within=period)``.

    UNTESTED if the trigger never fires, or if the run ends before every edge's answer could be judged (an edge
    whose deadline is past the run's end, unanswered so far, is left out of the verdict and of the margin).
    The margin: the worst judged edge's best robustness in its window. ``extra["edges"]``: the trigger times."""
    for op in (trigger[1], then[1]):
        _check_op(op)
    if not within >= 0:
        raise ValueError(f"within = {within}: must be >= 0 s")
    if not hold_for >= 0:
        raise ValueError(f"hold_for = {hold_for}: must be >= 0 s")
    ts, trig_sig = _samples(run, trigger[0])
    tr, resp_sig = _samples(run, then[0])
    if len(ts) != len(tr) or not np.array_equal(ts, tr):
        raise ValueError(f"{trigger[0]} and {then[0]} are not sampled at the same times")
    t = ts
    w = _window(t, during, run.planned_end_s)
    tb = _bound_values(run, trigger[0], trig_sig, trigger[1], trigger[2])
    rb = _bound_values(run, then[0], resp_sig, then[1], then[2])
    fired = _holds(trig_sig, trigger[1], tb) & w.mask & _finite_check(trig_sig, tb)
    edges = np.flatnonzero(fired & ~np.concatenate([[False], fired[:-1]]))
    holds = _holds(resp_sig, then[1], rb) & _finite_check(resp_sig, rb)
    rob = _robustness(resp_sig, then[1], rb)
    check = (f"{_describe(*trigger)} → {_describe(*then)} within {within:.6g} s"
             + (f" for {hold_for:.6g} s" if hold_for > 0 else "")
             + f" during [{w.span[0]:.6g}, {w.span[1]:.6g}] s")
    base = dict(check=check, signal=then[0], during=w.span, bound=then[2], op=then[1],
                extra={"trigger": trigger[0], "edges": [float(t[k]) for k in edges]})
    if not len(edges):
        return _record(run, Verdict(Outcome.UNTESTED, reason=w.uncovered or f"the trigger {_describe(*trigger)} "
                                                                          f"never fired", **base))
    eps = 1e-9 * max(1.0, abs(float(t[-1])))  # a deadline on a sample counts despite the float time base
    end = float(t[-1])
    worst = worst_t = None
    failure = None
    untested = []
    for k in edges:
        t_e = float(t[k])
        starts = np.arange(k, _span_end(t, k, within, eps))
        # Per start sample: does `then` hold for hold_for from it, is that span inside the run, and its
        # robustness (the worst sample of the span).
        if hold_for > 0:
            stops = [_span_end(t, j, hold_for, eps) for j in starts]
            held = np.array([holds[j:s].all() for j, s in zip(starts, stops)], dtype=bool)
            score = None if rob is None else np.array([np.min(rob[j:s]) for j, s in zip(starts, stops)])
        else:
            held, score = holds[starts], None if rob is None else rob[starts]
        complete = t[starts] + hold_for <= end + eps
        answered = bool((held & complete).any())
        window_cut = t_e + within > end + eps
        if not answered and (window_cut or (held & ~complete).any()):
            untested.append(t_e)  # the answer may still come, or still hold, after the run's end
            continue
        if score is not None:
            j = int(np.argmax(score))
            if worst is None or score[j] < worst:
                worst, worst_t = float(score[j]), float(t[starts[j]])
        if not answered and failure is None:
            first = np.flatnonzero(holds[starts])
            if hold_for > 0 and len(first):
                j = int(starts[first[0]])
                stop = _span_end(t, j, hold_for, eps)
                lost = j + int(np.argmin(holds[j:stop]))
                failure = ((float(t[j]), float(t[lost])),
                           f"the response after the trigger at t = {t_e:.6g} s held from {t[j]:.6g} s but not for "
                           f"{hold_for:.6g} s (lost at {t[lost]:.6g} s), nor from any later sample within "
                           f"{within:.6g} s")
            else:
                failure = ((t_e, t_e + within), f"no response within {within:.6g} s of the trigger at t = {t_e:.6g} s")
    if failure is not None:
        return _record(run, Verdict(Outcome.FAIL, margin=worst, worst_t=worst_t, interval=failure[0],
                                    reason=failure[1], **base))
    if len(untested) == len(edges):
        return _record(run, Verdict(Outcome.UNTESTED, reason=f"the run ended before the answer to every trigger "
                                                             f"could be judged ({', '.join(f'{x:.6g}' for x in untested)} s)",
                                    **base))
    if w.uncovered:
        return _record(run, Verdict(Outcome.UNTESTED, margin=worst, worst_t=worst_t, reason=w.uncovered, **base))
    reason = (f"{len(edges) - len(untested)} trigger(s) answered; the run ended before the answer to "
              f"{len(untested)} could be judged" if untested else f"{len(edges)} trigger(s) answered")
    return _record(run, Verdict(Outcome.PASS, margin=worst, worst_t=worst_t, reason=reason, **base))


def settles(run, signal: str, op: str, bound: Bound, within: float, after: float = 0.0,
            until: Optional[float] = None) -> Verdict:
    """Settling: from `after` + `within` to `until` (default: the run's end) `signal op bound` holds at every
    sample (e.g. ``settles(run, "abs_e", "<", 1e-4, within=0.5)``). The settling time (``extra["settled_at"]``)
    is the first time from which it holds to `until`. UNTESTED if the run ends before `after` + `within` or,
    unless a sample failed, before `until`."""
    _check_op(op)
    if not within >= 0:
        raise ValueError(f"within = {within}: must be >= 0 s")
    t, x = _samples(run, signal)
    deadline = after + within
    planned = float(t[-1]) if run.planned_end_s is None else float(run.planned_end_s)  # a diverged run's too
    end = planned if until is None else float(until)
    if until is not None and not end >= deadline:
        raise ValueError(f"until = {end:.6g} s is before after + within = {deadline:.6g} s: nothing to settle in")
    check = (f"settles to {_describe(signal, op, bound)} within {within:.6g} s of {after:.6g} s, until "
             + ("the end" if until is None else f"{end:.6g} s"))
    b = _bound_values(run, signal, x, op, bound)
    if deadline > float(t[-1]):
        return _record(run, Verdict(Outcome.UNTESTED, check=check, signal=signal, during=(deadline, end),
                                    bound=bound, op=op, reason=f"the run ends at {t[-1]:.6g} s, before the deadline "
                                                               f"{deadline:.6g} s"))
    after_start = (t >= after) & (t <= end)
    holds = _holds(x, op, b) & _finite_check(x, b)
    bad = np.flatnonzero(after_start & ~holds)
    settled_at = float(t[after_start][0]) if not len(bad) else (float(t[bad[-1] + 1]) if bad[-1] + 1 < len(t)
                                                                 and t[bad[-1] + 1] <= end else None)
    v = always(run, signal, op, bound, during=(deadline, end))
    _recorder_pop(run, v)
    v.check = check
    v.extra["settled_at"] = settled_at
    if v.outcome is Outcome.FAIL:
        v.reason = (f"not settled {within:.6g} s after {after:.6g} s: {v.reason}"
                    + (f"; it settles at {settled_at:.6g} s" if settled_at is not None else "; it never settles"))
    return _record(run, v)


def in_funnel(run, during: Optional[Sequence[float]] = None) -> Verdict:
    """The prescribed performance held: |e| < ρ at every sample of `during`; UNTESTED where the run's controller
    has no funnel (ρ absent throughout the run), and as ``always`` is."""
    t, rho = _samples(run, "rho")
    if not np.isfinite(rho).any():
        return _record(run, Verdict(Outcome.UNTESTED, check="in the funnel |e| < ρ", signal="abs_e",
                                    bound="rho", op="<", reason="the run has no funnel ρ (not a "
                                                                "prescribed-performance controller)"))
    v = always(run, "abs_e", "<", "rho", during)
    _recorder_pop(run, v)
    v.check = "in the funnel: " + v.check
    return _record(run, v)


def _recorder_pop(run, verdict: Verdict) -> None:
    """Composite checks report once: the inner verdict they built on is taken back off the record."""
    if _recorder is not None and _recorder and _recorder[-1][1] is verdict:
        _recorder.pop()


def require(verdict: Verdict, *, allow_untested: bool = False) -> Verdict:
    """Raises CheckFailed unless the verdict passed (or, with allow_untested, was UNTESTED); returns it."""
    __tracebackhide__ = True
    if verdict.outcome is Outcome.FAIL or (verdict.outcome is Outcome.UNTESTED and not allow_untested):
        raise CheckFailed(verdict)
    return verdict
