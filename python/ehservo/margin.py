"""Sampled-loop margin: the largest controller period at which a run stays clean.

The robust terms of (37), (43) make the sampled loop stiff; this finds, per
controller, how far the period can grow before the run diverges or the
command leaves the valve's range. A run is *clean* when it does not diverge
and max |u| stays within the valve's ±saturation_v over the whole run.

Search: the period grows geometrically from the scenario's own period until a
run is not clean, then bisects on a log scale between the last clean and the
first unclean period. The plant keeps its integration step at or below the
scenario's (plant_substeps grows with the period), so only the controller's
sampling changes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ehservo import _core
from ehservo.scenarios import load_case

_U = _core.TRACE_CHANNELS.index("u")


@dataclass(frozen=True)
class MarginResult:
    controller: str
    label: str
    largest_clean_period_s: float | None  # None: not clean even at the scenario's period
    first_unclean_period_s: float | None  # None: clean up to max_period_s
    reason: str  # why first_unclean_period_s is not clean


def run_is_clean(config: _core.CaseConfig, controller: str, valve_limit: float) -> tuple[bool, str]:
    result = _core.simulate(config, controller)
    if result.diverged:
        return False, f"diverged at t = {result.diverged_at_s:.4g} s"
    peak = float(np.max(np.abs(result.trace[:, _U])))
    if peak > valve_limit:
        return False, f"max |u| = {peak:.3g} beyond ±{valve_limit:g}"
    return True, ""


def _config_at(source, period_s: float, base_period_s: float, base_substeps: int, overrides):
    plant_step = base_period_s / base_substeps
    substeps = max(1, math.ceil(period_s / plant_step - 1e-9))
    return load_case(
        source,
        {**overrides, "simulation.controller_period_s": period_s, "simulation.plant_substeps": substeps},
    )


def period_margin(
    source,
    controller: str,
    *,
    max_period_s: float = 0.02,
    growth: float = 2.0,
    bisections: int = 6,
    overrides: dict | None = None,
) -> MarginResult:
    """Largest clean controller period of one controller of a scenario (case number or path)."""
    overrides = dict(overrides or {})
    base = load_case(source, overrides)
    d = base.to_dict()
    base_period = d["simulation"]["controller_period_s"]
    base_substeps = d["simulation"]["plant_substeps"]
    limit = d["plant"]["valve"]["saturation_v"]
    label = base.label(controller)

    def clean(period: float) -> tuple[bool, str]:
        return run_is_clean(_config_at(source, period, base_period, base_substeps, overrides), controller, limit)

    ok, reason = clean(base_period)
    if not ok:
        return MarginResult(controller, label, None, base_period, reason)
    good, bad, bad_reason = base_period, None, ""
    period = base_period
    while period < max_period_s:
        period = min(period * growth, max_period_s)
        ok, reason = clean(period)
        if not ok:
            bad, bad_reason = period, reason
            break
        good = period
    if bad is None:
        return MarginResult(controller, label, good, None, "")
    for _ in range(bisections):
        mid = math.sqrt(good * bad)
        ok, reason = clean(mid)
        if ok:
            good = mid
        else:
            bad, bad_reason = mid, reason
    return MarginResult(controller, label, good, bad, bad_reason)
