"""A cylinder slow enough to commission at the VM rig's 25 Hz (firmware_config/rig/rig_vm.toml): the rig's
cylinder carrying a 28 t slide, whose hydraulic natural frequency falls from 25 Hz to 1.5 Hz, and the
excitation plan for it (firmware_config/rig/excitation.toml at 25 Hz: a band to 4 Hz, a softer hold). At 25 Hz
the rig's own 25 Hz mode lies beyond Nyquist, and nothing of the chamber equations could be identified.

The slide's friction is the rig's per kilogram (θ1 = b/m unchanged: the rig's 150 N·s/m on 28 t gave θ1 = 0.005 /s,
which no acceleration could show, and its identification failed) and its leakage a tenth of the rig's. With
the rig's leakage a closed valve lets the chambers empty, into each other and to tank, with a 3.8 s time constant
whatever the mass (oil from the annulus into the bore, the piston creeping out, A1·p1 = A2·p2 kept), so the pressures
the direction check found depended on how long the start-up took: after 3.7 s (a loaded CI host's VM; 2 s is
usual) the first pulse could no longer stop 28 t without cavitating, and envelope_p1 ended the run. A tenth:
38 s, and the friction damps the 1.5 Hz mode the pulses ring. tests/test_slow_cylinder.py runs the plan to its
end after start-ups of up to 9 s.

``write(directory)`` writes rig.toml, its scenario and the plan there (with the EDS files the simulated rig
reads beside its rig file) and returns (rig, plan). Used by tests/test_excitation_rig.py in process and by
tests/hil_rehearsal.py over SocketCAN in the VM."""

from __future__ import annotations

import re
import shutil
import tomllib
from pathlib import Path

CONFIG = Path(__file__).resolve().parents[1] / "firmware_config" / "rig"
MASS_KG = 28000.0
SCALE = 100.0 / MASS_KG  # θ = [b, βe, βe·Ci, βe·kq]/m
LEAKAGE_SCALE = 0.1  # Ci and the external leakage, against the rig's


def _set(text: str, section: str, key: str, value: str) -> str:
    """`key = value` in [section] of a TOML text (the line must be there), its comment kept."""
    lines, inside = text.splitlines(), False
    for i, line in enumerate(lines):
        if line.startswith("["):
            inside = line.split("#")[0].strip() == f"[{section}]"
        elif inside and line.split("=")[0].strip() == key:
            comment = line[line.index("#"):] if "#" in line else ""
            lines[i] = f"{key} = {value}" + (f"  {comment}" if comment else "")
            return "\n".join(lines) + "\n"
    raise KeyError(f"no {key} in [{section}]")


def write(directory: Path) -> tuple[Path, Path]:
    directory.mkdir(parents=True, exist_ok=True)
    scenario = (CONFIG / "scenario_vm.toml").read_text()
    rig_plant = tomllib.loads(scenario)
    plant, box = rig_plant["plant"], rig_plant["parameter_box"]
    for section in ("plant", "controller_model"):
        scenario = _set(scenario, section, "mass_kg", repr(MASS_KG))
    scenario = _set(scenario, "plant", "viscous_friction_n_s_per_m", repr(plant["viscous_friction_n_s_per_m"] / SCALE))
    scenario = _set(scenario, "plant", "internal_leakage_m3_per_s_pa",
                    repr(plant["internal_leakage_m3_per_s_pa"] * LEAKAGE_SCALE))
    for key in ("external_leakage_1_m3_per_s_pa", "external_leakage_2_m3_per_s_pa"):
        scenario = _set(scenario, "plant.unmodelled", key, repr(plant["unmodelled"][key] * LEAKAGE_SCALE))
    box_scale = (1.0, SCALE, SCALE * LEAKAGE_SCALE, SCALE)  # θ1 = b/m as the rig's
    for bound in ("theta_min", "theta_max"):
        scenario = _set(scenario, "parameter_box", bound, str([v * k for v, k in zip(box[bound], box_scale)]))
    for d in ("d1_m_s2", "d2_m_s3"):  # a slide with no external periodic load
        scenario = _set(scenario, f"disturbances.{d}", "amplitude", "0.0")
    (directory / "scenario.toml").write_text(scenario)
    rig = (CONFIG / "rig_vm.toml").read_text()
    rig = re.sub(r'(?m)^scenario\s*=\s*"[^"]*"', 'scenario = "scenario.toml"', rig, count=1)
    (directory / "rig.toml").write_text(rig)
    for eds in CONFIG.glob("*.eds"):
        shutil.copyfile(eds, directory / eds.name)
    plan = (CONFIG / "excitation.toml").read_text()
    for key, value in (("kp_per_m", "20.0"), ("ki_per_m_s", "4.0"), ("kd_s_per_m", "0.0"), ("output_limit", "1.0"),
                       ("move_speed_m_s", "0.01"), ("move_min_time_s", "2.0")):
        plan = _set(plan, "hold", key, value)
    # The slide moves at under 20 mm/s; 28 t on a 1.35 Hz oil spring stops from 50 mm/s in 10.5 mm, inside the
    # plan's 20 mm margin (the plan's load check refuses a cap it could not stop from in time).
    plan = _set(plan, "envelope", "velocity_max_m_s", "0.05")
    plan = _set(plan, "envelope", "command_rate_max_per_s", "6.0")
    # 28 t stopped by the oil column: the smaller openings keep the pressure swings out of cavitation.
    plan = plan.replace("amplitude = 0.5", "amplitude = 0.1").replace("pulse_s = 0.1", "pulse_s = 0.3")
    plan = plan.replace("pause_s = 0.2", "pause_s = 0.4").replace("min_travel_m = 1e-3", "min_travel_m = 5e-4")
    for a, b in (("0.6", "0.15"), ("0.45", "0.11"), ("0.3", "0.1"), ("0.23", "0.08")):
        plan = re.sub(rf"(?m)^(amplitude_(extend|retract)) = {re.escape(a)}\b", rf"\1 = {b}", plan)
    plan = plan.replace("band_hz = [0.5, 40.0]", "band_hz = [0.2, 4.0]").replace("band_hz = [1.0, 40.0]",
                                                                                 "band_hz = [0.2, 4.0]")
    plan = plan.replace("duration_s = 10.0", "duration_s = 12.0")
    (directory / "excitation.toml").write_text(plan)
    return directory / "rig.toml", directory / "excitation.toml"
