"""Sampled-loop margin: the largest controller period at which a run stays clean.

The robust terms of (37), (43) make the sampled loop stiff; this finds, per
controller, how far the period can grow before the run diverges or the
command leaves the valve's range. A run is *clean* when it does not diverge
and max |u| stays within the valve's ±saturation_v over the whole run.

Search: the period doubles from the scenario's own period until a run is not
clean; the last octave is then walked upward in steps of `resolution` (2 %)
to the first period that is not clean. Bisection would not do: near the edge
clean and unclean periods alternate (Case 2's C1 diverges at 0.800, 0.810
and 0.815 ms and not at 0.805 or 0.820-0.830 ms), so a bisection lands on
whichever edge it meets. The result is the largest period below which every
period tried was clean. The plant keeps its integration step at or below the scenario's
(plant_substeps grows with the period), so only the controller's sampling
changes.
"""

from __future__ import annotations

from dataclasses import dataclass

from ehservo import _core
from ehservo.scenarios import load_case, loop_overrides


@dataclass(frozen=True)
class MarginResult:
    controller: str
    label: str
    largest_clean_period_s: float | None  # None: not clean even at the scenario's period
    first_unclean_period_s: float | None  # None: clean up to max_period_s
    reason: str  # why first_unclean_period_s is not clean


def unclean_reason(metrics: dict, valve_limit: float) -> str:
    """Why a run (its SimulationResult.metrics) is not clean, or '' if it is."""
    if metrics["diverged"]:
        return f"diverged at t = {metrics['diverged_at_s']:.4g} s"
    peak = metrics["run_max_abs_u"]
    if peak is None or peak > valve_limit:
        return f"max |u| = {peak:.3g} beyond ±{valve_limit:g}"
    return ""


def run_is_clean(config: _core.CaseConfig, controller: str, valve_limit: float) -> tuple[bool, str]:
    reason = unclean_reason(_core.simulate(config, controller, trace=False).metrics, valve_limit)
    return not reason, reason


def period_margin(
    source,
    controller: str,
    *,
    max_period_s: float = 0.02,
    resolution: float = 1.02,
    overrides: dict | None = None,
) -> MarginResult:
    """Largest clean controller period of one controller of a scenario (case number or path)."""
    if not resolution > 1:
        raise ValueError(f"resolution must be > 1, got {resolution}")
    overrides = dict(overrides or {})
    base = load_case(source, overrides)
    d = base.to_dict()
    base_period = d["simulation"]["controller_period_s"]
    limit = d["plant"]["valve"]["saturation_v"]
    label = base.label(controller)

    def clean(period: float) -> tuple[bool, str]:
        return run_is_clean(load_case(source, {**overrides, **loop_overrides(base, period)}), controller, limit)

    ok, reason = clean(base_period)
    if not ok:
        return MarginResult(controller, label, None, base_period, reason)
    good = base_period
    while good < max_period_s:  # octaves
        bad = min(good * 2, max_period_s)
        ok, bad_reason = clean(bad)
        if not ok:
            break
        good = bad
    else:
        return MarginResult(controller, label, good, None, "")
    period = good
    while True:  # the last octave, upward; `bad` is known not to be clean
        period = min(period * resolution, bad)
        if period == bad:
            return MarginResult(controller, label, good, bad, bad_reason)
        ok, reason = clean(period)
        if not ok:
            return MarginResult(controller, label, good, period, reason)
        good = period
