"""ehservo.metrics on synthetic traces with known answers, and on one real run."""

import json
import math
from types import SimpleNamespace

import numpy as np
import pytest

import ehservo
from ehservo.metrics import METRIC_KEYS, rho_inf_of, settle_time, tracking_metrics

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
    c1 = tracking_metrics(ehservo.simulate(config, "C1"), config)
    pid = tracking_metrics(ehservo.simulate(config, "PID"), config)
    for m in (c1, pid):
        assert list(m) == list(METRIC_KEYS)
        assert isinstance(m["diverged"], bool)
        for key in METRIC_KEYS[:7]:
            assert isinstance(m[key], float) and math.isfinite(m[key]) and m[key] == m[key]
        json.dumps(m, allow_nan=False)
    assert isinstance(c1["funnel_violation_share"], float)
    assert 0.0 <= c1["funnel_violation_share"] <= 1.0
    assert pid["funnel_violation_share"] is None
    assert c1["max_abs_e"] >= c1["mean_abs_e"] >= abs(c1["mean_e"])
