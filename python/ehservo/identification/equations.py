"""The model of eq. (6), linear in θ = [b/m, βe/m, βe·Ci/m, βe·kq/m], integrated over each sample interval, and its
replay against measured data.

Over [t_k, t_k+1] the left side of each equation is the exact increment of a measured state; the right side is the
integral of the regressors. The trapezoid alone underestimates the integral of a sinusoid of frequency ω by
(ωT)²/12, 0.2 % at the 25 Hz hydraulic mode and 1 kHz: on the pressure force beside the small θ1·v, and on the
leakage terms, it left θ1 0.7-1.5 % and θ3 0.1-0.9 % off on noise-free data, and on a velocity regressor θ2, θ4
0.2 %, many standard errors of a long run. Its end correction −T²/12·(f′_k+1 − f′_k), with f′ by central
differences, gives the four-point rule T·(−f_k−1 + 13·f_k + 13·f_k+1 − f_k+2)/24, whose error is O((ωT)⁴). The
opening is held over the interval, so a flow term is x_v,k times the integral of g/V, g on the branch of x_v,k's
sign at all four points.

The external leakage of f2 and the quadratic drag, spring and constant force of f1 are regressors of their own
(nuisance parameters), so that they do not bias θ.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Callable, Mapping, Sequence

import numpy as np

from ehservo.identification.logs import Segment

THETA_NAMES = ("theta1", "theta2", "theta3", "theta4")
# dv/dt gains −c·v|v| − k·x + f0 per unit mass (f1 of eq. (6)): c/m (1/m), k/m (1/s²), f0/m (m/s²).
MECHANICS_NUISANCE = ("quadratic_drag_per_kg", "spring_per_kg", "constant_force_per_kg")
# −βe·Ce_i/m·p_i in chamber i (f2 of eq. (6)): βe·Ce_i/m in m³/(s·kg), as θ3.
CHAMBER_NUISANCE = ("external_leakage_1", "external_leakage_2")
MECHANICS_NAMES = ("theta1",) + MECHANICS_NUISANCE
CHAMBER_NAMES = ("theta2", "theta3", "theta4") + CHAMBER_NUISANCE


@dataclass(frozen=True)
class KnownModel:
    """What the identification is told of the cylinder: the rig scenario's [controller_model]."""

    mass_kg: float
    area_a1_m2: float
    area_a2_m2: float
    volume_v01_m3: float
    volume_v02_m3: float
    supply_pressure_pa: float
    return_pressure_pa: float

    @classmethod
    def from_scenario(cls, scenario: Mapping) -> KnownModel:
        """From a scenario's to_dict()."""
        known = scenario["controller_model"]
        return cls(**{f.name: float(known[f.name]) for f in fields(cls)})

    def volumes(self, x):
        """V1 = V01 + A1·x, V2 = V02 − A2·x (after eq. (1)), m³."""
        return self.volume_v01_m3 + self.area_a1_m2 * x, self.volume_v02_m3 - self.area_a2_m2 * x

    def valve_roots(self, p1, p2, opening):
        """g1, g2 of eq. (7) on the branch of the opening's sign, as signed roots sign(d)·√|d| like the plant's
        orifice law (eq. (2)): for x_v ≥ 0 g1 = √(ps − p1), g2 = √(p2 − pr); for x_v < 0 g1 = √(p1 − pr),
        g2 = √(ps − p2)."""
        ps, pr = self.supply_pressure_pa, self.return_pressure_pa
        opening_up = np.asarray(opening) >= 0
        return (np.where(opening_up, signed_sqrt(ps - p1), signed_sqrt(p1 - pr)),
                np.where(opening_up, signed_sqrt(p2 - pr), signed_sqrt(ps - p2)))

    def hydraulic_natural_frequency_hz(self, theta2: float, x: float = 0.0) -> float:
        """√(θ2·(A1²/V1 + A2²/V2))/2π: the mode of the oil springs against the mass at position x."""
        v1, v2 = self.volumes(x)
        return float(np.sqrt(theta2 * (self.area_a1_m2 ** 2 / v1 + self.area_a2_m2 ** 2 / v2)) / (2 * np.pi))


def signed_sqrt(d):
    """sign(d)·√|d|."""
    return np.sign(d) * np.sqrt(np.abs(d))


def interval_integrals(f: np.ndarray, period_s: float) -> np.ndarray:
    """∫ f over the intervals [t_k, t_k+1], k = 1 … n − 3, of samples f_0 … f_n−1 one period apart: the four-point
    rule (the trapezoid with its end correction, see the module's docstring)."""
    return period_s * (13 * (f[1:-2] + f[2:-1]) - f[:-3] - f[3:]) / 24


def held_integrals(opening: np.ndarray, up: np.ndarray, down: np.ndarray, period_s: float) -> np.ndarray:
    """∫ x_v,k·h over the same intervals, x_v,k held over its interval and h = `up` where x_v,k ≥ 0, `down` where
    it is negative (each integrated on its own branch at all four points)."""
    held = opening[1:-2]
    return held * np.where(held >= 0, interval_integrals(up, period_s), interval_integrals(down, period_s))


def increments(s: np.ndarray) -> np.ndarray:
    """s_k+1 − s_k over the same intervals."""
    return s[2:-1] - s[1:-2]


def force_rate_steps(seg: Segment, model: KnownModel) -> np.ndarray:
    """J_k/θ4 at the samples k = 1 … n − 2: the step of d/dt (A1·p1 − A2·p2)/m where the held opening steps from
    x_v,k−1 to x_v,k, A1/V1·Δ(g1·x_v) + A2/V2·Δ(g2·x_v) at the sampled pressures (the flow terms of eq. (6))."""
    v1, v2 = model.volumes(seg.x[1:-1])
    p1, p2 = seg.p1[1:-1], seg.p2[1:-1]

    def flow(opening):
        g1, g2 = model.valve_roots(p1, p2, opening)
        return (model.area_a1_m2 / v1 * g1 + model.area_a2_m2 / v2 * g2) * opening

    return flow(seg.spool[1:-1]) - flow(seg.spool[:-2])


def mechanics_regression(seg: Segment, model: KnownModel, period_s: float,
                         theta4: float) -> tuple[np.ndarray, np.ndarray]:
    """eq. (3)/(6) over each interval: Δv − ∫(A1·p1 − A2·p2)/m = −θ1·∫v − (c/m)·∫v|v| − (k/m)·∫x + (f0/m)·T.
    Returns (Y, X) as one block: Y rows × 1, X rows × 1 × MECHANICS_NAMES.

    The pressures' slope steps at every sample with the held opening, and the four-point rule's central
    differences take half of each step for the slope inside the interval: its result is short by
    T²/24·(J_k + J_k+1), J the step of the integrand's slope. Left uncorrected this biased θ1, a small term beside
    the pressure force, by 1 % at 1 kHz (10 % at 500 Hz). J is θ4 times force_rate_steps, θ4 from the chambers."""
    integral = lambda f: interval_integrals(f, period_s)  # noqa: E731
    m = model.mass_kg
    steps = theta4 * force_rate_steps(seg, model)
    force = integral((model.area_a1_m2 * seg.p1 - model.area_a2_m2 * seg.p2) / m)
    y = increments(seg.v) - force - period_s ** 2 / 24 * (steps[:-1] + steps[1:])
    X = np.column_stack([-integral(seg.v), -integral(seg.v * np.abs(seg.v)), -integral(seg.x),
                         np.full(len(y), period_s)])
    return y[:, None], X[:, None, :]


def chamber_regressions(seg: Segment, model: KnownModel, period_s: float):
    """eq. (1)/(6) of each chamber over each interval, in Pa:
        Δp1 = ∫(m/V1)·(−θ2·A1·v − θ3·Δp − βe·Ce1/m·p1) + θ4·x_v·∫(m/V1)·g1
        Δp2 = ∫(m/V2)·( θ2·A2·v + θ3·Δp − βe·Ce2/m·p2) − θ4·x_v·∫(m/V2)·g2
    The compressibility terms integrate exactly, dV1/dt = A1·v and dV2/dt = −A2·v giving ∫(m/V1)·A1·v = m·Δln V1
    and ∫(m/V2)·A2·v = −m·Δln V2: the position sensor's increments, whose noise below 80 Hz is far under the
    velocity sensor's (1 µm against 0.5 mm/s). With the velocity there instead, its noise attenuated θ2 and θ4
    by several % where the motion was small (a bias the intervals do not show).
    Returns (Y, X) of the two chambers as blocks: Y rows × 2, X rows × 2 × CHAMBER_NAMES. The fit weights each
    chamber by its own residual (least_squares, step 3)."""
    integral = lambda f: interval_integrals(f, period_s)  # noqa: E731
    m = model.mass_kg
    v1, v2 = model.volumes(seg.x)
    k1, k2 = m / v1, m / v2
    dp = seg.p1 - seg.p2
    g1_up, g2_up = model.valve_roots(seg.p1, seg.p2, 1.0)
    g1_down, g2_down = model.valve_roots(seg.p1, seg.p2, -1.0)
    none = np.zeros(len(seg) - 3)
    X1 = np.column_stack([-m * increments(np.log(v1)), -integral(k1 * dp),
                          held_integrals(seg.spool, k1 * g1_up, k1 * g1_down, period_s), -integral(k1 * seg.p1), none])
    X2 = np.column_stack([-m * increments(np.log(v2)), integral(k2 * dp),
                          -held_integrals(seg.spool, k2 * g2_up, k2 * g2_down, period_s), none, -integral(k2 * seg.p2)])
    return np.column_stack([increments(seg.p1), increments(seg.p2)]), np.stack([X1, X2], axis=1)


def _rk4(rate: Callable, state0: np.ndarray, smooth: np.ndarray, held: np.ndarray, period_s: float) -> np.ndarray:
    """Integrates ds/dt = rate(s, inputs, held) over the samples, RK4 one step a period: `smooth` inputs (one row a
    sample) linear between samples, `held[k]` constant over period k."""
    out = np.empty((len(smooth), len(state0)))
    out[0] = s = np.asarray(state0, dtype=float)
    h = period_s
    for k in range(len(smooth) - 1):
        a, b = smooth[k], smooth[k + 1]
        mid = 0.5 * (a + b)
        k1 = rate(s, a, held[k])
        k2 = rate(s + 0.5 * h * k1, mid, held[k])
        k3 = rate(s + 0.5 * h * k2, mid, held[k])
        k4 = rate(s + h * k3, b, held[k])
        out[k + 1] = s = s + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
    return out


def replay_chambers(seg: Segment, model: KnownModel, params: Mapping[str, float], period_s: float) -> np.ndarray:
    """p1, p2 (columns) simulated from the segment's first measured pressures with the measured x, v and the held
    opening as inputs, under the chamber parameters `params` (CHAMBER_NAMES)."""
    th2, th3, th4, c1, c2 = (params[n] for n in CHAMBER_NAMES)
    m, a1, a2 = model.mass_kg, model.area_a1_m2, model.area_a2_m2

    def rate(p, xv_state, opening):
        x, v = xv_state
        v1, v2 = model.volumes(x)
        g1, g2 = model.valve_roots(p[0], p[1], opening)
        leak = th3 * (p[0] - p[1])
        return np.array([m / v1 * (-th2 * a1 * v - leak - c1 * p[0] + th4 * g1 * opening),
                         m / v2 * (th2 * a2 * v + leak - c2 * p[1] - th4 * g2 * opening)])

    return _rk4(rate, [seg.p1[0], seg.p2[0]], np.column_stack([seg.x, seg.v]), seg.spool, period_s)


def replay_mechanics(seg: Segment, model: KnownModel, params: Mapping[str, float], period_s: float) -> np.ndarray:
    """v simulated from the segment's first measured velocity with the measured pressures and position as inputs,
    under the mechanics parameters `params` (MECHANICS_NAMES)."""
    th1, drag, spring, force = (params[n] for n in MECHANICS_NAMES)
    m, a1, a2 = model.mass_kg, model.area_a1_m2, model.area_a2_m2

    def rate(v, inputs, _opening):
        x, p1, p2 = inputs
        return (a1 * p1 - a2 * p2) / m - th1 * v - drag * v * np.abs(v) - spring * x + force

    return _rk4(rate, [seg.v[0]], np.column_stack([seg.x, seg.p1, seg.p2]), seg.spool, period_s)[:, 0]


REPLAYED = {"p1_pa": 1, "p2_pa": 3, "x2_m_s": 5}  # replay()'s column of each measured channel, the replayed next


def replay(segments: Sequence[Segment], model: KnownModel, params: dict[str, float],
           period_s: float) -> np.ndarray:
    """Columns t_run_s, p1 measured, p1 replayed, p2 measured, p2 replayed, v measured, v replayed over the
    segments, each restarted from its first measured state: the chambers driven by the measured x, v and opening,
    the mechanics by the measured pressures. (A free run from the opening alone would drift: position is an
    integrator and nothing in the model holds it.)"""
    rows = []
    for s in segments:
        p = replay_chambers(s, model, params, period_s)
        rows.append(np.column_stack([s.t_run_s, s.p1, p[:, 0], s.p2, p[:, 1], s.v,
                                     replay_mechanics(s, model, params, period_s)]))
    return np.vstack(rows)
