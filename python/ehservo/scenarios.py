"""Scenario files: where the paper's cases live, and loading with overrides.

The schema and its validation are C++ (``config/scenario_file.hpp``); this module only turns
Python override values into TOML literals and finds the shipped case files.
"""

from __future__ import annotations

import json
import math
import numbers
from pathlib import Path
from typing import Any, Mapping

from ehservo import _core

CASES = (1, 2, 3)


def config_root() -> Path:
    """firmware_config/ of the source tree, or the copy installed with the package."""
    here = Path(__file__).resolve().parent
    for candidate in (here / "firmware_config", here.parents[1] / "firmware_config"):
        if (candidate / "cases").is_dir():
            return candidate
    raise FileNotFoundError("firmware_config/cases not found next to the ehservo package")


def case_path(case: int) -> Path:
    """Path of the paper's Case `case` scenario file."""
    if case not in CASES:
        raise ValueError(f"case must be one of {CASES}, got {case!r}")
    return config_root() / "cases" / f"case{case}.toml"


def toml_literal(value: Any) -> str:
    """A Python value as TOML value text: bool, int, float, str or a list of them."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, numbers.Integral):
        return str(int(value))
    if isinstance(value, numbers.Real):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(float(value))  # float(): NumPy's floats are floats, but their repr is np.float64(...)
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)  # a JSON string is a valid TOML basic string
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_literal(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} as a TOML value: {value!r}")


def toml_document(values: Mapping[str, Any], header: str = "") -> str:
    """A scenario's to_dict() (nested dicts, values TOML can hold) as a TOML file: the keys of a table first,
    then its sub-tables, in order. `header` lines become comments at the top."""
    lines = [f"# {line}" for line in header.splitlines()]

    def table(path: str, d: Mapping[str, Any]) -> None:
        scalars = [(k, v) for k, v in d.items() if not isinstance(v, Mapping)]
        if path:
            lines.extend(["", f"[{path}]"])
        lines.extend(f"{k} = {toml_literal(v.tolist() if hasattr(v, 'tolist') else v)}" for k, v in scalars)
        for k, v in d.items():
            if isinstance(v, Mapping):
                table(f"{path}.{k}" if path else k, v)

    table("", values)
    return "\n".join(lines) + "\n"


def _overrides(overrides: Mapping[str, Any] | None) -> list[tuple[str, str]]:
    return [(key, toml_literal(value)) for key, value in (overrides or {}).items()]


def load_case(source: int | str | Path, overrides: Mapping[str, Any] | None = None) -> _core.CaseConfig:
    """Loads a scenario: a case number (1, 2, 3) or a path to a TOML file.

    `overrides` maps dotted keys (``"simulation.controller_period_s"``) to values
    that replace the file's before validation. Raises ConfigError listing every
    problem at once.
    """
    path = case_path(source) if isinstance(source, int) else Path(source)
    return _core.load_case(str(path), _overrides(overrides))


def load_case_text(text: str, name: str = "<string>", overrides: Mapping[str, Any] | None = None) -> _core.CaseConfig:
    """As load_case, from TOML text."""
    return _core.load_case_text(text, name, _overrides(overrides))


def loop_overrides(config: _core.CaseConfig, period_s: float, delay_periods: int | None = None) -> dict:
    """Overrides that run the scenario's controller every `period_s` (and `delay_periods` periods of input
    delay, if given) with the plant still integrated at the scenario's own step or finer: plant_substeps
    grows with the period, so only the controller's sampling changes."""
    sim = config.to_dict()["simulation"]
    plant_step = sim["controller_period_s"] / sim["plant_substeps"]
    out = {"simulation.controller_period_s": period_s,
           "simulation.plant_substeps": max(1, math.ceil(period_s / plant_step - 1e-9))}
    if delay_periods is not None:
        out["simulation.input_delay_periods"] = delay_periods
    return out


def simulate(config: _core.CaseConfig, controller: str, *, trace: bool | None = None,
             trace_every: int | None = None) -> _core.SimulationResult:
    """Runs one controller of the scenario in C++ (GIL released): its metrics, computed as the run goes, and its
    trace, one row per `trace_every` samples or none with trace=False (default: the scenario's [simulation])."""
    return _core.simulate(config, controller, trace=trace, trace_every=trace_every)
