"""From the least-squares estimate to what is written: the not-identified rule, the box rule, and the nuisance terms
of the written model (docs/identification.md)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from ehservo.identification import equations as eq

MAX_RELATIVE_HALF_WIDTH = 0.5  # identified: 0 outside the 95 % interval and half-width ≤ 50 % of the estimate
# A whitened residual with |lag-1 autocorrelation| above this is reported as not white: the model misses something
# the data hold (a disturbance, friction) or the log has no sensor noise, and that problem's intervals do not hold.
WHITENESS_LIMIT = 0.2
# Beyond the interval rule, an equation's parameters are all not identified when the equation does not explain the
# data or the data do not excite it: its whitened residual's |lag-1| above EXPLAINED_LAG1 (a term the model lacks
# dominates what is left, e.g. a disturbance d1 in the mechanics: 0.999 where the noise alone gives about 0), or
# the condition number of its column-scaled matrix above MAX_CONDITION (persistence of excitation: the columns
# nearly dependent).
EXPLAINED_LAG1 = 0.5
MAX_CONDITION = 1e6
WIDEN_FACTOR = 3.0      # box half-width: 3 × the 95 % half-width (about 6 σ) ...
RELATIVE_FLOOR = 0.25   # ... and at least 25 % of θ̂ (βe's drift with temperature and air, the model's bias)
POSITIVE_FLOOR = 0.1    # θ2, θ4 > 0: their lower bound no lower than a tenth of θ̂ (θ̂4 divides u_a, θ4min ks3 (43))
# Nuisance terms that cannot be negative (the plant's schema: drag, leakage >= 0); spring and force take any sign.
NON_NEGATIVE = {"quadratic_drag_per_kg", "external_leakage_1", "external_leakage_2"}
# nuisance parameter → its key in [plant.unmodelled]; the constant force has none.
UNMODELLED_KEYS = {
    "quadratic_drag_per_kg": "quadratic_drag_n_s2_per_m2",
    "spring_per_kg": "load_spring_n_per_m",
    "external_leakage_1": "external_leakage_1_m3_per_s_pa",
    "external_leakage_2": "external_leakage_2_m3_per_s_pa",
}


@dataclass(frozen=True)
class Nuisance:
    """One nuisance parameter: its estimate (per kg, as in the regression), standard error, 95 % interval and
    whether the data determine it."""

    estimate: float
    standard_error: float
    lower: float
    upper: float
    identified: bool


def trusted(lag1_whitened: Mapping[str, float], condition_number: float) -> bool:
    """Whether one least-squares problem's parameters can be identified at all (EXPLAINED_LAG1, MAX_CONDITION)."""
    return bool(max(abs(v) for v in lag1_whitened.values()) <= EXPLAINED_LAG1 and condition_number <= MAX_CONDITION)


def identified(estimate: float, lower: float, upper: float, non_negative: bool) -> bool:
    """The not-identified rule: identified when 0 lies outside the 95 % interval, its half-width is at most
    MAX_RELATIVE_HALF_WIDTH of the estimate, and a parameter that cannot be negative came out positive."""
    if not (np.isfinite(lower) and np.isfinite(upper)) or lower <= 0 <= upper:
        return False
    return bool((upper - lower) / 2 <= MAX_RELATIVE_HALF_WIDTH * abs(estimate) and (estimate > 0 or not non_negative))


def parameter_box(theta: np.ndarray, lower: np.ndarray, upper: np.ndarray, flags: Sequence[bool],
                  prior_min: np.ndarray, prior_max: np.ndarray, widen_factor: float,
                  relative_floor: float) -> tuple[np.ndarray, np.ndarray]:
    """theta_min, theta_max: θ̂ ∓ max(widen_factor × 95 % half-width, relative_floor × θ̂) for an identified θ_i,
    clipped at 0 for θ1, θ3 and at POSITIVE_FLOOR × θ̂ for θ2, θ4; the prior's bounds for one not identified."""
    half = np.maximum(widen_factor * (upper - lower) / 2, relative_floor * np.abs(theta))
    floor = np.array([0.0, POSITIVE_FLOOR, 0.0, POSITIVE_FLOOR]) * theta
    ok = np.asarray(flags)
    return np.where(ok, np.maximum(theta - half, floor), prior_min), np.where(ok, theta + half, prior_max)


def _physical(name: str, mass_kg: float, theta2: float) -> float:
    """Factor from a nuisance parameter per kg to the plant's: m for f1's forces, 1/θ2 = m/βe for f2's leakage."""
    return mass_kg if name in eq.MECHANICS_NUISANCE else 1.0 / theta2


def unmodelled(nuisance: Mapping[str, Nuisance], scenario: Mapping, mass_kg: float, theta2: float) -> dict:
    """[plant.unmodelled] of the identified scenario: each identified term, the scenario's own value elsewhere."""
    out = dict(scenario["plant"]["unmodelled"])
    for name, key in UNMODELLED_KEYS.items():
        if nuisance[name].identified:
            out[key] = nuisance[name].estimate * _physical(name, mass_kg, theta2)
    return out


def nuisance_used(nuisance: Mapping[str, Nuisance], scenario: Mapping, mass_kg: float,
                  theta2: float) -> dict[str, float]:
    """The nuisance parameters per kg of the written model, the one the replay runs: unmodelled()'s values, and
    the constant force where identified (0 otherwise: the scenario has no such term)."""
    written = unmodelled(nuisance, scenario, mass_kg, theta2)
    used = {name: written[key] / _physical(name, mass_kg, theta2) for name, key in UNMODELLED_KEYS.items()}
    force = nuisance["constant_force_per_kg"]
    used["constant_force_per_kg"] = force.estimate if force.identified else 0.0
    return used
