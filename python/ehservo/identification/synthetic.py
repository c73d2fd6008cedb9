"""Excitation logs simulated from the model, in the format ehservo-rt writes (its telemetry CSV): the rig
scenario's plant (firmware_config/rig/scenario.toml, 1 kHz) held about x = 0 by a PI with a multisine injected,
sampled with sensor noise. For the identification's tests and its accuracy benchmark (bench/identification.py),
and for anyone checking their own pipeline against a plant whose θ is known."""

from __future__ import annotations

import csv
import math

import numpy as np

import ehservo
from ehservo.scenarios import config_root

RIG_SCENARIO = config_root() / "rig" / "scenario.toml"
PERIOD_S = 1e-3  # the rig scenario's controller period
HEADER = ("t_s,t_run_s,phase,valve,faults,x1d_m,x1_m,x2_m_s,p1_pa,p2_pa,u,spool,step,fresh,e_m,rho_m,z1,z2,z3,"
          "latency_us").split(",")
# The commissioning machine stands alone: none of the paper's d1, d2. Its plant.unmodelled (a 1000 N/m spring,
# 5000 N·s²/m² quadratic drag, 1e-12 m³/(s·Pa) external leakage per chamber) stays on.
NO_DISTURBANCES = {"disturbances.d1_m_s2.amplitude": 0.0, "disturbances.d2_m_s3.amplitude": 0.0}
# Sensor noise, 1 σ per sample: a magnetostrictive sensor's position (1 µm) and velocity (0.5 mm/s) outputs, and
# pressure transducers at 0.02 % of a 10 MPa span (2 kPa).
NOISE = {"x1_m": 1e-6, "x2_m_s": 5e-4, "p1_pa": 2e3, "p2_pa": 2e3}
# The hold about x = 0: a PI on the measured position. The rig scenario's PID (kp 100, ki 1000, kd 0.5) holds this
# plant in a limit cycle at its hydraulic mode when nothing else drives it (16 mm/s rms), which would excite the
# "hold alone" log; half its kp and no D leave the hold quiet.
HOLD_KP, HOLD_KI = 50.0, 200.0
MULTISINE_HZ = np.geomspace(0.3, 40.0, 24)  # up past the hydraulic mode (19-32 Hz over these plants)
FADE_S = 0.5


def plant_overrides(bulk_modulus_pa, valve_gain_kq, viscous_friction_n_s_per_m, internal_leakage_m3_per_s_pa):
    return {"plant.bulk_modulus_pa": bulk_modulus_pa, "plant.valve_gain_kq": valve_gain_kq,
            "plant.viscous_friction_n_s_per_m": viscous_friction_n_s_per_m,
            "plant.internal_leakage_m3_per_s_pa": internal_leakage_m3_per_s_pa}


def excitation_log(path, overrides, seed, *, seconds, rms, settle_s=0.5, fault_rows=(), noise=NOISE):
    """Runs the rig scenario's plant under the hold plus a multisine of `rms` (units of u, random phases, faded in
    and out) for `seconds` after `settle_s` of hold alone, and writes its telemetry CSV with sensor `noise`; rows
    in `fault_rows` (a range of the excitation's rows) carry a fault. Returns the plant's true θ."""
    config = ehservo.load_case(RIG_SCENARIO, {**NO_DISTURBANCES, **overrides})
    plant = ehservo.AsymmetricCylinder(config)
    start = config.to_dict()["initial_state"]
    rng = np.random.default_rng(seed)
    phases = rng.uniform(0, 2 * np.pi, len(MULTISINE_HZ))
    settle, n = round(settle_s / PERIOD_S), round(seconds / PERIOD_S)
    t = np.arange(settle + n) * PERIOD_S
    fade = np.clip(np.minimum(t - settle_s, settle_s + seconds - t) / FADE_S, 0, 1)
    injected = fade * rms * math.sqrt(2 / len(MULTISINE_HZ)) * np.sin(
        2 * np.pi * np.outer(t, MULTISINE_HZ) + phases).sum(axis=1)
    errors = rng.normal(0, [noise[c] for c in ("x1_m", "x2_m_s", "p1_pa", "p2_pa")], (len(t), 4))
    state = np.array([start["position_m"], 0.0, start["p1_pa"], start["p2_pa"], 0.0, 0.0])
    integral = 0.0
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(HEADER)
        for k, tk in enumerate(t):
            measured = state[:4] + errors[k]
            u = -(HOLD_KP * measured[0] + HOLD_KI * integral) + injected[k]
            integral += PERIOD_S * measured[0]
            running = k >= settle
            faults = 4 if k - settle in fault_rows else 0
            writer.writerow([f"{tk:.6f}", f"{tk:.6f}", "running" if running else "enabling", "active", faults, 0.0,
                             *(f"{v:.9g}" for v in measured), f"{u:.9g}", f"{u:.9g}", 0 if running else -1, 1,
                             *(f"{v:.9g}" for v in (measured[0], 0, 0, 0, 0)), "12.5"])
            state = plant.step(state, u, tk, PERIOD_S, 20)
    return np.asarray(plant.theta)
