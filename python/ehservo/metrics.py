"""Tracking metrics of one closed-loop run: what each one is.

The simulator computes them as the run goes, in C++ (``sim/run_metrics.hpp``), from every sample and
without the trace: ``SimulationResult.metrics``. So a run of any length needs no trace for them, and a
decimated trace never changes them.

Definitions (the paper's Tables 3-4 compute "over the last 5 s"; it does not say
what its "Average μ" and "Mean Square σ" are, so every common reading is given):

window
    The last ``config.metrics_window_s`` seconds of the samples the run produced:
    ``round(window_s / h)`` samples (ties to even), h the controller period. A
    run that diverged produced fewer; its window is the last ``window_s``
    before it stopped (the sample at which it diverged included), and its
    ``diverged`` flag says so.
max_abs_e, mean_e, mean_abs_e, rms_e, std_e
    Over the window, of the true tracking error e = x1 - x1d (m). ``std_e`` is
    the population standard deviation (ddof = 0), so rms_e² = mean_e² + std_e².
max_abs_u, rms_u
    Over the window, of the controller's command u (before any valve
    saturation of the plant).
funnel_violation_share
    Over the whole run (not only the window): among the samples at which the
    controller's funnel ρ(t) is defined, the share with |e| >= ρ. ``None`` for
    controllers without a funnel (PID, ARC+ESO+NN), whose ρ channel is NaN.
settle_time_s
    Over the whole run: the time of the first sample after which |e| stays
    below ρ∞ until the end, ρ∞ being the scenario's C1 ``performance.rho_inf_m``.
    ``None`` if the last sample is not below ρ∞ (never settles; always for a
    diverged run) or the scenario has no performance function. A run whose
    |e| only dips below ρ∞ near the end "settles" then: read it with max_abs_e.

window_start_s, window_end_s
    The window the statistics above cover, [start, end) in seconds: a table
    or summary prints it with them (``max_abs_e`` is the window's, not the
    run's).
run_max_abs_e, run_max_abs_u, saturated_share, diverged_at_s
    Beyond the README's columns (``SimulationResult.metrics`` has them after
    METRIC_KEYS): over the whole run, the largest |e| (the start's transient
    included: Case 1's is its 5 mm initial error, where its window's is
    0.1 mm) and |u| and the share of the
    samples whose u is at or beyond the valve's rated input
    ``plant.valve.saturation_v``, whether or not the plant clips it (a
    non-finite u counts as saturated); when a diverged run stopped (None if
    it did not).

Non-finite samples (the last row of a diverged run) are left out of every
statistic; a statistic with no finite sample is ``None``. Every value is a
Python float, bool or None, ready for JSON.

Sums: Neumaier's compensated summation (Kahan-Babuska), whose error does not grow with the number of
samples; the standard deviation from compensated sums of the samples shifted by the window's first.
"""

METRIC_KEYS = (
    "max_abs_e",
    "mean_e",
    "mean_abs_e",
    "rms_e",
    "std_e",
    "max_abs_u",
    "rms_u",
    "funnel_violation_share",
    "settle_time_s",
    "diverged",
)
"""Keys of SimulationResult.metrics, in the order reports print them."""

RUN_KEYS = ("window_start_s", "window_end_s", "run_max_abs_e", "run_max_abs_u", "saturated_share")
"""After METRIC_KEYS in every record a report writes (caseN.json, the tables): the window METRIC_KEYS' statistics
cover, then the whole run's."""
