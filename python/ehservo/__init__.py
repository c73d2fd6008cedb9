"""ehservo: position control of a valve-controlled asymmetric hydraulic cylinder.

The plant, the controllers and the simulator are C++ (``ehservo._core``); this
package re-exports them and adds scenarios, metrics, reports and the CLI.
"""

from ehservo._core import (
    TRACE_CHANNELS,
    __version__,
    ArcEsoNn,
    AsymmetricCylinder,
    CaseConfig,
    ConfigError,
    Pid,
    Ppnarc,
    SimulationResult,
    make_controller,
    reference_at,
    reference_samples,
    trace_refusal,
)
from ehservo.scenarios import case_path, load_case, load_case_text, simulate

__all__ = [
    "TRACE_CHANNELS",
    "__version__",
    "ArcEsoNn",
    "AsymmetricCylinder",
    "CaseConfig",
    "ConfigError",
    "Pid",
    "Ppnarc",
    "SimulationResult",
    "case_path",
    "load_case",
    "load_case_text",
    "make_controller",
    "reference_at",
    "reference_samples",
    "simulate",
    "trace_refusal",
]
