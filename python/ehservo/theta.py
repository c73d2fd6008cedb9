"""θ of model (6) and a plant's physical parameters, one from the other:

    θ1 = b/m,  θ2 = βe/m,  θ3 = βe·Ci/m,  θ4 = βe·kq/m

(b viscous friction, βe bulk modulus, Ci internal leakage, kq valve gain, m mass; docs/derivation.md)."""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

# The plant table's keys of θ's physical parameters, in the order they enter θ.
PHYSICAL_KEYS = ("viscous_friction_n_s_per_m", "bulk_modulus_pa", "internal_leakage_m3_per_s_pa", "valve_gain_kq")


def of_plant(plant: Mapping) -> np.ndarray:
    """θ of a plant table (a scenario's to_dict()["plant"])."""
    m, beta = float(plant["mass_kg"]), float(plant["bulk_modulus_pa"])
    return np.array([float(plant["viscous_friction_n_s_per_m"]) / m, beta / m,
                     beta * float(plant["internal_leakage_m3_per_s_pa"]) / m, beta * float(plant["valve_gain_kq"]) / m])


def physical(theta: Sequence[float], mass_kg: float) -> dict[str, float]:
    """The plant table's values that give θ at mass `mass_kg` (the inverse of of_plant)."""
    th = [float(t) for t in theta]
    return dict(zip(PHYSICAL_KEYS, (th[0] * mass_kg, th[1] * mass_kg, th[2] / th[1], th[3] / th[1])))
