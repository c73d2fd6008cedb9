"""The metrics: the NumPy oracle (trace_metrics.py) on synthetic traces with known answers, then the C++
streaming metrics that ehservo reports (SimulationResult.metrics) against that oracle on real runs."""

import json
import math
from types import SimpleNamespace

import numpy as np
import pytest

import ehservo
from ehservo import _core
from ehservo.metrics import METRIC_KEYS
from trace_metrics import rho_inf_of, settle_time, tracking_metrics

CH = {name: i for i, name in enumerate(ehservo.TRACE_CHANNELS)}
H = 0.01  # s, the fake controller period
N = 1000  # rows: a 10 s run
RHO_INF = 0.2


def fake_config(window_s=5.0, controllers=None):
    if controllers is None:
        controllers = {"C1": {"type": "ppnarc", "performance": {"rho_inf_m": RHO_INF}}, "PID": {"type": "pid"}}
    return SimpleNamespace(metrics_window_s=window_s, controller_period_s=H,
                           to_dict=lambda: {"controllers": controllers})


def fake_trace(rows=N):
    """A trace in TRACE_CHANNELS layout with known statistics.

    e: 1.0 for t < 3 s (k < 300), 0.1 for 3 s <= t < 5 s, then in the window
       (k >= 500) alternately 0.15 and -0.05: mean 0.05, mean|e| 0.1, std 0.1.
    u: 100 before the window (must not count), 3.0 in it except -4.0 at k = 700.
    rho: NaN for k < 100, then 0.5; |e| >= rho at k = 100..299 (200 of 900),
       including k = 150 where |e| == rho exactly.
    """
    tr = np.full((rows, len(CH)), np.nan)
    k = np.arange(rows)
    tr[:, CH["t_s"]] = k * H
    e = np.where(k < 300, 1.0, 0.1)
    window = k >= 500
    e[window] = np.where(k[window] % 2 == 0, 0.15, -0.05)
    e[150] = 0.5
    tr[:, CH["e_m"]] = e
    u = np.where(window, 3.0, 100.0)
    u[700] = -4.0
    tr[:, CH["u"]] = u
    tr[:, CH["rho_m"]] = np.where(k >= 100, 0.5, np.nan)
    return tr


def result_of(trace, diverged=False):
    return SimpleNamespace(trace=trace, diverged=diverged)


def test_known_answers():
    m = tracking_metrics(result_of(fake_trace()), fake_config())
    assert list(m) == list(METRIC_KEYS)
    assert m["max_abs_e"] == pytest.approx(0.15)
    assert m["mean_e"] == pytest.approx(0.05)
    assert m["mean_abs_e"] == pytest.approx(0.1)
    assert m["rms_e"] == pytest.approx(math.sqrt((0.15**2 + 0.05**2) / 2))
    assert m["std_e"] == pytest.approx(0.1)
    assert m["rms_e"] ** 2 == pytest.approx(m["mean_e"] ** 2 + m["std_e"] ** 2)
    assert m["max_abs_u"] == pytest.approx(4.0)
    assert m["rms_u"] == pytest.approx(math.sqrt((499 * 9.0 + 16.0) / 500))
    assert m["funnel_violation_share"] == pytest.approx(200 / 900)
    assert m["settle_time_s"] == pytest.approx(3.0)
    assert m["diverged"] is False


def test_window_length_follows_config():
    # a 2 s window: the last 200 rows, still alternating 0.15 / -0.05
    m = tracking_metrics(result_of(fake_trace()), fake_config(window_s=2.0))
    assert m["mean_e"] == pytest.approx(0.05)
    assert m["max_abs_u"] == pytest.approx(3.0)  # k = 700 is outside the last 2 s
    # a 6 s window reaches back into the 0.1 stretch and u = 100
    m = tracking_metrics(result_of(fake_trace()), fake_config(window_s=6.0))
    assert m["max_abs_u"] == pytest.approx(100.0)
    assert m["mean_e"] == pytest.approx((100 * 0.1 + 500 * 0.05) / 600)


def test_no_funnel_gives_none():
    tr = fake_trace()
    tr[:, CH["rho_m"]] = np.nan
    assert tracking_metrics(result_of(tr), fake_config())["funnel_violation_share"] is None


def test_never_settles():
    tr = fake_trace()
    tr[-1, CH["e_m"]] = -RHO_INF  # |e| = rho_inf is not below it
    assert tracking_metrics(result_of(tr), fake_config())["settle_time_s"] is None


def test_settled_from_the_start():
    tr = fake_trace()
    tr[:, CH["e_m"]] = 0.01
    assert tracking_metrics(result_of(tr), fake_config())["settle_time_s"] == 0.0


def test_settle_time_helper():
    t = np.arange(6) * 0.5
    assert settle_time(t, np.array([1.0, 0.1, 1.0, 0.1, 0.1, 0.1]), 0.5) == 1.5
    assert settle_time(t, np.array([0.1, 0.1, np.nan, 0.1, 0.1, 0.1]), 0.5) == 1.5  # NaN is not settled
    assert settle_time(t, np.array([0.1] * 5 + [0.7]), 0.5) is None
    assert settle_time(t[:0], t[:0], 0.5) is None


def test_rho_inf_from_c1_or_first_funnel():
    assert rho_inf_of(fake_config()) == RHO_INF
    other = {"A": {"type": "pid"}, "B": {"performance": {"rho_inf_m": 0.3}}}
    assert rho_inf_of(fake_config(controllers=other)) == 0.3
    no_funnel = fake_config(controllers={"PID": {"type": "pid"}})
    assert rho_inf_of(no_funnel) is None
    assert tracking_metrics(result_of(fake_trace()), no_funnel)["settle_time_s"] is None
    # an explicit bound replaces the scenario's
    m = tracking_metrics(result_of(fake_trace()), no_funnel, rho_inf_m=2.0)
    assert m["settle_time_s"] == 0.0


def test_diverged_run_uses_the_rows_that_exist():
    tr = fake_trace(rows=N)[:800].copy()
    tr[-1, CH["u"]] = np.inf
    tr[-1, CH["e_m"]] = np.nan
    m = tracking_metrics(result_of(tr, diverged=True), fake_config())
    assert m["diverged"] is True
    # window: the last 500 rows written (k = 300..799) minus the non-finite last one
    k = np.arange(300, 799)
    e = np.where(k < 500, 0.1, np.where(k % 2 == 0, 0.15, -0.05))
    assert m["mean_e"] == pytest.approx(e.mean())
    assert m["max_abs_u"] == pytest.approx(100.0)
    assert m["settle_time_s"] is None
    assert m["funnel_violation_share"] == pytest.approx(201 / 700)  # the NaN e counts as outside
    json.dumps(m, allow_nan=False)


def test_empty_trace():
    m = tracking_metrics(result_of(np.zeros((0, len(CH))), diverged=True), fake_config())
    assert m["diverged"] is True
    assert all(m[k] is None for k in METRIC_KEYS if k != "diverged")


def test_wrong_layout_is_rejected():
    with pytest.raises(ValueError, match="channels"):
        tracking_metrics(result_of(np.zeros((10, 3))), fake_config())


def test_real_run_gives_json_ready_values():
    config = ehservo.load_case(2)
    c1 = ehservo.simulate(config, "C1", trace=False).metrics
    pid = ehservo.simulate(config, "PID", trace=False).metrics
    for m in (c1, pid):
        assert list(m)[: len(METRIC_KEYS)] == list(METRIC_KEYS)
        assert isinstance(m["diverged"], bool)
        for key in METRIC_KEYS[:7]:
            assert isinstance(m[key], float) and math.isfinite(m[key])
        json.dumps(m, allow_nan=False)
    assert isinstance(c1["funnel_violation_share"], float)
    assert 0.0 <= c1["funnel_violation_share"] <= 1.0
    assert pid["funnel_violation_share"] is None
    assert c1["max_abs_e"] >= c1["mean_abs_e"] >= abs(c1["mean_e"])


# -- the stream against the trace ------------------------------------------------------------------------------

def assert_same_metrics(stream: dict, trace: dict) -> None:
    """The stream's metrics equal the oracle's from the full trace: extremes exactly, sums to rounding."""
    for key in METRIC_KEYS:
        a, b = stream[key], trace[key]
        if a is None or b is None or isinstance(a, bool) or key.startswith("max_") or key == "settle_time_s":
            assert a == b, key
        else:
            assert a == pytest.approx(b, rel=1e-12, abs=0.0), key


def assert_same_whole_run_u(result, config) -> None:
    """run_max_abs_u and saturated_share against the trace's u over every row."""
    u = np.asarray(result.trace)[:, CH["u"]]
    limit = config.to_dict()["plant"]["valve"]["saturation_v"]
    finite = u[np.isfinite(u)]
    assert result.metrics["run_max_abs_u"] == (float(np.max(np.abs(finite))) if finite.size else None)
    with np.errstate(invalid="ignore"):
        assert result.metrics["saturated_share"] == pytest.approx(float(np.mean(~(np.abs(u) < limit))), abs=0.0)


def test_a_result_carries_its_window_and_the_whole_runs_max_error():
    # Case 1 starts 5 mm off the reference: its window's max |e| is a tenth of a millimetre, the run's 5 mm.
    config = ehservo.load_case(1)
    result = ehservo.simulate(config, "C1")
    m = result.metrics
    assert (m["window_start_s"], m["window_end_s"]) == pytest.approx((5.0, 10.0))
    e = np.asarray(result.trace)[:, CH["e_m"]]
    assert m["run_max_abs_e"] == float(np.max(np.abs(e[np.isfinite(e)])))
    assert m["run_max_abs_e"] > 10 * m["max_abs_e"]
    diverged = ehservo.simulate(ehservo.load_case(1, {"controllers.C1.k1": 1e5}), "C1", trace=False).metrics
    assert diverged["diverged"]  # at 0.3 ms: its window is what it produced, ending where it stopped
    assert diverged["window_start_s"] == 0.0
    assert diverged["window_end_s"] == pytest.approx(diverged["diverged_at_s"] + 1e-4)
    from ehservo.report import format_table
    table = format_table({"C1": {**m, "label": "PPNARC"}})
    assert table.splitlines()[0] == ("max|e| … RMS u over the window [5, 10) s; |e|>=rho, settle and run max|e| over "
                                     "the whole run")
    assert "run max|e|" in table.splitlines()[1]


@pytest.mark.parametrize("case", [1, 2, 3])
def test_stream_equals_trace_for_every_controller(case):
    config = ehservo.load_case(case)
    for key in config.controller_keys:
        result = ehservo.simulate(config, key)
        assert result.trace_every == 1
        assert_same_metrics(result.metrics, tracking_metrics(result, config))
        assert_same_whole_run_u(result, config)


def test_the_saturated_share_counts_u_beyond_the_rated_input_clipped_or_not():
    """Case 1's PPNARC at 0.21 ms spikes past ±10 V (the margin table); the plant has no saturation."""
    config = ehservo.load_case(1, {"simulation.controller_period_s": 2.1e-4, "simulation.plant_substeps": 3})
    result = ehservo.simulate(config, "C1")
    assert result.metrics["saturated_share"] > 0  # the premise
    assert_same_whole_run_u(result, config)


def test_stream_equals_trace_for_diverged_runs():
    """At 2 ms Case 2's PPNARC family diverges within a few samples and its ARC+ESO+NN at 0.88 s: each window
    is the last before it stopped, the diverging sample included."""
    config = ehservo.load_case(2, {"simulation.controller_period_s": 2e-3})
    diverged = 0
    for key in config.controller_keys:
        result = ehservo.simulate(config, key)
        diverged += result.diverged
        assert_same_metrics(result.metrics, tracking_metrics(result, config))
        assert_same_whole_run_u(result, config)
    assert diverged >= 2  # the premise: the test does reach the diverged path


def test_a_decimated_trace_keeps_every_nth_row_and_changes_no_metric():
    config = ehservo.load_case(2)
    full = ehservo.simulate(config, "C1")
    decimated = ehservo.simulate(config, "C1", trace_every=100)
    none = ehservo.simulate(config, "C1", trace=False)
    assert decimated.trace_every == 100 and none.trace_every == 0
    assert np.array_equal(np.asarray(decimated.trace), np.asarray(full.trace)[::100], equal_nan=True)
    assert np.asarray(none.trace).shape == (0, len(CH))
    assert decimated.metrics == full.metrics == none.metrics  # bit for bit: the same samples, the same sums


def test_the_scenario_file_sets_the_trace_and_the_call_overrides_it():
    config = ehservo.load_case(2, {"simulation.trace_every": 50, "simulation.duration_s": 6.0})
    assert ehservo.simulate(config, "C1").trace_every == 50
    assert np.asarray(ehservo.simulate(config, "C1").trace).shape[0] == 60000 // 50
    assert ehservo.simulate(config, "C1", trace_every=7).trace_every == 7
    off = ehservo.load_case(2, {"simulation.trace": False, "simulation.duration_s": 6.0})
    assert ehservo.simulate(off, "C1").trace_every == 0
    assert ehservo.simulate(off, "C1", trace=True).trace_every == 1


def test_bad_trace_options_are_refused():
    config = ehservo.load_case(2)
    with pytest.raises(ValueError, match="trace_every must be at least 1"):
        ehservo.simulate(config, "C1", trace_every=0)
    with pytest.raises(ehservo.ConfigError, match="simulation.trace_every"):
        ehservo.load_case(2, {"simulation.trace_every": 0})
    with pytest.raises(ehservo.ConfigError, match="simulation.trace"):
        ehservo.load_case(2, {"simulation.trace": 1})


def test_a_trace_that_would_not_fit_is_refused_before_the_run():
    """1e9 samples (a day at 10 kHz) of 26 channels: 208 GB. Refused at once, naming the need and the way out;
    with no trace the same scenario would run (not done here: it is a day of simulated time)."""
    if _core.available_memory_bytes() == 0:
        pytest.skip("this machine does not say how much memory is available")
    config = ehservo.load_case(2, {"simulation.duration_s": 1e5})
    with pytest.raises(MemoryError) as refused:
        ehservo.simulate(config, "C1")
    message = str(refused.value)
    assert "208 GB" in message and "--trace-every" in message and "--no-trace" in message
    assert "simulation.trace = false" in message
    assert ehservo.trace_refusal(config) == message.split(": ", 1)[1]
    off = ehservo.load_case(2, {"simulation.duration_s": 1e5, "simulation.trace": False})
    assert ehservo.trace_refusal(off, 4) == ""
