"""A cylinder slow enough to commission at the VM rig's 25 Hz (firmware_config/rig/rig_vm.toml): the rig's
cylinder carrying a 28 t slide, whose hydraulic natural frequency falls from 25 Hz to 1.5 Hz, and the
excitation plan for it (firmware_config/rig/excitation.toml at 25 Hz: a band to 4 Hz, a softer hold). At 25 Hz
the rig's own 25 Hz mode lies beyond Nyquist, and nothing of the chamber equations could be identified.

``write(directory)`` writes rig.toml, its scenario and the plan there (with the EDS files the simulated rig
reads beside its rig file) and returns (rig, plan). Used by tests/test_excitation_rig.py in process and by
tests/hil_rehearsal.py over SocketCAN in the VM."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

CONFIG = Path(__file__).resolve().parents[1] / "firmware_config" / "rig"
MASS_KG = 28000.0
SCALE = 100.0 / MASS_KG  # θ = [b, βe, βe·Ci, βe·kq]/m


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
    for section in ("plant", "controller_model"):
        scenario = _set(scenario, section, "mass_kg", repr(MASS_KG))
    scenario = _set(scenario, "parameter_box", "theta_min", str([v * SCALE for v in (1.3, 1.7e6, 1e-5, 0.12)]))
    scenario = _set(scenario, "parameter_box", "theta_max", str([v * SCALE for v in (1.7, 2.5e6, 1.8e-5, 0.28)]))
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
    plan = _set(plan, "envelope", "velocity_max_m_s", "0.1")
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
