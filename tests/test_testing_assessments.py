"""ehservo.testing's assessments on signals whose answer is known: each passes, fails and is UNTESTED where it
should, with its margin (the STL robustness, checked against rtamt's) and its first failing interval."""

from __future__ import annotations

import sys
import warnings

import numpy as np
import pytest

from ehservo.testing import (CheckFailed, ClosedLoopRun, Outcome, always, assert_always, assert_response, eventually,
                             in_funnel, response, settles)

T = np.round(np.arange(0, 1.0 + 1e-9, 0.01), 10)  # 101 samples, 10 ms apart


def run_of(**signals) -> ClosedLoopRun:
    channels = {k: np.asarray(v) for k, v in signals.items()}
    channels.setdefault("e", np.zeros(len(T)))
    channels["abs_e"] = np.abs(channels["e"])
    channels.setdefault("rho", np.full(len(T), np.nan))
    return ClosedLoopRun(label="synthetic", kind="simulation", t=T, channels=channels, metrics={}, scenario_text="")


def bump(t0: float, t1: float, height: float, base: float = 0.0) -> np.ndarray:
    return np.where((T >= t0 - 1e-9) & (T <= t1 + 1e-9), height, base)


def test_always_passes_with_its_margin_and_fails_with_its_first_interval():
    x = 0.5 + bump(0.3, 0.35, 1.0) + bump(0.7, 0.72, 2.0)  # above 1 at 0.30-0.35 and at 0.70-0.72, worst 2.5
    v = always(run_of(x=x), "x", "<", 3.0)
    assert v.outcome is Outcome.PASS and v.margin == pytest.approx(0.5) and v.worst_t == pytest.approx(0.7)
    v = always(run_of(x=x), "x", "<", 1.0)
    assert v.outcome is Outcome.FAIL
    assert v.interval == pytest.approx((0.3, 0.35))  # the first failing stretch, not the worst
    assert v.margin == pytest.approx(-1.5) and v.worst_t == pytest.approx(0.7)
    assert "first failing interval [0.3, 0.35] s" in str(v) and "margin -1.5 at t = 0.7 s" in str(v)
    v = always(run_of(x=x), "x", "<", 1.0, during=(0.4, 0.6))  # the window misses both
    assert v.outcome is Outcome.PASS and v.margin == pytest.approx(0.5)


def test_always_against_another_signal_and_nothing_to_judge_is_untested():
    run = run_of(e=0.1 * np.sin(6 * T), rho=np.full(len(T), 0.2))
    assert in_funnel(run).outcome is Outcome.PASS
    assert in_funnel(run).margin == pytest.approx(0.2 - np.max(np.abs(0.1 * np.sin(6 * T))))
    tight = run_of(e=0.1 * np.sin(6 * T), rho=np.full(len(T), 0.05))
    v = in_funnel(tight)
    assert v.outcome is Outcome.FAIL and v.interval[0] == pytest.approx(0.09)  # 0.1·sin(0.54) = 0.0514
    assert in_funnel(run_of(e=np.ones(len(T)))).outcome is Outcome.UNTESTED  # no funnel at all
    assert always(run, "e", "<", 1.0, during=(2.0, 3.0)).outcome is Outcome.UNTESTED  # after the run's end


def test_eventually_takes_the_best_sample():
    x = bump(0.5, 0.5, 1.0)
    v = eventually(run_of(x=x), "x", ">=", 1.0)
    assert v.outcome is Outcome.PASS and v.margin == pytest.approx(0.0) and v.extra["first_t"] == pytest.approx(0.5)
    v = eventually(run_of(x=x), "x", ">", 1.5)
    assert v.outcome is Outcome.FAIL and v.margin == pytest.approx(-0.5) and v.interval == pytest.approx((0.0, 1.0))
    assert eventually(run_of(x=x), "x", ">", 0.5, during=(0.6, 1.0)).outcome is Outcome.FAIL


def test_response_within_a_time_and_untested_when_the_trigger_never_fires():
    fault = bump(0.4, 1.0, 1)  # latched at 0.40
    safe_in_time = bump(0.42, 1.0, 1)  # two samples later
    run = run_of(fault=fault, safe=safe_in_time)
    assert response(run, ("fault", ">", 0), ("safe", "==", 1), within=0.02).outcome is Outcome.PASS
    v = response(run, ("fault", ">", 0), ("safe", "==", 1), within=0.01)
    assert v.outcome is Outcome.FAIL and v.interval == pytest.approx((0.4, 0.41))
    assert "no response within 0.01 s of the trigger at t = 0.4 s" in v.reason
    quiet = run_of(fault=np.zeros(len(T)), safe=safe_in_time)
    v = response(quiet, ("fault", ">", 0), ("safe", "==", 1), within=0.01)
    assert v.outcome is Outcome.UNTESTED and "never fired" in v.reason
    late = run_of(fault=bump(0.99, 1.0, 1), safe=np.zeros(len(T)))  # the run ends before the deadline
    assert response(late, ("fault", ">", 0), ("safe", "==", 1), within=0.05).outcome is Outcome.UNTESTED


def test_response_that_must_hold_and_a_second_trigger_judged_on_its_own():
    trig = bump(0.2, 0.2, 1) + bump(0.6, 0.6, 1)
    resp = bump(0.21, 0.4, 1) + bump(0.62, 0.63, 1)  # the second answer lasts 20 ms only
    run = run_of(trig=trig, resp=resp)
    assert response(run, ("trig", ">", 0), ("resp", ">", 0), within=0.03).outcome is Outcome.PASS
    v = response(run, ("trig", ">", 0), ("resp", ">", 0), within=0.03, hold_for=0.1)
    assert v.outcome is Outcome.FAIL and v.interval == pytest.approx((0.62, 0.64)) and "lost at 0.64 s" in v.reason
    assert v.extra["edges"] == pytest.approx([0.2, 0.6])


def test_settles_by_its_deadline_and_reports_when_it_did():
    e = 0.01 * np.exp(-T / 0.1) + bump(0.8, 0.8, 0.002)  # decays; one late excursion at 0.8 s
    v = settles(run_of(x=e), "x", "<", 0.001, within=0.3)
    assert v.outcome is Outcome.FAIL and v.interval == pytest.approx((0.8, 0.8))
    assert v.extra["settled_at"] == pytest.approx(0.81) and "it settles at 0.81 s" in v.reason
    v = settles(run_of(x=e), "x", "<", 0.003, within=0.3)
    assert v.outcome is Outcome.PASS and v.extra["settled_at"] == pytest.approx(0.13)  # 0.01·e^-1.2 = 0.00301
    assert settles(run_of(x=e), "x", "<", 0.003, within=2.0).outcome is Outcome.UNTESTED


def test_discrete_states_compare_by_name_without_a_margin():
    valve = np.where(T < 0.5, "ACTIVE", "DISABLED")
    v = eventually(run_of(valve=valve), "valve", "==", "DISABLED")
    assert v.outcome is Outcome.PASS and v.margin is None and v.extra["first_t"] == pytest.approx(0.5)
    v = always(run_of(valve=valve), "valve", "==", "ACTIVE")
    assert v.outcome is Outcome.FAIL and v.interval == pytest.approx((0.5, 1.0)) and v.margin is None


def test_the_assert_forms_raise_on_fail_and_on_untested():
    run = run_of(x=bump(0.5, 0.5, 1.0))
    assert assert_always(run, "x", "<", 2.0).passed
    with pytest.raises(CheckFailed, match=r"FAIL: always x < 0.5 .* first failing interval \[0.5, 0.5\] s"):
        assert_always(run, "x", "<", 0.5)
    with pytest.raises(CheckFailed, match="UNTESTED"):
        assert_response(run, ("x", ">", 5), ("x", "<", 0), within=0.1)
    assert assert_response(run, ("x", ">", 5), ("x", "<", 0), within=0.1, allow_untested=True).outcome \
        is Outcome.UNTESTED
    with pytest.raises(ValueError, match="'=<' is not one of"):
        always(run, "x", "=<", 1.0)
    with pytest.raises(KeyError, match="no signal 'y'"):
        always(run, "y", "<", 1.0)


def _rtamt():
    # rtamt is in the test extra: missing, it fails. Only where its antlr4 runtime 4.7 cannot import (typing.io,
    # removed in Python 3.13) is the cross-check skipped, saying so.
    if sys.version_info >= (3, 13):
        pytest.skip("rtamt 0.4.10's antlr4-python3-runtime 4.7 imports typing.io, removed in Python 3.13")
    with warnings.catch_warnings():  # typing.io is deprecated before it is removed
        warnings.simplefilter("ignore", DeprecationWarning)
        import rtamt
    return rtamt


@pytest.mark.parametrize("seed", range(5))
def test_the_margins_are_rtamts_robustness(seed):
    # rtamt's discrete-time STL on the same samples (time in integer milliseconds, as it wants bounds that are
    # multiples of its period): always, eventually over a window, and the response's worst edge.
    rtamt = _rtamt()
    rng = np.random.default_rng(seed)
    x = np.cumsum(rng.normal(0, 0.1, len(T)))
    y = rng.normal(0, 1, len(T))
    run = run_of(x=x, y=y)
    ms = (T * 1000).round().astype(int).tolist()

    def robustness(formula: str) -> float:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            spec = rtamt.StlDiscreteTimeSpecification()
            spec.set_sampling_period(10, "ms", 0.1)
            spec.declare_var("x", "float")
            spec.declare_var("y", "float")
            spec.declare_var("out", "float")
            spec.spec = f"out = {formula}"
            spec.parse()
            return spec.evaluate({"time": ms, "x": x.tolist(), "y": y.tolist()})[0][1]

    assert always(run, "x", "<", 0.3).margin == pytest.approx(robustness("always(x < 0.3)"))
    assert always(run, "x", ">", -0.2, during=(0.0, 0.5)).margin == pytest.approx(
        robustness("always[0ms,500ms](x > -0.2)"))
    assert eventually(run, "y", ">", 1.0, during=(0.0, 0.3)).margin == pytest.approx(
        robustness("eventually[0ms,300ms](y > 1.0)"))
    v = response(run, ("x", ">", float(np.median(x))), ("y", ">", 0.5), within=0.05, during=(0.0, 0.95))
    assert v.extra["edges"]
    assert v.margin == pytest.approx(min(
        robustness(f"eventually[{int(round(te * 1000))}ms,{int(round(te * 1000)) + 50}ms](y > 0.5)")
        for te in v.extra["edges"]))


def test_a_window_past_the_run_can_fail_but_not_pass():
    x = np.zeros(len(T))
    v = always(run_of(x=x), "x", "<", 1.0, during=(0.5, 100.0))  # a run shortened under a check of 100 s
    assert v.outcome is Outcome.UNTESTED and "the run covers [0, 1.01] s, not all of the window [0.5, 100] s" in v.reason
    v = always(run_of(x=bump(0.6, 0.6, 2.0)), "x", "<", 1.0, during=(0.5, 100.0))
    assert v.outcome is Outcome.FAIL and v.interval == pytest.approx((0.6, 0.6))  # what it saw already fails
    assert eventually(run_of(x=x), "x", ">", 1.0, during=(0.5, 100.0)).outcome is Outcome.UNTESTED
    assert eventually(run_of(x=bump(0.7, 0.7, 2.0)), "x", ">", 1.0, during=(0.5, 100.0)).outcome is Outcome.PASS
    funnel = run_of(e=np.zeros(len(T)), rho=np.full(len(T), 0.1))
    v = in_funnel(funnel, during=(0.0, 5.0))
    assert v.outcome is Outcome.UNTESTED and "the run covers" in v.reason
    assert always(run_of(x=x), "x", "<", 1.0, during=(0.0, 1.01)).outcome is Outcome.PASS  # the last sample's period
    assert settles(run_of(x=x), "x", "<", 1.0, within=0.1, until=5.0).outcome is Outcome.UNTESTED


def test_nan_samples_are_not_judged_and_a_window_of_nans_is_untested():
    x = np.where(np.isclose(T, 0.5), np.nan, 0.0)
    x[np.isclose(T, 0.3)] = np.nan
    assert always(run_of(x=x), "x", "<", 1.0).outcome is Outcome.PASS
    assert eventually(run_of(x=x), "x", ">", -1.0).outcome is Outcome.PASS
    v = eventually(run_of(x=np.full(len(T), np.nan)), "x", ">", 0.0)
    assert v.outcome is Outcome.UNTESTED and v.reason == "no sample in the window can be judged"


def test_equality_margins_and_the_bound_itself():
    ones = np.ones(len(T))
    v = always(run_of(x=ones), "x", "==", 1.0)
    assert v.outcome is Outcome.PASS and v.margin == 0.0 and not np.signbit(v.margin)
    v = always(run_of(x=ones + bump(0.4, 0.4, 0.5)), "x", "==", 1.0)
    assert v.outcome is Outcome.FAIL and v.margin == pytest.approx(-0.5)
    v = always(run_of(x=0.2 + T), "x", "!=", 0.0)
    assert v.outcome is Outcome.PASS and v.margin == pytest.approx(0.2)
    v = always(run_of(x=T - 0.5), "x", "!=", 0.0)
    assert v.outcome is Outcome.FAIL and v.margin == pytest.approx(0.0) and v.interval == pytest.approx((0.5, 0.5))
    # On the funnel's edge |e| = ρ the funnel is left: strict, as (9) has it.
    edge = run_of(e=np.full(len(T), 0.1), rho=np.full(len(T), 0.1))
    v = in_funnel(edge)
    assert v.outcome is Outcome.FAIL and v.margin == 0.0


def test_a_late_edge_is_left_out_and_a_hold_may_start_at_any_sample_in_time():
    trig = bump(0.2, 0.2, 1) + bump(0.99, 0.99, 1)
    resp = bump(0.21, 0.5, 1)
    v = response(run_of(trig=trig, resp=resp), ("trig", ">", 0), ("resp", ">", 0), within=0.05)
    assert v.outcome is Outcome.PASS and v.margin == pytest.approx(1.0)  # the edge at 0.99 s is not judged
    assert "the run ended before the answer to 1 could be judged" in v.reason
    late_hold = bump(0.21, 0.21, 1) + bump(0.23, 0.5, 1)  # a blip, then an answer that holds
    v = response(run_of(trig=bump(0.2, 0.2, 1), resp=late_hold), ("trig", ">", 0), ("resp", ">", 0), within=0.05,
                 hold_for=0.1)
    assert v.outcome is Outcome.PASS and v.margin == pytest.approx(1.0)
    short = bump(0.21, 0.25, 1, base=-1.0)
    v = response(run_of(trig=bump(0.2, 0.2, 1), resp=short), ("trig", ">", 0), ("resp", ">", 0), within=0.05,
                 hold_for=0.1)
    assert v.outcome is Outcome.FAIL and v.margin == pytest.approx(-1.0)  # the hold's worst sample
    assert v.interval == pytest.approx((0.21, 0.26))
    v = response(run_of(trig=bump(0.95, 0.95, 1), resp=bump(0.96, 1.0, 1)), ("trig", ">", 0), ("resp", ">", 0),
                 within=0.02, hold_for=0.1)
    assert v.outcome is Outcome.UNTESTED  # it holds to the end, which comes before the 0.1 s
    already = response(run_of(trig=np.ones(len(T)), resp=bump(0.51, 1.0, 1)), ("trig", ">", 0), ("resp", ">", 0),
                       within=0.02, during=(0.5, 1.0))
    assert already.outcome is Outcome.PASS and already.extra["edges"] == pytest.approx([0.5])


def test_eventually_fails_over_its_window_and_settles_until_a_time():
    v = eventually(run_of(x=bump(0.2, 0.2, 1.0)), "x", ">", 0.5, during=(0.6, 1.0))
    assert v.outcome is Outcome.FAIL and v.interval == pytest.approx((0.6, 1.0))
    e = 0.01 * np.exp(-T / 0.1) + bump(0.8, 0.8, 0.002)
    v = settles(run_of(x=e), "x", "<", 0.001, within=0.3, until=0.7)  # the excursion at 0.8 s is after
    assert v.outcome is Outcome.PASS and v.extra["settled_at"] == pytest.approx(0.24)
    with pytest.raises(ValueError, match=r"until = 0.2 s is before after \+ within = 0.3 s"):
        settles(run_of(x=e), "x", "<", 0.001, within=0.3, until=0.2)


def test_comparisons_that_cannot_mean_what_they_say_are_refused_by_name():
    run = run_of(x=np.zeros(len(T)), valve=np.where(T < 0.5, "ACTIVE", "DISABLED"))
    run.states["valve"] = ("ACTIVE", "DISABLED", "HOLD")
    with pytest.raises(ValueError, match=r"bound 'rh0': x is a number, so its bound must be a number or the name of "
                                         r"a signal of synthetic \(x, valve, e, abs_e, rho\)"):
        always(run, "x", "<", "rh0")
    with pytest.raises(ValueError, match=r"'ACTIV' is not a state of valve: ACTIVE, DISABLED, HOLD"):
        eventually(run, "valve", "==", "ACTIV")
    with pytest.raises(ValueError, match=r"valve < 'HOLD': states compare by == or != only"):
        always(run, "valve", "<", "HOLD")
    with pytest.raises(ValueError, match=r"bound 1: valve is a state"):
        always(run, "valve", "==", 1)
    with pytest.raises(ValueError, match="NaN compares false with everything"):
        always(run, "x", "<", float("nan"))
    with pytest.raises(ValueError, match="'=<' is not one of"):
        always(run, "x", "=<", 1.0, during=(5.0, 6.0))  # refused even where nothing would be judged
    with pytest.raises(ValueError, match="'=<' is not one of"):
        settles(run, "x", "=<", 1.0, within=5.0)


def test_a_run_that_stopped_short_of_its_planned_end_passes_nothing():
    """A simulation that diverged at 1 s of a planned 2 s: what it saw can fail, but nothing passes."""
    short = run_of(x=np.full(len(T), 0.5))
    short.planned_end_s = 2.0
    v = always(short, "x", "<", 1.0)
    assert v.outcome is Outcome.UNTESTED and "not all of the window [0, 2] s" in v.reason
    assert always(short, "x", ">", 1.0).outcome is Outcome.FAIL  # what it saw fails
    assert settles(short, "x", "<", 1.0, within=0.1).outcome is Outcome.UNTESTED
    whole = run_of(x=np.full(len(T), 0.5))
    whole.planned_end_s = 1.0  # ran to its end: judged as usual
    assert always(whole, "x", "<", 1.0).outcome is Outcome.PASS
    assert settles(whole, "x", "<", 1.0, within=0.1).outcome is Outcome.PASS


def test_settling_counts_its_time_from_after():
    early = run_of(x=0.5 + bump(0.45, 0.46, 1.0))  # out of the band at 0.45 s: before 0.3 + 0.2, after 0.2
    assert settles(early, "x", "<", 1.0, within=0.2, after=0.3).outcome is Outcome.PASS
    late = run_of(x=0.5 + bump(0.55, 0.56, 1.0))
    v = settles(late, "x", "<", 1.0, within=0.2, after=0.3)
    assert v.outcome is Outcome.FAIL and v.interval == pytest.approx((0.55, 0.56))
    assert v.extra["settled_at"] == pytest.approx(0.57)


def test_the_failure_figure_draws_the_bound_and_shades_the_first_failing_interval():
    from matplotlib.patches import Polygon, Rectangle

    from ehservo.testing.artifacts import verdict_figure

    def drawn(fig):
        ax = fig.axes[-1]
        levels = [float(line.get_ydata()[0]) for line in ax.get_lines()
                  if len(set(np.asarray(line.get_ydata(), float))) == 1 and line.get_linestyle() == "--"]
        spans = [p.get_path().get_extents().transformed(p.get_patch_transform()).intervalx if isinstance(p, Rectangle)
                 else (p.get_xy()[:, 0].min(), p.get_xy()[:, 0].max()) for p in ax.patches
                 if isinstance(p, (Polygon, Rectangle))]
        return levels, spans

    run = run_of(x=0.5 + bump(0.3, 0.35, 1.0))
    levels, spans = drawn(verdict_figure(run, always(run, "x", "<", 1.0)))
    assert levels == [1.0] and spans == [pytest.approx((0.3, 0.35))]

    states = run_of(valve=np.full(len(T), "ACTIVE"))  # never DISABLED: the bound's level is drawn all the same
    v = eventually(states, "valve", "==", "DISABLED")
    levels, spans = drawn(verdict_figure(states, v))
    assert levels == [1.0] and spans == [pytest.approx(v.interval)]  # ACTIVE at 0, DISABLED at 1
