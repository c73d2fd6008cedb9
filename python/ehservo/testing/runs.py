"""A closed-loop run as the assessments see it: named signals over one time base, its metrics, the scenario as
run and, for a rig, its CAN log.

Three sources, one interface (``signal(name) -> (t, values)``):
  * ``simulation``: ``ehservo.simulate`` of a scenario (every controller sample);
  * ``rig``: the C++ controller node and the simulated devices on an in-process virtual bus
    (``ehservo.can_loop.run_in_process``), one sample per SYNC period, in simulated time;
  * ``vcan``: ehservo-rt and ``ehservo rig`` as separate processes over SocketCAN (ehservo-rt's telemetry).

Signals every source has: ``e`` (x1 − x1d, m), ``abs_e``, ``rho`` (the funnel ρ, NaN without one), ``u``, ``x1``,
``x1d``, ``x2``, ``p1``, ``p2``. The rig and vcan runs add ``phase`` and ``valve`` (names: "running", "ACTIVE"),
``faults`` (how many are latched), ``rpdo_safe`` (1 where the valve RPDO sent in that period commands the safe
state: DISABLED, spool centred), ``spool`` (the valve's actual spool) and ``step`` (an excitation plan's step).
A simulation also has every channel of ``ehservo.TRACE_CHANNELS`` by its own name.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Optional

import numpy as np

import ehservo
from ehservo import _core
from ehservo.scenarios import toml_document

# The valve RPDO of the safe state: control word DISABLED (CiA 408: the spool centred by the valve), setpoint 0.
SAFE_CONTROL_WORD = 0x1
# The names the phase and valve signals take (ehservo-rt's telemetry and the node write them): a bound that is
# none of them is a misspelling.
NODE_STATES = {"phase": tuple(_core.NODE_PHASES), "valve": tuple(_core.VALVE_STATES)}


def file_name(text: str) -> str:
    """`text` (a run's label, a test's id) as a file or folder name: anything but word characters, dots and
    dashes becomes one underscore."""
    return re.sub(r"[^\w.-]+", "_", text).strip("_") or "run"


@dataclass
class ClosedLoopRun:
    """One run's signals (arrays over ``t``, seconds), its metrics and what it ran."""
    label: str
    kind: str  # "simulation", "rig" or "vcan"
    t: np.ndarray
    channels: dict[str, np.ndarray]
    metrics: dict[str, Any]
    scenario_text: str  # the scenario as run, TOML (a rig run: the rig's scenario; the rig file is in files)
    can_log: Optional[Path] = None  # the bus log (.asc) of a rig run
    raw: Any = None  # what the source returned: a SimulationResult, run_in_process's dict, the telemetry path
    files: dict[str, Path] = field(default_factory=dict)  # further files worth keeping with a failure
    states: dict[str, tuple] = field(default_factory=dict)  # a discrete signal's valid values, by signal
    planned_end_s: Optional[float] = None  # where the run was to end (a simulation: its duration), if known

    def signal_names(self) -> list[str]:
        return list(self.channels)

    def signal(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        try:
            return self.t, self.channels[name]
        except KeyError:
            raise KeyError(f"{self.label}: no signal {name!r}; it has {', '.join(self.channels)}") from None

    def trace_table(self):
        """The signals as a pyarrow Table (t first), for Parquet."""
        import pyarrow as pa
        columns = {"t": self.t}
        columns.update(self.channels)
        return pa.table({k: pa.array(np.asarray(v)) for k, v in columns.items()})


def _with_derived(channels: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    channels["abs_e"] = np.abs(channels["e"])
    return channels


def from_simulation(config, controller: str, result, label: str = "") -> ClosedLoopRun:
    """A run of ``ehservo.simulate`` (its trace must be kept: trace=True)."""
    trace = np.asarray(result.trace)
    if not len(trace):
        raise ValueError("the run kept no trace: simulate it with trace=True")
    col = {name: trace[:, i] for i, name in enumerate(ehservo.TRACE_CHANNELS)}
    channels = dict(col)
    channels.update(e=col["e_m"], rho=col["rho_m"], x1=col["x1_m"], x1d=col["x1d_m"], x2=col["x2_m_s"],
                    p1=col["p1_pa"], p2=col["p2_pa"])
    metrics = dict(result.metrics)
    return ClosedLoopRun(label=label or f"{config.name} {controller}", kind="simulation", t=col["t_s"],
                         channels=_with_derived(channels), metrics=metrics,
                         scenario_text=toml_document(config.to_dict(), header=f"{config.name}, as run "
                                                     f"(controller {controller}), from {config.source}"),
                         raw=result, planned_end_s=float(config.duration_s))


def _node_metrics(t: np.ndarray, e: np.ndarray, running: np.ndarray, extra: Mapping[str, Any]) -> dict:
    keep = running & np.isfinite(e)
    out = {"running_s": float(keep.sum() * (t[1] - t[0])) if len(t) > 1 else 0.0,
           "max_abs_e_running": float(np.max(np.abs(e[keep]))) if keep.any() else None,
           "rms_e_running": float(np.sqrt(np.mean(e[keep] ** 2))) if keep.any() else None}
    out.update(extra)
    return out


def from_rig(rig_path: Path, result: Mapping[str, Any], log: Optional[Path], scenario_text: str,
             label: str = "") -> ClosedLoopRun:
    """A run of ``ehservo.can_loop.run_in_process``."""
    control_word = np.asarray(result["control_word"])
    setpoint = np.asarray(result["setpoint_counts"])
    channels = {
        "e": result["e"], "rho": result["rho"], "u": result["u"], "x1": result["x1"], "x1d": result["x1d"],
        "x2": result["x2"], "p1": result["p1"], "p2": result["p2"], "spool": result["spool"], "step": result["step"],
        "phase": result["phase"], "valve": result["valve"],
        "faults": np.array([len(f) for f in result["faults_trace"]], dtype=np.int64),
        "rpdo_safe": _rpdo_safe(control_word, setpoint),
        "control_word": control_word, "setpoint_counts": setpoint,
        "emcy_sent": result["emcy_sent"], "safe_confirmed": np.asarray(result["safe_confirmed"], dtype=np.int64),
    }
    t = np.asarray(result["t"])
    metrics = _node_metrics(t, np.asarray(result["e"]), np.asarray(result["phase"]) == "running",
                            {"period_s": float(result["period_s"]), "faults": list(result["faults"]),
                             "emcy": len(result["emcy"]),
                             "counters": dict(result["counters"])})
    return ClosedLoopRun(label=label or f"rig {Path(rig_path).name}", kind="rig", t=t,
                         channels=_with_derived(channels), metrics=metrics, scenario_text=scenario_text,
                         can_log=log, raw=result, files={"rig.toml": Path(rig_path)}, states=dict(NODE_STATES))




def rig_scenario_text(rig_path: Path, rig_config) -> str:
    """A rig's scenario as run (its overrides applied), every value written out: a file ehservo loads again."""
    return toml_document(rig_config.scenario.to_dict(), header=f"the scenario of {rig_path}, as run")


def _rpdo_safe(control_word: np.ndarray, setpoint: np.ndarray) -> np.ndarray:
    return ((control_word == SAFE_CONTROL_WORD) & (setpoint == 0)).astype(np.int64)


def from_telemetry(path: Path, *, label: str, scenario_text: str, can_log: Optional[Path] = None,
                   rpdo: Optional[np.ndarray] = None) -> ClosedLoopRun:
    """A run of ehservo-rt from its telemetry CSV (``--log``). `rpdo`: rows × [control word, setpoint counts] of
    the valve RPDO of each telemetry row's period, read from the bus log, for ``rpdo_safe`` (None: no such
    signal)."""
    import pyarrow.csv as pacsv
    try:
        # no null values: a sensor's NaN is a NaN sample (printf writes nan, -nan), not a missing one
        table = pacsv.read_csv(path, convert_options=pacsv.ConvertOptions(null_values=[], strings_can_be_null=False)
                               ).to_pydict()
    except Exception as exc:  # noqa: BLE001 - pyarrow's parse errors name the row; say which file too
        raise ValueError(f"{path}: not ehservo-rt telemetry: {exc}") from None
    if not table or not len(table["t_s"]):
        raise ValueError(f"{path}: the telemetry has no rows")
    data = {k: np.asarray(v) for k, v in table.items()}
    faults = np.array([bin(int(f)).count("1") for f in data["faults"]], dtype=np.int64)
    channels = {"e": data["e_m"], "rho": data["rho_m"], "u": data["u"], "x1": data["x1_m"], "x1d": data["x1d_m"],
                "x2": data["x2_m_s"], "p1": data["p1_pa"], "p2": data["p2_pa"], "spool": data["spool"],
                "step": data["step"], "phase": data["phase"].astype(str), "valve": data["valve"].astype(str),
                "faults": faults, "latency_us": data["latency_us"]}
    if rpdo is not None:
        channels["rpdo_safe"] = _rpdo_safe(rpdo[:, 0], rpdo[:, 1])
    t = data["t_s"]
    metrics = _node_metrics(t, data["e_m"], channels["phase"] == "running",
                            {"period_s": float(np.median(np.diff(t))) if len(t) > 1 else None,
                             "faults_latched": int(faults.max())})
    return ClosedLoopRun(label=label, kind="vcan", t=t, channels=_with_derived(channels), metrics=metrics,
                         scenario_text=scenario_text, can_log=can_log, raw=path, files={"telemetry.csv": path},
                         states=dict(NODE_STATES))
