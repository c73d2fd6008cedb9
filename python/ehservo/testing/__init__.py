"""Closed-loop tests of one's own: assessments over a run's signals, with outcomes, margins and the interval
that failed, and (in ``ehservo.testing.plugin``, registered with pytest by the package) fixtures that make the
runs, baselines and artifacts left behind by a failing test.

    def test_tracking(ehservo_run):
        run = ehservo_run("my_scenario.toml", controller="C1")
        assert_always(run, "abs_e", "<", 2e-4, during=(1.0, 20.0))
        assert_in_funnel(run)

    def test_a_fault_drives_the_valve_safe(ehservo_rig):
        run = ehservo_rig(duration_s=1.0, faults=["freeze:position_sensor@0.5"])
        assert_response(run, ("faults", ">", 0), ("rpdo_safe", "==", 1), within=run.metrics["period_s"])

Each ``assert_*`` raises CheckFailed (an AssertionError) on FAIL, and on UNTESTED unless
``allow_untested=True``, with the outcome, the first failing interval in seconds and the margin in its
message; it returns the Verdict otherwise. The functions without ``assert_`` (``always``, ``eventually``,
``response``, ``settles``, ``in_funnel``) return the Verdict and never raise. Signals: ehservo.testing.runs.
"""

from __future__ import annotations

from typing import Optional, Sequence

from ehservo.testing.assessments import (CheckFailed, Outcome, Verdict, always, eventually, in_funnel, require,
                                         response, settles)
from ehservo.testing.baselines import Baseline, BaselineMismatch
from ehservo.testing.runs import ClosedLoopRun


def assert_always(run, signal: str, op: str, bound, during: Optional[Sequence[float]] = None, *,
                  allow_untested: bool = False) -> Verdict:
    """`signal op bound` at every sample of `during` (see ``always``)."""
    __tracebackhide__ = True  # pytest shows the caller's line, not this wrapper's
    return require(always(run, signal, op, bound, during), allow_untested=allow_untested)


def assert_eventually(run, signal: str, op: str, bound, during: Optional[Sequence[float]] = None, *,
                      allow_untested: bool = False) -> Verdict:
    """`signal op bound` at some sample of `during` (see ``eventually``)."""
    __tracebackhide__ = True
    return require(eventually(run, signal, op, bound, during), allow_untested=allow_untested)


def assert_response(run, trigger, then, within: float, during: Optional[Sequence[float]] = None,
                    hold_for: float = 0.0, *, allow_untested: bool = False) -> Verdict:
    """Every time `trigger` becomes true, `then` within `within` s (see ``response``)."""
    __tracebackhide__ = True
    return require(response(run, trigger, then, within, during, hold_for), allow_untested=allow_untested)


def assert_settles(run, signal: str, op: str, bound, within: float, after: float = 0.0,
                   until: Optional[float] = None, *, allow_untested: bool = False) -> Verdict:
    """Inside the bound from `after` + `within` on (see ``settles``)."""
    __tracebackhide__ = True
    return require(settles(run, signal, op, bound, within, after, until), allow_untested=allow_untested)


def assert_in_funnel(run, during: Optional[Sequence[float]] = None, *, allow_untested: bool = False) -> Verdict:
    """|e| < ρ at every sample (see ``in_funnel``)."""
    __tracebackhide__ = True
    return require(in_funnel(run, during), allow_untested=allow_untested)


__all__ = ["Baseline", "BaselineMismatch", "CheckFailed", "ClosedLoopRun", "Outcome", "Verdict", "always",
           "assert_always", "assert_eventually", "assert_in_funnel", "assert_response", "assert_settles",
           "eventually", "in_funnel", "response", "settles"]
