"""The README's metrics computed from a trace with NumPy: an oracle, written apart from the C++ streaming
metrics (cpp/include/ehservo/sim/run_metrics.hpp) that ehservo reports, to test them against.

The definitions are ehservo.metrics'; see its docstring.
"""

from __future__ import annotations

from typing import Any, Optional

import numpy as np

from ehservo import _core
from ehservo.metrics import METRIC_KEYS

_CHANNELS = tuple(_core.TRACE_CHANNELS)
_T = _CHANNELS.index("t_s")
_E = _CHANNELS.index("e_m")
_U = _CHANNELS.index("u")
_RHO = _CHANNELS.index("rho_m")


def rho_inf_of(config: Any) -> Optional[float]:
    """ρ∞ (m) of the scenario: C1's ``performance.rho_inf_m``.

    Falls back to the first controller that has a performance function when the
    scenario has no C1 with one; ``None`` when no controller has one.
    """
    controllers = config.to_dict().get("controllers", {})
    ordered = [controllers["C1"]] if "C1" in controllers else []
    ordered += [spec for key, spec in controllers.items() if key != "C1"]
    for spec in ordered:
        performance = spec.get("performance")
        if isinstance(performance, dict) and "rho_inf_m" in performance:
            return float(performance["rho_inf_m"])
    return None


def _float(value: float) -> Optional[float]:
    return float(value) if np.isfinite(value) else None


def _finite(x: np.ndarray) -> np.ndarray:
    return x[np.isfinite(x)]


def _window_rows(trace: np.ndarray, window_s: float, period_s: float) -> np.ndarray:
    n = int(round(window_s / period_s))
    if n <= 0:
        raise ValueError(f"metrics window {window_s} s is shorter than one sample of {period_s} s")
    return trace[-n:]


def _period_of(trace: np.ndarray, config: Any) -> float:
    period = getattr(config, "controller_period_s", None)
    if period is not None:
        return float(period)
    if trace.shape[0] >= 2:
        return float(trace[1, _T] - trace[0, _T])
    raise ValueError("config has no controller_period_s and the trace has fewer than 2 rows")


def settle_time(t: np.ndarray, e: np.ndarray, bound: float) -> Optional[float]:
    """Time of the first sample after which |e| < bound holds to the end; None if the last sample is not."""
    outside = ~(np.abs(e) < bound)  # NaN counts as outside
    if t.size == 0 or outside[-1]:
        return None
    if not outside.any():
        return float(t[0])
    last_outside = int(np.flatnonzero(outside)[-1])
    return float(t[last_outside + 1])


def funnel_violation_share(e: np.ndarray, rho: np.ndarray) -> Optional[float]:
    """Share of the samples with ρ defined (not NaN) at which |e| >= ρ; None if ρ is never defined."""
    defined = ~np.isnan(rho)
    count = int(defined.sum())
    if count == 0:
        return None
    violated = ~(np.abs(e[defined]) < rho[defined])  # a non-finite e counts as a violation
    return float(violated.sum()) / count


def tracking_metrics(result: Any, config: Any, *, rho_inf_m: Optional[float] = None) -> dict:
    """The metrics of one run (see the module docstring for each definition).

    `result`: a SimulationResult, or anything with a ``trace`` array in
    TRACE_CHANNELS layout and, optionally, ``diverged``. `config`: the
    scenario it ran (``metrics_window_s``, ``controller_period_s``,
    ``to_dict()``). `rho_inf_m` replaces the scenario's ρ∞ for settle_time_s.
    """
    trace = np.asarray(result.trace, dtype=float)
    if trace.ndim != 2 or trace.shape[1] != len(_CHANNELS):
        raise ValueError(f"trace must be rows × {len(_CHANNELS)} channels, got shape {trace.shape}")
    diverged = bool(getattr(result, "diverged", False))
    bound = rho_inf_of(config) if rho_inf_m is None else float(rho_inf_m)

    out: dict = dict.fromkeys(METRIC_KEYS)
    out["diverged"] = diverged
    if trace.shape[0] == 0:
        return out

    window = _window_rows(trace, float(config.metrics_window_s), _period_of(trace, config))
    e = _finite(window[:, _E])
    u = _finite(window[:, _U])
    # A run on its way to diverging has finite samples near 1e300: their squares overflow to inf, which
    # _float reports as None, the statistic that does not exist.
    with np.errstate(over="ignore", invalid="ignore"):
        if e.size:
            out["max_abs_e"] = _float(np.max(np.abs(e)))
            out["mean_e"] = _float(np.mean(e))
            out["mean_abs_e"] = _float(np.mean(np.abs(e)))
            out["rms_e"] = _float(np.sqrt(np.mean(e * e)))
            out["std_e"] = _float(np.std(e))
        if u.size:
            out["max_abs_u"] = _float(np.max(np.abs(u)))
            out["rms_u"] = _float(np.sqrt(np.mean(u * u)))

    out["funnel_violation_share"] = funnel_violation_share(trace[:, _E], trace[:, _RHO])
    if bound is not None and not diverged:
        out["settle_time_s"] = settle_time(trace[:, _T], trace[:, _E], bound)
    return out
